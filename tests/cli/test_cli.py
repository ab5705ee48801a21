"""The command line: `circumnav reproduce --quick` end to end, checked on its content: the
numbers in each report.md are those of its results.json, the JSON values are physically
sensible, the figures are real (non-blank) PNGs; errors of bad arguments.

Numbers printed in a report are compared with the JSON to the precision printed (half a unit
of the last printed digit)."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from circumnav_jax.cli import main as cli

METHODS = ("rls", "kf", "modified_kf", "bias_compensated_kf")
NUM = r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?"


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("results")
    proc = subprocess.run(
        [sys.executable, "-m", "circumnav_jax.cli.main", "reproduce", "--quick", "--out", str(out), "--json"],
        capture_output=True, text=True, timeout=3600,  # only a hang: about 5 min on 2 idle cores, 15 min seen under heavy load
    )
    assert proc.returncode == 0, proc.stderr
    return out, json.loads(proc.stdout)


# ---- reading the reports ------------------------------------------------------------------

def _nums(cell: str) -> list:
    """The numbers printed in a table cell or a line, as strings (their precision matters)."""
    return re.findall(NUM, cell)


def _agrees(printed: str, value: float, scale: float = 1.0) -> bool:
    """``printed`` is ``value * scale`` rounded to the digits printed (f or g format)."""
    m = re.fullmatch(r"[-+]?\d+(?:\.(\d+))?(?:e([-+]?\d+))?", printed)
    assert m, printed
    tol = 0.5 * 10.0 ** (int(m.group(2) or 0) - len(m.group(1) or ""))
    return abs(float(printed) - value * scale) <= tol * (1 + 1e-9) + 1e-12


def _assert_cell(cell: str, values, scale: float = 1.0, what: str = ""):
    """The first len(values) numbers of ``cell`` are ``values`` to the printed precision."""
    got = _nums(cell)
    assert len(got) >= len(values), (what, cell, values)
    for p, v in zip(got, values):
        assert _agrees(p, v, scale), (what, cell, values)


def _tables(md: str) -> list:
    """Every Markdown table of ``md`` as (header cells, {first cell: row cells})."""
    out, lines = [], md.splitlines()
    i = 0
    while i < len(lines):
        if lines[i].startswith("|") and i + 1 < len(lines) and re.match(r"^\|(\s*-+\s*\|)+\s*$", lines[i + 1]):
            header = [c.strip() for c in lines[i].strip().strip("|").split("|")]
            rows = {}
            i += 2
            while i < len(lines) and lines[i].startswith("|"):
                cells = [c.strip() for c in lines[i].strip().strip("|").split("|")]
                rows[cells[0]] = cells
                i += 1
            out.append((header, rows))
        else:
            i += 1
    return out


def _table(md: str, first_header: str, section: str | None = None):
    """The first table whose first header cell is ``first_header`` (after the heading ``section``)."""
    if section is not None:
        md = md[md.index(section):]
    for header, rows in _tables(md):
        if header[0] == first_header:
            return header, rows
    raise AssertionError(f"no table starting with {first_header!r}")


def _col(header, prefix: str, exact: bool = False) -> int:
    """The index of the one header cell that starts with (or, ``exact``, is) ``prefix``."""
    idx = [i for i, h in enumerate(header) if (h == prefix if exact else h.startswith(prefix))]
    assert len(idx) == 1, (prefix, header)
    return idx[0]


def _study(out, name):
    return json.loads((out / name / "results.json").read_text()), (out / name / "report.md").read_text()


# ---- the index and the JSON summaries -----------------------------------------------------

def _assert_subset(small, big, path):
    """Every value of the summary ``small`` is the one at the same place in ``big`` (which may
    hold more, e.g. curves); leaves compared as JSON text, where NaN equals NaN."""
    if isinstance(small, dict):
        assert isinstance(big, dict), path
        for k, v in small.items():
            assert k in big, (path, k)
            _assert_subset(v, big[k], f"{path}/{k}")
    else:
        assert json.dumps(small) == json.dumps(big), path


def test_index_json_and_study_files_agree(quick_run):
    """The printed summary is the written results.json; every value of a study's summary is
    the one in its own results.json (which adds figures and curves); the index report lists each study with its trial count and
    time from the JSON and links a report that exists."""
    out, summary = quick_run
    assert json.loads((out / "results.json").read_text()) == summary and summary["quick"] is True
    index = (out / "report.md").read_text()
    for name, s in summary["studies"].items():
        own, _ = _study(out, name)
        _assert_subset(s, own, name)
        line = re.search(rf"^- \[{re.escape(name)}\]\(({re.escape(name)}/report\.md)\): (\d+) trials, ({NUM}) s$",
                         index, re.M)
        assert line, (name, index)
        assert (out / line.group(1)).is_file() and int(line.group(2)) == s["trials"] and _agrees(line.group(3), s["seconds"])
    assert set(summary["studies"]) <= {d.name for d in out.iterdir() if d.is_dir()}


def test_figures_are_real_pngs(quick_run):
    """Every figure a study lists in results.json is the list its report embeds, and each is a
    PNG of plausible size (each side 300..4000 px; measured 385..1320) that is not blank: at
    least 0.2 % of its pixels are coloured (max - min channel > 0.2), where an empty set of
    axes has none and the sparsest figure measured has 0.9 %."""
    import matplotlib.image as mpimg

    out, summary = quick_run
    for name in summary["studies"]:
        s, md = _study(out, name)
        assert re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md) == s["figures"] and len(s["figures"]) >= 3, name
        for f in s["figures"]:
            path = out / name / f
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", (name, f)
            img = mpimg.imread(path)
            assert img.ndim == 3 and img.shape[2] in (3, 4), (name, f, img.shape)
            assert 300 <= min(img.shape[:2]) and max(img.shape[:2]) <= 4000, (name, f, img.shape)
            rgb = img[..., :3]
            coloured = np.mean(rgb.max(-1) - rgb.min(-1) > 0.2)
            assert coloured > 0.002, (name, f, coloured)


# ---- relative localization ----------------------------------------------------------------

def test_relative_localization_report_matches_json(quick_run):
    """Table I, the measured ranking, the paired comparisons, the radial-bias cut and the
    hypotheses table of report.md show the numbers of results.json; the paper column is the
    paper's Table I (0.63, 0.43, 0.22); the ranking claimed is the JSON's steady RMSE order."""
    from circumnav_jax.studies.relative_localization.setup import LABELS

    rl, md = _study(quick_run[0], "relative-localization")
    header, rows = _table(md, "method", "## Table I")
    paper = {"rls": "0.63", "kf": "0.43", "modified_kf": "0.22", "bias_compensated_kf": "-"}
    for m in METHODS:
        r = rows[LABELS[m]]
        assert r[_col(header, "paper RMSE")] == paper[m], m
        _assert_cell(r[_col(header, "RMSE whole run")], [rl["rmse"][m], *rl["rmse_ci"][m]], what=m)
        _assert_cell(r[_col(header, "RMSE steady")], [rl["rmse_steady"][m], *rl["rmse_steady_ci"][m]], what=m)
        _assert_cell(r[_col(header, "radial bias steady")],
                     [rl["radial_bias_steady"][m], *rl["radial_bias_steady_ci"][m]], what=m)
    ranking = re.search(r"Measured ranking \(steady RMSE, best first\): (.+)\.$", md, re.M).group(1)
    by_label = {LABELS[m]: m for m in METHODS}
    assert [by_label[x] for x in ranking.split(", ")] == rl["ranking_steady"]
    assert rl["ranking_steady"] == sorted(METHODS, key=lambda m: rl["rmse_steady"][m])
    _, prows = _table(md, "difference")
    assert set(prows) == set(rl["paired"])
    for k, v in rl["paired"].items():
        _assert_cell(" ".join(prows[k][1:3]), [v["mean"], *v["ci"]], what=k)
    cut = re.search(rf"steady radial bias by ({NUM}) % \(({NUM}) m -> ({NUM}) m\)", md)
    assert _agrees(cut.group(1), rl["radial_bias_cut_modified_vs_kf"], 100)
    assert _agrees(cut.group(2), rl["radial_bias_steady"]["kf"]) and _agrees(cut.group(3), rl["radial_bias_steady"]["modified_kf"])
    hheader, hrows = _table(md, "noise model")
    for hname, h in [("default", None)] + list(rl["hypotheses"].items()):
        key = "default (DESIGN.md)" if h is None else f"{h['description']} ({h['trials']} trials)"
        r, src = hrows[key], (rl if h is None else h)
        for m in METHODS:
            _assert_cell(r[_col(hheader, LABELS[m], exact=True)], [src["rmse_steady"][m]], what=(hname, m))
        assert r[_col(hheader, "ranking")].split(" < ") == src["ranking_steady"], hname
        assert src["ranking_steady"] == sorted(METHODS, key=lambda m: src["rmse_steady"][m]), hname


def test_relative_localization_numbers_are_physical(quick_run):
    """Every RMSE is positive and inside its CI; after the burn-in it is below the whole run's
    (which includes the convergence from xhat_0 = 0) and the whole run's is below 4 m, the error
    of never moving off xhat_0 (the true range is twice the 2 m circle radius). Algorithm 1's
    range RMSE is below the raw UWB sigma (0.1 m; measured 0.023 m). The ANEES bounds are the
    chi-square quantiles chi2(2 M)/M (scipy), M = 100 trials; paired CIs hold their means."""
    from scipy import stats

    from circumnav_jax.sim.scenario import default_params

    rl, _ = _study(quick_run[0], "relative-localization")
    p = default_params()
    no_estimate = 2 * float(p.traj.radius)
    assert rl["trials"] == 100
    for m in METHODS:
        for key in ("rmse", "rmse_steady"):
            lo, hi = rl[f"{key}_ci"][m]
            assert 0 < lo <= rl[key][m] <= hi, (m, key)
        assert rl["rmse_steady"][m] < rl["rmse"][m] < no_estimate, m
    np.testing.assert_allclose(rl["anees_bounds"], stats.chi2.ppf([0.025, 0.975], 2 * rl["trials"]) / rl["trials"],
                               rtol=1e-9)
    assert 0 < rl["uwb"]["range_rmse_after_alg1"] < float(p.noise.uwb_sigma)
    for k, v in rl["paired"].items():
        assert v["ci"][0] <= v["mean"] <= v["ci"][1] and 0 <= v["p_value"] <= 1, k


def test_quick_run_shows_the_kf_shrinkage(quick_run):
    """100 trials: the classical KF's steady radial bias CI lies below zero (inside the circle)."""
    rl = json.loads((quick_run[0] / "relative-localization" / "results.json").read_text())
    assert rl["radial_bias_steady_ci"]["kf"][1] < 0


def test_quick_run_reproduces_the_bias_ranking(quick_run):
    """The paper's claim at 100 trials: the modified KF beats the classical KF after burn-in
    (paired 95 % CI below zero; the effect is ~0.08 m against a CI half-width of ~0.005 m),
    and both bias-reducing filters shrink the radial bias magnitude."""
    rl = json.loads((quick_run[0] / "relative-localization" / "results.json").read_text())
    assert rl["paired"]["modified_kf_minus_kf_rmse_steady"]["ci"][1] < 0
    rb = rl["radial_bias_steady"]
    assert abs(rb["modified_kf"]) < 0.8 * abs(rb["kf"])
    assert abs(rb["bias_compensated_kf"]) < abs(rb["modified_kf"])


# ---- DKF under occlusion ------------------------------------------------------------------

DK_METHODS = ("event_dkf", "local_kf", "always_fuse_dkf", "centralized_kf", "ci_dkf")
DK_SECTIONS = {"still": "## Stationary target", "walking": "## Walking target"}


def test_dkf_occlusion_report_matches_json(quick_run):
    """The RMSE tables (visible, occluded, with CIs) of both variants and the 'what the issue
    asks' table show results.json's numbers, and each 'holds' verdict is the JSON value
    against its threshold (occluded RMSE < 0.5 m; local KF >= 2x the DKF's)."""
    from circumnav_jax.studies.dkf_occlusion.setup import LABELS

    dk, md = _study(quick_run[0], "dkf-occlusion")
    for variant, section in DK_SECTIONS.items():
        v = dk["variants"][variant]
        header, rows = _table(md, "method", section)
        assert {LABELS[m] for m in v["rmse_visible"]} <= set(rows), variant
        for m in v["rmse_visible"]:
            r = rows[LABELS[m]]
            _assert_cell(r[_col(header, "RMSE visible")], [v["rmse_visible"][m], *v["rmse_visible_ci"][m]], what=m)
            _assert_cell(r[_col(header, "RMSE occluded")], [v["rmse_occluded"][m], *v["rmse_occluded_ci"][m]], what=m)
    _, rows = _table(md, "check", "## What the issue asks")
    checked = 0
    for variant in DK_SECTIONS:
        occ = dk["variants"][variant]["rmse_occluded"]
        for m in ("event_dkf", "ci_dkf"):
            r = rows[f"{variant}: {LABELS[m]} RMSE while occluded < 0.5 m"]
            _assert_cell(r[1], [occ[m]], what=(variant, m))
            assert r[2] == ("yes" if occ[m] < 0.5 else "NO"), (variant, m, r)
            checked += 1
    wk = dk["variants"]["walking"]["rmse_occluded"]
    for m in ("event_dkf", "ci_dkf"):
        ratio = wk["local_kf"] / wk[m]
        r = rows[f"walking: local KF occluded RMSE >= 2x {LABELS[m]}'s"]
        _assert_cell(r[1], [ratio], what=m)
        assert r[2] == ("yes" if ratio >= 2 else "NO"), (m, r)
        checked += 1
    assert checked == len(rows) == 6
    assert dk["local_over_event_occluded_walking"] == pytest.approx(wk["local_kf"] / wk["event_dkf"], rel=1e-12)


def test_dkf_occlusion_numbers_are_physical(quick_run):
    """Every RMSE is positive and inside its CI. While the target is hidden, every filter that
    fuses the neighbour's information (event-triggered, always-fuse, CI DKF, the centralized
    oracle) beats the local KF, which dead-reckons on its own inputs (measured still 0.05-0.41 m
    against 0.59 m, walking 0.09-0.74 m against 1.12 m), and the local KF's error is larger
    hidden than visible. The shares of occluded / indirect steps are fractions in (0, 1)."""
    dk, _ = _study(quick_run[0], "dkf-occlusion")
    assert dk["trials"] == 100
    for variant in DK_SECTIONS:
        v = dk["variants"][variant]
        for key in ("rmse_visible", "rmse_occluded"):
            for m in DK_METHODS:
                lo, hi = v[f"{key}_ci"][m]
                assert 0 < lo <= v[key][m] <= hi, (variant, key, m)
        occ = v["rmse_occluded"]
        for m in ("event_dkf", "always_fuse_dkf", "ci_dkf", "centralized_kf"):
            assert occ[m] < occ["local_kf"], (variant, m, occ)
        assert v["rmse_visible"]["local_kf"] < occ["local_kf"], variant
        for key in ("indirect_share", "occluded_share"):
            assert 0 < v[key] < 1, (variant, key)
        p = v["paired"]["visible_event_minus_always"]
        assert p["ci"][0] <= p["mean"] <= p["ci"][1]


def test_reproduce_includes_dkf_occlusion(quick_run):
    """Robust at 100 trials (effects are 5-20 CI half-widths in the 500-trial study): the oracle
    is best while occluded; with the walking target the local KF is worst; the paper's literal
    update is inconsistent (ANEES ~ 25 and ~ 90 against an upper bound ~ 2.3)."""
    out, summary = quick_run
    dk = summary["studies"]["dkf-occlusion"]
    for v in (dk, dk["walking"]):
        occ = v["rmse_occluded"]
        assert occ["centralized_kf"] == min(occ[m] for m in DK_METHODS)
        assert v["anees"]["event_dkf"] > dk["anees_bounds"][1]
    assert dk["walking"]["rmse_occluded"]["local_kf"] == max(dk["walking"]["rmse_occluded"][m] for m in DK_METHODS)


# ---- circumnavigation ---------------------------------------------------------------------

def _cn_runs(cn):
    runs = {"3 quadrotors, failure at 60 s": cn["failure"], "3 quadrotors, no failure": cn["no_failure"]}
    runs.update({f"N = {n}, no failure": v for n, v in cn["per_n"].items()})
    return runs


def test_circumnavigation_report_matches_json(quick_run):
    """The results table (every run: trials, radius RMS, spacing error, re-formation time and
    share, target RMSE, minimum separation, effort, success) and the gains line show
    results.json's numbers; each 'holds' verdict of the issue table is the JSON value against
    its stated threshold."""
    cn, md = _study(quick_run[0], "circumnavigation")
    header, rows = _table(md, "run")
    cols = {k: _col(header, p) for k, p in (("trials", "trials"), ("radius_rms", "radius RMS"),
                                            ("spacing_err_deg", "spacing error"), ("target_rmse", "target RMSE"),
                                            ("min_separation", "min separation"), ("control_effort", "effort"))}
    runs = _cn_runs(cn)
    assert set(rows) == set(runs)
    for label, v in runs.items():
        r = rows[label]
        for k, c in cols.items():
            _assert_cell(r[c], [v[k]], what=(label, k))
        _assert_cell(r[_col(header, "re-formation")], [v["reform_seconds"], 100 * v["reform_within_30s_share"]],
                     what=label)
        _assert_cell(r[_col(header, "success")], [v["success_rate"]], scale=100, what=label)
    gains = dict(re.findall(rf"(\w+) = ({NUM})", re.search(r"^Gains: (.+)\.$", md, re.M).group(1)))
    assert set(gains) == set(cn["control"]) and all(_agrees(gains[k], v) for k, v in cn["control"].items())
    _, checks = _table(md, "check", "## What the issue asks")
    f = cn["failure"]
    verdict = {"radius error RMS < 0.35 m": (f["radius_rms"], f["radius_rms"] < 0.35),
               "target-estimate RMSE < 0.5 m": (f["target_rmse"], f["target_rmse"] < 0.5),
               "minimum inter-agent distance > 0.5 m": (f["min_separation"], f["min_separation"] > 0.5),
               "success rate >= 95 %": (100 * f["success_rate"], f["success_rate"] >= 0.95),
               "spacing within 10 deg within 30 s after the failure": (100 * f["reform_within_30s_share"],
                                                                       f["reform_within_30s_share"] >= 0.95)}
    verdict.update({f"N = {n}: steady spacing error < 10 deg": (v["spacing_err_deg"], v["spacing_err_deg"] < 10)
                    for n, v in cn["per_n"].items()})
    for k, (value, holds) in verdict.items():
        _assert_cell(checks[k][1], [value], what=k)
        assert checks[k][2] == ("yes" if holds else "NO"), (k, checks[k])


def test_circumnavigation_numbers_are_physical(quick_run):
    """The headline numbers are the failure run's; in every run the success and re-formation
    shares are fractions with success <= re-formed within 30 s (success requires it), radius
    and target errors are positive and inside their CIs, the spacing error is an angle in
    [0, 180) deg, the smallest separation is positive and at most the median one; more
    quadrotors on the same circle are closer: the median minimum separation falls with N
    (measured 5.69 m at N = 2 to 1.23 m at N = 8, about as the chord 2 rho sin(pi / N))."""
    out, summary = quick_run
    cn = summary["studies"]["circumnavigation"]
    assert cn["trials"] == 20 and set(cn["per_n"]) == {str(n) for n in range(2, 9)}
    for k in ("radius_rms", "spacing_err_deg", "reform_seconds", "target_rmse", "min_separation", "success_rate"):
        assert cn[k] == cn["failure"][k], k
    for label, v in _cn_runs(cn).items():
        assert 0 <= v["success_rate"] <= v["reform_within_30s_share"] <= 1, label
        for k in ("radius_rms", "target_rmse"):
            lo, hi = v[f"{k}_ci"]
            assert 0 < lo <= v[k] <= hi, (label, k)
        assert 0 <= v["spacing_err_deg"] < 180, label
        assert 0 < v["min_separation"] <= v["min_separation_median"], label
    med = [cn["per_n"][str(n)]["min_separation_median"] for n in range(2, 9)]
    assert all(a > b for a, b in zip(med, med[1:])), med


def test_circumnavigation_success_ci_is_not_degenerate(quick_run):
    """When every one of n trials succeeds, a 95 % CI of the success rate cannot exclude 0.95:
    P(n of n | p = 0.95) = 0.95^n is 0.36 at n = 20 and 0.81 at n = 4, so the lower end must be
    at most 0.95 (the exact Clopper-Pearson bound at 20/20 is 0.832)."""
    cn = json.loads((quick_run[0] / "circumnavigation" / "results.json").read_text())
    perfect = {label: v for label, v in _cn_runs(cn).items() if v["success_rate"] == 1.0}
    assert perfect  # measured: every run
    for label, v in perfect.items():
        assert v["success_rate_ci"][0] <= 0.95, (label, v["success_rate_ci"])


def test_reproduce_includes_circumnavigation(quick_run):
    """The three-to-two failure: the measured 200-trial values are 0.17 m radius RMS, 4.1 m
    minimum separation, every trial re-formed within 30 s; at 20 trials asserted with wide
    margins (0.35 m, 0.5 m, 90 %), the issue's thresholds."""
    cn = quick_run[1]["studies"]["circumnavigation"]
    assert cn["radius_rms"] < 0.35 and cn["min_separation"] > 0.5 and cn["failure"]["reform_within_30s_share"] >= 0.9


# ---- errors --------------------------------------------------------------------------------

def test_bad_arguments_give_clear_errors(capsys):
    """--trials 0 and an unknown study are usage errors: exit status 2 and a message that
    says what is wrong."""
    assert cli.main(["study", "relative-localization", "--trials", "0"]) == 2
    assert "positive integer" in capsys.readouterr().err
    assert cli.main(["study", "no-such-study"]) == 2
    assert "invalid choice" in capsys.readouterr().err


def test_sweep_and_tune_list_their_parameters_and_name_unknown_studies(capsys):
    """The sweep's study choices are the registry's; --list-params lists the study's own
    parameters (not another's); an unknown tuning scenario exits 2 naming the available ones."""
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
