"""The MILUV loader (on the shipped files and on broken copies) and the real-uwb study."""

import csv
import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from circumnav_jax.datasets import miluv

DATA = miluv.resolve_data_dir()
EXP = miluv.DEFAULT_EXPERIMENT
DRONES = ("ifo001", "ifo002", "ifo003")


def _copy_data(tmp_path):
    """A writable copy of the data folder (the shipped files are read-only)."""
    dst = tmp_path / "miluv"
    for root, _, files in os.walk(DATA):
        rel = os.path.relpath(root, DATA)
        os.makedirs(dst / rel, exist_ok=True)
        for f in files:
            shutil.copyfile(os.path.join(root, f), dst / rel / f)
    return dst


def _edit_csv(path, edit):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    edit(rows)
    with open(path, "w", newline="") as f:
        csv.writer(f).writerows(rows)


# ---- loader on the shipped files ------------------------------------------------------------

@pytest.fixture(scope="module")
def exp():
    return miluv.load_experiment()


def test_row_counts(exp):
    assert exp.drones == DRONES
    assert {d: len(exp.mocap[d].t) for d in DRONES} == {"ifo001": 7844, "ifo002": 7821, "ifo003": 7772}
    assert exp.anchor_rows == {"ifo001": 65, "ifo002": 68, "ifo003": 61}
    assert {k: len(v.t) for k, v in exp.pairs.items()} == {
        ("ifo001", "ifo002"): 41, ("ifo001", "ifo003"): 42, ("ifo002", "ifo003"): 40}
    # each drone-to-drone event is logged by both drones: 2 x 123 rows in the files
    n_rows = 0
    for d in DRONES:
        with open(DATA / EXP / d / "uwb_range.csv", newline="") as f:
            n_rows += sum(int(r["from_id"]) >= 10 and int(r["to_id"]) >= 10 for r in csv.DictReader(f))
    assert n_rows == 2 * sum(len(v.t) for v in exp.pairs.values())
    assert exp.time_offset_s == pytest.approx(1706822508.042560815, abs=1e-6)
    for (di, dj), pr in exp.pairs.items():
        assert np.all(np.diff(pr.t) > 0)
        assert all(exp.tags[int(a)][0] == di and exp.tags[int(b)][0] == dj for a, b in zip(pr.tag_i, pr.tag_j))
        assert set(pr.from_id.tolist()) | set(pr.to_id.tolist()) <= set(exp.tags)


def test_quaternion_convention_reproduces_gt_range(exp):
    """Tag = r + C(q) arm with q in [x y z w] order reproduces gt_range; the transposed
    rotation (the other convention) does not, so the check discriminates."""
    for (di, dj), pr in exp.pairs.items():
        a, b = miluv.tag_positions(exp, pr.tag_i, pr.t), miluv.tag_positions(exp, pr.tag_j, pr.t)
        assert np.max(np.abs(np.linalg.norm(a - b, axis=-1) - pr.gt_range)) < 1e-6
        wrong = []
        for tags, drone in ((pr.tag_i, di), (pr.tag_j, dj)):
            r, q = miluv.interpolate_pose(exp.mocap[drone], pr.t)
            arms = np.stack([exp.tags[int(t)][1] for t in tags])
            wrong.append(r + np.einsum("kji,kj->ki", miluv.quaternion_to_rotation(q), arms))
        assert np.max(np.abs(np.linalg.norm(wrong[0] - wrong[1], axis=-1) - pr.gt_range)) > 0.05
    # [x y z w]: 90 deg about z maps body x to world y
    C = miluv.quaternion_to_rotation([0.0, 0.0, math.sin(math.pi / 4), math.cos(math.pi / 4)])
    np.testing.assert_allclose(C @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


def test_data_dir_resolution(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the default is the package's copy, wherever the command runs
    monkeypatch.delenv(miluv.DATA_DIR_ENV, raising=False)
    assert miluv.resolve_data_dir() == Path(miluv.DEFAULT_DATA_DIR).resolve()
    copy = _copy_data(tmp_path)
    monkeypatch.setenv(miluv.DATA_DIR_ENV, str(copy))
    assert miluv.resolve_data_dir() == copy.resolve()
    assert miluv.resolve_data_dir(copy.name) == copy.resolve()  # a relative path: the working directory's
    assert len(miluv.load_experiment().pairs) == 3


# ---- clear errors on missing or malformed files --------------------------------------------------

def test_missing_folder_and_file(tmp_path):
    with pytest.raises(miluv.MiluvDataError, match="data folder not found"):
        miluv.load_experiment(tmp_path / "nowhere")
    copy = _copy_data(tmp_path)
    os.remove(copy / EXP / "ifo002" / "mocap.csv")
    with pytest.raises(miluv.MiluvDataError, match=r"ifo002/mocap\.csv: motion-capture file not found"):
        miluv.load_experiment(copy)


def test_missing_column(tmp_path):
    copy = _copy_data(tmp_path)
    path = copy / EXP / "ifo001" / "uwb_range.csv"
    _edit_csv(path, lambda rows: rows[0].__setitem__(rows[0].index("gt_range"), "gt"))
    with pytest.raises(miluv.MiluvDataError, match=r"ifo001/uwb_range\.csv: missing column\(s\) gt_range"):
        miluv.load_experiment(copy)


def test_non_numeric_value(tmp_path):
    copy = _copy_data(tmp_path)
    path = copy / EXP / "ifo003" / "mocap.csv"

    def edit(rows):
        rows[3][rows[0].index("pose.position.y")] = "n/a"

    _edit_csv(path, edit)
    with pytest.raises(miluv.MiluvDataError, match=r"ifo003/mocap\.csv: row 3, column 'pose\.position\.y': 'n/a' is not a number"):
        miluv.load_experiment(copy)


def test_unknown_tag_id(tmp_path):
    copy = _copy_data(tmp_path)
    path = copy / EXP / "ifo002" / "uwb_range.csv"

    def edit(rows):
        rows[5][rows[0].index("to_id")] = "42"

    _edit_csv(path, edit)
    with pytest.raises(miluv.MiluvDataError, match=r"ifo002/uwb_range\.csv: row 5, column 'to_id': unknown UWB id 42"):
        miluv.load_experiment(copy)


def test_malformed_yaml(tmp_path):
    copy = _copy_data(tmp_path)
    text = (copy / "tags.yaml").read_text().replace("[0.16544, -0.15085, -0.03456]", "[0.16544, -0.15085]")
    (copy / "tags.yaml").write_text(text)
    with pytest.raises(miluv.MiluvDataError, match=r"tags\.yaml: drone 'ifo002', tag 20: lever arm .* not a list of 3"):
        miluv.load_experiment(copy)
    copy2 = _copy_data(tmp_path / "b")
    (copy2 / EXP / "timeshift.yaml").write_text("timeshift_s: 1706822508\n")
    with pytest.raises(miluv.MiluvDataError, match=r"timeshift\.yaml: timeshift_ns must be an integer"):
        miluv.load_experiment(copy2)


# ---- geometry helpers -----------------------------------------------------------------------------

def test_center_range_inverts_lever_geometry():
    import jax.numpy as jnp

    from circumnav_jax.studies.real_uwb import center_range, planar_range

    rng = np.random.default_rng(0)
    p = rng.uniform(-4, 4, (100, 2))
    p = p[np.linalg.norm(p, axis=-1) > 1.0]
    lever = rng.uniform(-0.3, 0.3, p.shape)
    rho = np.linalg.norm(p + lever, axis=-1)
    np.testing.assert_allclose(center_range(jnp.asarray(rho), jnp.asarray(lever), jnp.asarray(p)),
                               np.linalg.norm(p, axis=-1), atol=1e-9)
    # no usable direction: unchanged
    assert float(center_range(jnp.asarray(2.0), jnp.asarray([0.2, 0.1]), jnp.zeros(2))) == 2.0
    np.testing.assert_allclose(planar_range(jnp.asarray(5.0), jnp.asarray(3.0)), 4.0)
    assert float(planar_range(jnp.asarray(0.2), jnp.asarray(0.3))) == pytest.approx(0.1)


# ---- the study at small size ------------------------------------------------------------------------

METHODS = {"kf", "modified_kf", "bias_compensated_kf", "rls", "range_ekf"}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """3 VIO seeds, the a-priori noise (the noise fit is tested on its own below: it costs minutes)."""
    from circumnav_jax.studies import real_uwb as ru

    out = tmp_path_factory.mktemp("real_uwb")
    return ru.run(ru.StudyConfig(seeds=3, noise="prior"), out_dir=str(out), progress=False), out


def test_study_outputs(study):
    s, out = study
    assert set(s["rmse"]) == METHODS and set(s["rmse_steady"]) == METHODS and s["seconds"] > 0
    for k in ("rmse_ci", "rmse_steady_ci"):
        assert set(s[k]) == METHODS
        for m in METHODS:
            lo, hi = s[k][m]
            assert lo <= s[k.replace("_ci", "")][m] <= hi, (k, m)
    assert set(s["dead_reckoning"]) == {"whole", "steady"}
    assert set(s["pairs"]) == {"ifo001-ifo002", "ifo001-ifo003", "ifo002-ifo003"}
    for nm, p in s["pairs"].items():
        for m in METHODS:
            assert math.isfinite(p["rmse"][m]) and math.isfinite(p["rmse_steady"][m]), (nm, m)
            assert p[m]["updates"] > 10, (nm, m)  # the real ranges are taken (about 40 per pair)
        assert p["started_share"] == 1.0 and 0 < p["start_s"] < 40, nm
    for vn, v in s["variants"].items():
        assert all(math.isfinite(v["rmse"][m]) for m in METHODS), vn
    assert s["design"]["noise"] == "prior"
    for f in ("report.md", "results.json", "range_error_hist.png"):
        assert (out / f).is_file(), f
    assert len([f for f in s["figures"] if f.endswith(".png")]) >= 4
    assert "Discussion" in (out / "report.md").read_text()
    # the real ranges' statistics (PROVENANCE.md: robust sigma 0.09-0.13 m, 2.5-5 % above 0.5 m)
    r = s["range_error"]["all"]
    assert r["n"] == 123 and 0.05 < r["robust_sigma"] < 0.15 and r["skewness"] > 0
    assert s["simulation_table_i"]["source"].startswith("results.md")


def test_study_bounds(study):
    """Checks that can fail, each with its physical reason (measured margins in brackets).

    * perfect data (gt ranges, no VIO noise): RLS's regression and the range EKF's model are
      then exact, so their steady error is only what the geometry chain (time base,
      quaternions, lever arms, planar height, pairing, sign of p_ij) leaves: below 0.1 m
      for every pair [0.01-0.02]; the KFs keep a one-VIO-step lag: below 0.2 m [0.07-0.09].
    * on the real ranges every filter is at most a third of dead reckoning after 30 s (the
      issue's bound) [0.18-0.30 against 3.07 / 3].
    * the grid-posterior start beats the paper's x_hat_0 = 0 in the steady part for every
      filter (x_hat_0 = 0 spends the unobservable first seconds pulled to a wrong point)
      [0.18-0.30 against 0.38-0.44], and the lever arms in the model beat ignoring them
      (the tags sit up to 0.45 m apart) [against 0.36-0.44].
    """
    s, _ = study
    perfect = s["variants"]["perfect_data"]["per_pair_rmse_steady"]
    for nm in s["pairs"]:
        assert perfect[nm]["rls"] < 0.1 and perfect[nm]["range_ekf"] < 0.1, nm
        assert all(perfect[nm][m] < 0.2 for m in ("kf", "modified_kf", "bias_compensated_kf")), nm
    dr = s["dead_reckoning"]["steady"]
    var = s["variants"]
    for m in METHODS:
        assert s["rmse_steady"][m] <= dr / 3, (m, s["rmse_steady"][m], dr)
        assert s["rmse_steady"][m] < var["paper_start"]["rmse_steady"][m], m
        assert s["rmse_steady"][m] < var["lever_ignored"]["rmse_steady"][m], m


def test_study_other_experiment_and_bad_folders(tmp_path):
    """Any experiment folder in the MILUV layout: a copy under another name runs; a missing
    experiment or file is one clear error naming it."""
    from circumnav_jax.studies import real_uwb as ru

    data = _copy_data(tmp_path)
    os.rename(data / EXP, data / "my_flight")
    s = ru.run(ru.StudyConfig(seeds=1, noise="prior", variants=False, data_dir=str(data), experiment="my_flight"),
               progress=False)
    assert s["experiment"] == "my_flight" and set(s["rmse"]) == METHODS
    with pytest.raises(miluv.MiluvDataError, match="no_such_flight"):
        ru.run(ru.StudyConfig(seeds=1, noise="prior", data_dir=str(data), experiment="no_such_flight"), progress=False)
    os.remove(data / "my_flight" / "ifo002" / "mocap.csv")
    with pytest.raises(miluv.MiluvDataError, match="mocap.csv"):
        ru.run(ru.StudyConfig(seeds=1, noise="prior", data_dir=str(data), experiment="my_flight"), progress=False)


def test_noise_fit_recovers_the_vio_noise_and_writes_a_usable_file(tmp_path):
    """The maximum-likelihood fit, started from a VIO noise 10x too large (Sigma*_xi, the
    velocity rows' variance, 2e-3 instead of the simulated 2 vio_sigma^2 = 2e-4), moves it
    toward the truth and lowers the training loss (-log-likelihood per step); the fit-noise
    file it writes is read back by the study. The KF's xi rows see the VIO displacement
    directly, which makes Sigma*_xi the one field whose true value is known here."""
    import jax
    import jax.numpy as jnp

    from circumnav_jax.studies.real_uwb import noise_fit
    from circumnav_jax.studies.real_uwb.data import prepare
    from circumnav_jax.studies.real_uwb.setup import INIT_PARAMS, prior_event_params

    exp = miluv.load_experiment()
    names, arrays, times, p_agents, _ = prepare(exp)
    jarr = jax.tree_util.tree_map(jnp.asarray, arrays)
    prior = prior_event_params(0.01)
    base = prior["modified_kf"]
    base = base._replace(rel=base.rel._replace(sigma_star=np.array([0.01, 2e-3, 2e-3])))
    keys = jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(5), s))(jnp.arange(1))
    fitted, hist, _ = noise_fit.fit_noise("modified_kf", base, jarr, jnp.asarray(times), jnp.asarray(p_agents), keys,
                                          INIT_PARAMS, (0.01, 0.0), np.ones((1, 3), bool), steps=30,
                                          learning_rate=0.1, k_init=int(arrays.ev_valid.sum(1).max()))
    assert hist[-1][0] < hist[0][0]
    xi = float(fitted["sigma_star_xi"][0])
    assert 2e-4 / 3 < xi < 2e-3 / 3, xi  # moved by more than 3x toward 2e-4 (30 steps of 0.1 in log space)
    path = tmp_path / "noise.json"
    path.write_text(json.dumps({"fitted": noise_fit.params_to_json({"modified_kf": fitted})}))
    ep = noise_fit.params_from_json(str(path), prior)
    assert float(ep["modified_kf"].rel.sigma_star[1]) == pytest.approx(xi)
    assert ep["kf"] is prior["kf"]
    path.write_text(json.dumps({"fitted": {"modified_kf": {"sigma_range": -1.0}}}))
    with pytest.raises(ValueError, match="sigma_range must be a positive number"):
        noise_fit.params_from_json(str(path), prior)
    path.write_text(json.dumps({"fitted": {"ukf": {}}}))
    with pytest.raises(ValueError, match="unknown method 'ukf'"):
        noise_fit.params_from_json(str(path), prior)


def test_fit_noise_command(tmp_path, capsys):
    """`circumnav fit-noise` on one method: a JSON file with the fitted fields, and `study
    real-uwb --noise FILE` accepts it; a bad method name is one clear error (exit 2)."""
    from circumnav_jax.cli import main as cli

    out = tmp_path / "noise.json"
    assert cli.main(["fit-noise", "--methods", "range_ekf", "--steps", "3", "--seeds", "1", "--out", str(out),
                     "--json"]) == 0
    doc = json.loads(out.read_text())
    assert set(doc["fitted"]) == {"range_ekf"} and doc["fitted"]["range_ekf"]["sigma_range"] > 0
    assert json.loads(capsys.readouterr().out)["experiment"] == EXP
    assert cli.main(["fit-noise", "--methods", "ukf", "--steps", "1"]) == 2
    assert "unknown method(s) ukf" in capsys.readouterr().err
    assert cli.main(["study", "relative-localization", "--noise", "prior"]) == 2
    assert "real-uwb study only" in capsys.readouterr().err
