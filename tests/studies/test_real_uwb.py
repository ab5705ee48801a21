"""The MILUV loader (on the shipped files and on broken copies) and the real-uwb study."""

import csv
import math
import os
import shutil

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
    monkeypatch.chdir(tmp_path)  # relative paths are from the repository root, not the working directory
    monkeypatch.delenv(miluv.DATA_DIR_ENV, raising=False)
    assert miluv.resolve_data_dir() == (miluv.repository_root() / miluv.DEFAULT_DATA_DIR).resolve()
    copy = _copy_data(tmp_path)
    monkeypatch.setenv(miluv.DATA_DIR_ENV, str(copy))
    assert miluv.resolve_data_dir() == copy.resolve()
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

@pytest.fixture(scope="module")
def study(tmp_path_factory):
    from circumnav_jax.studies import real_uwb as ru

    out = tmp_path_factory.mktemp("real_uwb")
    return ru.run(ru.StudyConfig(seeds=3), out_dir=str(out)), out


def test_study_outputs(study):
    s, out = study
    methods = {"kf", "modified_kf", "bias_compensated_kf", "rls"}
    assert set(s["rmse"]) == methods and s["seconds"] > 0
    assert set(s["pairs"]) == {"ifo001-ifo002", "ifo001-ifo003", "ifo002-ifo003"}
    for nm, p in s["pairs"].items():
        for m in methods:
            assert math.isfinite(p["rmse"][m]) and math.isfinite(p["rmse_steady"][m]), (nm, m)
            lo, hi = p[m]["rmse_ci"]
            assert lo <= p["rmse"][m] <= hi
    for vn, v in s["variants"].items():
        assert all(math.isfinite(v["rmse"][m]) for m in methods), vn
    for f in ("report.md", "results.json", "error_vs_time.png", "range_error_hist.png",
              "xy_estimates_ifo001-ifo002.png"):
        assert (out / f).is_file(), f
    assert "Discussion" in (out / "report.md").read_text()
    # the real ranges' statistics (PROVENANCE.md: robust sigma 0.09-0.13 m, 2.5-5 % above 0.5 m)
    r = s["range_error"]["all"]
    assert r["n"] == 123 and 0.05 < r["robust_sigma"] < 0.15 and r["skewness"] > 0
    assert s["simulation_table_i"]["source"].startswith("results.md")


def test_study_bounds(study):
    """Checks that can fail, each with its physical reason.

    * perfect data (gt ranges, no VIO noise, true lever direction): RLS's regression
      y_k = p_{k-1}'delta_k is then exact, so its steady error is only what the geometry
      chain (time base, quaternions, lever arms, planar height, pairing, sign of p_ij)
      leaves: below 0.1 m for every pair.
    * ranges every 0.1 s on the real trajectories (the filters' design rate): every filter
      must beat dead-reckoned VIO from xhat_0 = 0, whose error is the initial distance
      (2-4 m) plus drift.
    * on the real ranges RLS (the one method whose model holds at ~1 s steps) beats
      dead-reckoned VIO in every pair.
    * a fixed 0.1 s period with NaN ranges would update almost never (the design reason
      for event-driven steps).
    """
    s, _ = study
    perfect = s["variants"]["perfect_data"]["per_pair_rmse_steady"]
    dense = s["variants"]["dense_gaussian_ranges"]["per_pair_rmse_steady"]
    for nm, p in s["pairs"].items():
        assert perfect[nm]["rls"] < 0.1, nm
        vio = p["vio_only"]["rmse_steady"]
        for m in ("kf", "modified_kf", "bias_compensated_kf", "rls"):
            assert dense[nm][m] < vio, (nm, m, dense[nm][m], vio)
        assert p["rls"]["rmse_steady"] < vio, nm
        fp = s["fixed_period_usable_updates"][nm]
        assert fp["usable_updates"] <= 5 < fp["event_driven_updates"]
