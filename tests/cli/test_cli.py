"""The command line: `circumnav reproduce --quick` end to end, JSON keys, files, errors."""

import json
import subprocess
import sys

import pytest

from circumnav_jax.cli import main as cli

METHODS = {"rls", "kf", "modified_kf", "bias_compensated_kf"}


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    proc = subprocess.run(
        [sys.executable, "-m", "circumnav_jax.cli.main", "reproduce", "--quick", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=900,
    )
    assert proc.returncode == 0, proc.stderr
    return out, json.loads(proc.stdout)


def test_reproduce_writes_report_figures_and_json(quick_run):
    out, summary = quick_run
    rl = summary["studies"]["relative-localization"]
    for key in ("rmse", "rmse_steady", "radial_bias", "radial_bias_steady", "anees"):
        assert set(rl[key]) == METHODS, key
        assert all(isinstance(v, float) and v == v for v in rl[key].values()), key
    assert rl["trials"] == 100 and len(rl["anees_bounds"]) == 2 and rl["seconds"] > 0
    lo, hi = rl["anees_bounds"]
    assert 0 < lo < 2 < hi
    d = out / "relative-localization"
    for f in ("report.md", "results.json", "fig5a_xy_estimates.png", "fig5b_error_vs_time.png",
              "radial_bias_vs_time.png", "anees_vs_time.png", "hypotheses_rmse.png"):
        assert (d / f).stat().st_size > 0, f
    report = (d / "report.md").read_text()
    assert "0.63" in report and "0.43" in report and "0.22" in report  # the paper's Table I beside ours
    assert (out / "report.md").exists() and json.loads((out / "results.json").read_text())["quick"] is True


def test_reproduce_includes_dkf_occlusion(quick_run):
    out, summary = quick_run
    dk = summary["studies"]["dkf-occlusion"]
    methods = {"event_dkf", "local_kf", "always_fuse_dkf", "centralized_kf", "ci_dkf"}
    for key in ("rmse_visible", "rmse_occluded", "anees"):
        assert methods <= set(dk[key]) and methods <= set(dk["walking"][key]), key
    assert dk["trials"] == 100 and 0 < dk["indirect_share"] < 1 and dk["seconds"] > 0
    assert set(dk["visible_diff_event_minus_always"]) >= {"mean", "ci"}
    d = out / "dkf-occlusion"
    for f in ("report.md", "results.json", "fig7_still.png", "fig7_walking.png", "error_since_occlusion.png",
              "anees.png", "rmse_visible_occluded.png"):
        assert (d / f).stat().st_size > 0, f
    # robust at 100 trials (effects are 5-20 CI half-widths in the 500-trial study): the oracle
    # is best while occluded; with the walking target the local KF is worst; the paper's
    # literal update is inconsistent (ANEES ~ 25 and ~ 90 against an upper bound ~ 2.3)
    for v in (dk, dk["walking"]):
        occ = v["rmse_occluded"]
        assert occ["centralized_kf"] == min(occ[m] for m in methods)
        assert v["anees"]["event_dkf"] > dk["anees_bounds"][1]
    assert dk["walking"]["rmse_occluded"]["local_kf"] == max(dk["walking"]["rmse_occluded"][m] for m in methods)


def test_reproduce_includes_circumnavigation(quick_run):
    out, summary = quick_run
    cn = summary["studies"]["circumnavigation"]
    for key in ("trials", "radius_rms", "spacing_err_deg", "reform_seconds", "target_rmse", "min_separation",
                "success_rate", "per_n", "seconds"):
        assert key in cn, key
    assert cn["trials"] == 20 and set(cn["per_n"]) == {str(n) for n in range(2, 9)}
    d = out / "circumnavigation"
    for f in ("report.md", "results.json", "fig8_trajectories.png", "errors_vs_time.png", "spacing_vs_n.png"):
        assert (d / f).stat().st_size > 0, f
    # the three-to-two failure: the measured 200-trial values are 0.17 m radius RMS, 4.1 m minimum
    # separation, every trial re-formed within 30 s; at 20 trials assert with wide margins
    assert cn["radius_rms"] < 0.35 and cn["min_separation"] > 0.5 and cn["failure"]["reform_within_30s_share"] >= 0.9


def test_quick_run_shows_the_kf_shrinkage(quick_run):
    # 100 trials: the classical KF's steady radial bias CI lies below zero (inside the circle)
    rl = json.loads((quick_run[0] / "relative-localization" / "results.json").read_text())
    assert rl["radial_bias_steady_ci"]["kf"][1] < 0


def test_bad_arguments_give_clear_errors(capsys):
    with pytest.raises(SystemExit):
        cli.main(["study", "relative-localization", "--trials", "0"])
    assert "positive integer" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["study", "no-such-study"])
    assert "invalid choice" in capsys.readouterr().err


def test_sweep_and_tune_list_their_parameters_and_name_unknown_studies(capsys):
    from circumnav_jax.cli import commands
    from circumnav_jax.studies.registry import SWEEP_STUDIES

    assert set(commands.SWEEP_STUDIES) == set(SWEEP_STUDIES)  # the parser's choices are the registry's studies
    assert cli.main(["sweep", "dkf-occlusion", "--list-params"]) == 0
    names = {line.split()[0] for line in capsys.readouterr().out.splitlines()}
    assert {"occlusion_fraction", "epsilon", "dkf_q_vel"} <= names and "kp" not in names
    assert cli.main(["tune", "--list-params"]) == 0
    out = capsys.readouterr().out
    assert "k_rho" in out and "(alias krho)" in out
    assert cli.main(["tune", "--scenario", "nope", "--steps", "1"]) == 2
    assert "unknown tuning scenario 'nope'; available: circumnavigation" in capsys.readouterr().err


def test_quick_run_reproduces_the_bias_ranking(quick_run):
    """The paper's claim at 100 trials: the modified KF beats the classical KF after burn-in
    (paired 95 % CI below zero; the effect is ~0.08 m against a CI half-width of ~0.005 m),
    and both bias-reducing filters shrink the radial bias magnitude."""
    rl = json.loads((quick_run[0] / "relative-localization" / "results.json").read_text())
    assert rl["paired"]["modified_kf_minus_kf_rmse_steady"]["ci"][1] < 0
    rb = rl["radial_bias_steady"]
    assert abs(rb["modified_kf"]) < 0.8 * abs(rb["kf"])
    assert abs(rb["bias_compensated_kf"]) < abs(rb["modified_kf"])
