"""``circumnav import-flight`` on a synthetic flight (tests/data/make_flight_fixture.py: three
ULogs with known trajectories, one LinkTrack capture with ranges = tag distances + N(0, 0.02^2)),
read back by the real-uwb study's own loader and run through the study.

Tolerances:

* a range against the true tag distance: 5 sigma + 0.5 mm (the noise, sigma = 0.02 m, and the
  protocol's mm quantisation);
* ``gt_range`` (the tags in the ULog poses) against the true tag distance: 0.5 mm. Its error is
  the float32 storage of the ULog (< 1e-6 m here), the linear interpolation of the 25 Hz
  positions (chord error R w^2 dt^2 / 8 < 1e-4 m on these circles) and of the 50 Hz attitude
  (lever arms <= 0.1 m: < 1e-6 m);
* the mocap pose against the truth at its own sample times: 2e-6 m (float32 storage only).
"""

import contextlib
import csv
import importlib.util
import io
import json
import pathlib

import numpy as np
import pytest

from circumnav_jax.cli.main import main
from circumnav_jax.datasets import miluv

DATA = pathlib.Path(__file__).resolve().parent.parent / "data"
_spec = importlib.util.spec_from_file_location("make_flight_fixture", DATA / "make_flight_fixture.py")
mf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mf)

OFFSET = ["--uwb-offset", str(-mf.UWB_CLOCK_AHEAD)]


def _run(argv):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = main(argv)
    return code, out.getvalue()


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    base = tmp_path_factory.mktemp("flight")
    f = mf.write_flight(base / "in", duration=40.0)
    code, out = _run(["import-flight", *f["args"], *OFFSET, "--out", str(base / "data"), "--experiment", "my_flight",
                      "--json"])
    assert code == 0, out
    f["summary"] = json.loads(out)
    f["data"] = base / "data"
    f["exp"] = miluv.load_experiment(base / "data", "my_flight")
    return f


def _truth_distance(exp, pr):
    tau = pr.t + exp.time_offset_s
    a = np.stack([mf.tag_position(exp.tags[int(i)][0], [t])[0] for i, t in zip(pr.tag_i, tau)])
    b = np.stack([mf.tag_position(exp.tags[int(j)][0], [t])[0] for j, t in zip(pr.tag_j, tau)])
    return np.linalg.norm(a - b, axis=-1)


def test_ranges_match_the_trajectory_distances(flight):
    exp = flight["exp"]
    assert exp.drones == ("A", "B", "C")
    assert set(exp.pairs) == {("A", "B"), ("A", "C"), ("B", "C")}
    for (di, dj), pr in exp.pairs.items():
        truth = _truth_distance(exp, pr)
        e = pr.range - truth
        assert np.max(np.abs(e)) < 5 * mf.SIGMA + 5e-4, (di, dj)
        assert 0.8 * mf.SIGMA < np.std(e) < 1.25 * mf.SIGMA and abs(np.mean(e)) < 0.005, (di, dj)
        assert np.max(np.abs(pr.gt_range - truth)) < 5e-4, (di, dj)
        np.testing.assert_array_equal(pr.range, pr.range_raw)
        np.testing.assert_allclose(pr.bias, pr.range - pr.gt_range, atol=1e-12)
    # the lever arms: from the tags file for A and B, zero for C (--tag-map 2=C); tag = 100 + node
    for d, node in mf.NODES.items():
        drone, arm = exp.tags[100 + node]
        assert drone == d and np.array_equal(arm, mf.ARMS[d])


def test_every_range_inside_the_pose_span_is_kept_once(flight):
    """The events written are exactly the capture's ranges whose time lies where every drone
    has a pose (on the aligned clock): none lost, none invented, none twice."""
    exp, s = flight["exp"], flight["summary"]
    lo = max(m.t[0] for m in exp.mocap.values()) + exp.time_offset_s
    hi = min(m.t[-1] for m in exp.mocap.values()) + exp.time_offset_s
    want = {(round(tau * 1000), a, b) for _, truths in mf.capture_frames(40.0) for tau, a, b in truths
            if lo - 1e-9 <= tau <= hi + 1e-9}
    got = [(round((t + exp.time_offset_s) * 1000), exp.tags[int(f)][0], exp.tags[int(g)][0])
           for pr in exp.pairs.values() for t, f, g in zip(pr.t, pr.from_id, pr.to_id)]
    assert len(got) == len(set(got)) and set(got) == want
    r = s["ranges"]
    assert r["read"] == flight["ranges"] and r["kept"] == len(want)
    assert r["dropped"]["outside_poses"] == flight["ranges"] - len(want) > 0
    assert sum(r["dropped"].values()) == r["dropped"]["outside_poses"]
    assert s["pairs"] == {miluv.pair_name(*k): len(v.t) for k, v in exp.pairs.items()}
    # each event is in the files of both its drones, as in MILUV
    for d in exp.drones:
        with open(flight["data"] / "my_flight" / d / "uwb_range.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == sum(len(pr.t) for k, pr in exp.pairs.items() if d in k)


def test_mocap_is_the_ulog_pose_on_the_common_clock(flight):
    exp = flight["exp"]
    for d, m in exp.mocap.items():
        p, yaw = mf.truth(d, m.t + exp.time_offset_s)
        assert np.max(np.abs(m.position - p)) < 2e-6, d
        x, y, z, w = m.quaternion.T
        assert np.max(np.abs(x)) < 1e-6 and np.max(np.abs(y)) < 1e-6, d  # roll = pitch = 0
        dyaw = np.angle(np.exp(1j * (2 * np.arctan2(z, w) - yaw)))
        assert np.max(np.abs(dyaw)) < 1e-5, d
    # t = 0 is the first pose of any drone: C's, whose log started 0.3 s before A's; its first
    # position inside the attitude samples is 0.24 s after its log start
    assert exp.time_offset_s == pytest.approx(0.24 + mf.LOG_START["C"], abs=1e-9)
    assert min(m.t[0] for m in exp.mocap.values()) == pytest.approx(0.0, abs=1e-12)


def test_provenance_says_the_ground_truth_is_px4s_estimate(flight):
    root, s = flight["data"], flight["summary"]
    for p in (root / "PROVENANCE.md", root / "my_flight" / "PROVENANCE.md"):
        text = p.read_text()
        assert "PX4" in text and "not motion capture" in text, p
    doc = json.loads((root / "my_flight" / "import.json").read_text())
    assert doc["clock"]["uwb_offset_s"] == -mf.UWB_CLOCK_AHEAD and doc["clock"]["uwb_offset_source"] == "given"
    assert doc["clock"]["ulog_offsets_s"] == {"A": 0.0, "B": 0.7, "C": -0.3}
    assert doc == s and s["capture"]["bytes_skipped"] == 37


def test_auto_offset_recovers_the_capture_clock(flight, tmp_path):
    code, out = _run(["import-flight", *flight["args"], "--uwb-offset", "auto", "--out", str(tmp_path / "d"), "--json"])
    assert code == 0, out
    s = json.loads(out)
    assert abs(s["clock"]["uwb_offset_s"] + mf.UWB_CLOCK_AHEAD) < 0.01
    assert s["clock"]["uwb_offset_source"] == "auto"
    assert s["clock"]["alignment"]["median_abs_residual_m"] < mf.SIGMA
    assert s["pairs"] == flight["summary"]["pairs"]


def test_misaligned_ulog_clock_shows_in_the_residuals(flight, tmp_path):
    """Without B's log offset B's pose is 0.7 s late: its ranges disagree with the estimate by
    decimetres (so the offset is applied, and the residual reported says when it is wrong)."""
    args = list(flight["args"])
    i = args.index("B=0.7")
    del args[i - 1:i + 1]
    code, out = _run(["import-flight", *args, *OFFSET, "--out", str(tmp_path / "d"), "--json"])
    assert code == 0, out
    assert json.loads(out)["ranges"]["median_abs_range_minus_estimate_m"] > 0.1
    assert flight["summary"]["ranges"]["median_abs_range_minus_estimate_m"] < mf.SIGMA


def test_the_real_uwb_study_runs_on_the_imported_flight(flight):
    from circumnav_jax.studies import real_uwb as ru

    s = ru.run(ru.StudyConfig(seeds=1, noise="prior", variants=False, data_dir=str(flight["data"]),
                              experiment="my_flight"), progress=False)
    assert s["experiment"] == "my_flight" and set(s["rmse"]) == set(ru.METHODS)
    dr = s["dead_reckoning"]["steady"]
    for m in ru.METHODS:  # the ranges are consistent with the poses: every filter beats dead reckoning
        assert np.isfinite(s["rmse_steady"][m]) and s["rmse_steady"][m] < dr / 5, (m, s["rmse_steady"][m], dr)
