"""Sweeps of the dkf-occlusion and circumnavigation studies and the sweep studies on them (tiny sizes).

Every sweep here uses blocks of (1 grid row x 2 values x 2 trials), so each study's block
function is compiled once (in one test) and serves the sweep, its resumed copy and the sweep study.
"""

import jax
import numpy as np
import pytest

from circumnav_jax.cli import main as cli
from circumnav_jax.experiment import sweep
from circumnav_jax.sim.scenario import Scenario, default_params
from circumnav_jax.studies import circumnavigation as cn, dkf_occlusion as dk
from circumnav_jax.studies.dkf_occlusion import sweep as dk_sweep
from circumnav_jax.studies.registry import SWEEP_STUDIES

DK, CN = SWEEP_STUDIES["dkf-occlusion"], SWEEP_STUDIES["circumnavigation"]

SC_DKF = Scenario(n_agents=2, n_steps=300, dt=0.1, burn_in_s=10.0, record_every=2)
SC_CN = Scenario(n_agents=3, n_steps=450, dt=0.1, burn_in_s=30.0, record_every=5)
DKF_GRID = {"epsilon": np.array([0.1, 0.9]), "occlusion_fraction": np.array([0.0, 0.3])}
CN_GRID = {"kp": np.array([0.5, 1.5]), "kv": np.array([1.0, 2.5])}


def test_dkf_sweep_resumes_computes_the_study_trial_and_feeds_sweep_dkf(tmp_path):
    # one test rather than a fixture shared by several: under pytest-xdist each study's
    # block function is then compiled in one worker only
    d = tmp_path
    spec = sweep.SweepSpec("dkf-occlusion", DKF_GRID, trials=3, seed=3, grid_rows=1, trial_chunk=2)
    full = sweep.run_sweep(spec, str(d / "full.zarr"), study=DK, scenario=SC_DKF, progress=False)
    part = sweep.run_sweep(spec, str(d / "resumed.zarr"), study=DK, scenario=SC_DKF, progress=False,
                           max_blocks=3)  # "crash"
    rest = sweep.run_sweep(spec, str(d / "resumed.zarr"), study=DK, scenario=SC_DKF, progress=False)
    assert full["complete"] and full["blocks"] == 4 and not part["complete"] and part["blocks_done"] == 3
    assert rest["complete"] and rest["blocks_skipped"] == 3 and rest["blocks_computed_now"] == 1
    a, b = sweep.open_sweep(str(d / "full.zarr")), sweep.open_sweep(str(d / "resumed.zarr"))
    assert a["mse_occluded"].dims == ("epsilon", "occlusion_fraction", "trial", "method")
    assert a["occluded_share"].dims == ("epsilon", "occlusion_fraction", "trial")
    assert list(a["method"].values) == list(dk.METHODS) and a.attrs["study"] == "dkf-occlusion"
    for m in ("mse_occluded", "mse_visible", "anees", "occluded_share"):
        np.testing.assert_array_equal(a[m].values, b[m].values)  # bit for bit after the interruption
    # no box: nothing hidden, the occluded metric is NaN; with a box every number is finite
    occ = a["mse_occluded"].values
    assert np.all(np.isnan(occ[:, 0])) and np.all(np.isfinite(occ[:, 1]))
    assert np.all(a["occluded_share"].values[:, 0] == 0) and np.all(a["occluded_share"].values[:, 1] > 0.15)
    # the local KF and the oracle do not use epsilon (common random numbers across the grid)
    for m in ("local_kf", "centralized_kf"):
        i = list(dk.METHODS).index(m)
        np.testing.assert_array_equal(occ[0, 1, :, i], occ[1, 1, :, i])
    i = list(dk.METHODS).index("event_dkf")
    assert not np.array_equal(occ[0, 1, :, i], occ[1, 1, :, i])

    # one grid point is the study's own trial at the same parameter values and key
    args = sweep.base_args(DK, SC_DKF, default_params())
    args = sweep.set_value(DK, args, "epsilon", np.asarray(0.9))
    args = sweep.set_value(DK, args, "occlusion_fraction", np.asarray(0.3))
    key = jax.random.fold_in(jax.random.PRNGKey(3), 2)  # trial 2: in the last, padded trial block
    out = jax.jit(lambda k: dk.trial(k, args.params, args.ol, args.dkf, SC_DKF))(key)
    n_occ, n_vis = float(out["diag"]["n_occ"].sum()), float(out["diag"]["n_vis"].sum())
    for i, m in enumerate(dk.METHODS):
        np.testing.assert_allclose(a["mse_occluded"].values[1, 1, 2, i], float(out[m]["sse_occ"].sum()) / n_occ,
                                   rtol=1e-12)
        np.testing.assert_allclose(a["mse_visible"].values[1, 1, 2, i], float(out[m]["sse_vis"].sum()) / n_vis,
                                   rtol=1e-12)

    # the sweep study (same block shape: no new compilation) writes its figures and report
    from circumnav_jax.studies import sweep_dkf

    out_dir = d / "study"
    s = sweep_dkf.run(str(out_dir), eps_values=[0.1, 0.5], frac_values=[0.15, 0.3], trials=2, scenario=SC_DKF,
                      progress=False, trial_chunk=2)
    assert set(s["figures"]) == {"heatmap_rmse_occluded.png", "vs_occlusion_fraction.png"}
    for f in s["figures"]:
        assert (out_dir / f).stat().st_size > 0
    assert "| occlusion fraction |" in (out_dir / "report.md").read_text()
    assert (out_dir / "results.json").exists()
    assert np.all(np.isfinite(s["rmse_occluded"]["ci_dkf"]))
    share = s["measured_occluded_share"]
    assert share[0] < share[1]


def test_cn_sweep_computes_the_study_trial_and_feeds_sweep_formation(tmp_path):
    d = tmp_path
    spec = sweep.SweepSpec("circumnavigation", CN_GRID, trials=3, seed=4, grid_rows=1, trial_chunk=2)
    full = sweep.run_sweep(spec, str(d / "full.zarr"), study=CN, scenario=SC_CN, progress=False)
    assert full["complete"] and full["blocks"] == 4
    ds = sweep.open_sweep(str(d / "full.zarr"))
    assert ds["radius_rms"].dims == ("kp", "kv", "trial", "method") and list(ds["method"].values) == ["ci_dkf"]
    args = sweep.base_args(CN, SC_CN, default_params())
    args = sweep.set_value(CN, args, "kp", np.asarray(0.5))
    args = sweep.set_value(CN, args, "kv", np.asarray(2.5))
    key = jax.random.fold_in(jax.random.PRNGKey(4), 2)  # trial 2: in the last, padded trial block
    out = jax.jit(lambda k: cn.trial(k, args.params, args.cl, SC_CN, "ci_dkf"))(key)
    for m in ("radius_rms", "spacing_mean", "reform", "target_mse", "min_sep", "effort"):
        np.testing.assert_allclose(ds[m].values[0, 1, 2, 0], float(out[m]), rtol=1e-12)
    assert set(np.unique(ds["success"].values)) <= {0.0, 1.0}
    assert not np.array_equal(ds["radius_rms"].values[0], ds["radius_rms"].values[1])  # kp matters

    from circumnav_jax.studies import sweep_formation

    out_dir = d / "study"
    grids = {"kp_kv": {"kp": [1.0, 1.5], "kv": [1.5, 2.0]}, "krho_u1": {"k_rho": [0.3, 0.6], "U1": [2.0, 3.0]}}
    s = sweep_formation.run(str(out_dir), grids=grids, trials=2, scenario=SC_CN, progress=False, trial_chunk=2)
    assert set(s["figures"]) == {"heatmap_kp_kv.png", "heatmap_krho_u1.png"}
    for f in s["figures"]:
        assert (out_dir / f).stat().st_size > 0
    text = (out_dir / "report.md").read_text()
    assert "## kp x kv" in text and "## k_rho x U1" in text
    assert np.all(np.isfinite(s["grids"]["kp_kv"]["radius_rms"])) and (out_dir / "results.json").exists()


def test_occlusion_fraction_geometry():
    args = sweep.base_args(DK, SC_DKF)
    f0 = float(dk_sweep.occlusion_fraction(args.ol.occluders.boxes))
    np.testing.assert_allclose(f0, np.arctan2(0.7, 0.8) / np.pi)  # the study's 1.4 m box at 0.9 m
    boxes = dk_sweep.box_half_length_for_fraction(args.ol.occluders.boxes, f0)
    np.testing.assert_allclose(boxes, args.ol.occluders.boxes, atol=1e-12)
    np.testing.assert_allclose(dk_sweep.occlusion_fraction(dk_sweep.box_half_length_for_fraction(boxes, 0.1)), 0.1)


def test_cn_parameters_land_where_they_say():
    a = sweep.base_args(CN, SC_CN)
    a = sweep.set_value(CN, a, "fail_time", np.asarray(20.0))
    a = sweep.set_value(CN, a, "loss", np.asarray(0.2))
    a = sweep.set_value(CN, a, "U1", np.asarray(3.0))
    np.testing.assert_array_equal(a.cl.fail_time, [np.inf, 20.0, np.inf])
    assert float(a.cl.comm.loss) == 0.2 and float(a.cl.control.u1_max) == 3.0
    g = sweep.set_value(CN, jax.tree_util.tree_map(lambda v: np.broadcast_to(v, (2,) + np.shape(v)),
                                                   sweep.base_args(CN, SC_CN)),
                        "fail_time", np.array([10.0, 30.0]))  # with a leading grid axis
    np.testing.assert_array_equal(g.cl.fail_time[:, 1], [10.0, 30.0])


def test_unknown_parameters_list_the_valid_names(tmp_path, capsys):
    with pytest.raises(ValueError, match="occlusion_fraction"):
        sweep.parse_param("kp=1,2", DK)
    with pytest.raises(ValueError, match="k_rho"):
        sweep.parse_param("occlusion_fraction=0.1", CN)
    with pytest.raises(ValueError, match="choose from"):
        sweep.run_sweep(sweep.SweepSpec("circumnavigation", {"nope": np.array([1.0])}, 2), str(tmp_path / "x.zarr"),
                        study=CN, scenario=SC_CN)
    with pytest.raises(ValueError, match="occlusion_fraction"):
        sweep.run_sweep(sweep.SweepSpec("dkf-occlusion", {"occlusion_fraction": np.array([0.45])}, 2),
                        str(tmp_path / "y.zarr"), study=DK, scenario=SC_DKF)
    assert cli.main(["sweep", "circumnavigation", "--param", "zz=1", "--out", str(tmp_path / "z.zarr")]) == 2
    err = capsys.readouterr().err
    assert "zz" in err and "kp" in err and "fail_time" in err
    # a different sweep in the same store is refused (max_blocks=0: the store only, nothing computed)
    spec = sweep.SweepSpec("circumnavigation", CN_GRID, trials=3, seed=4, grid_rows=1, trial_chunk=2)
    r = sweep.run_sweep(spec, str(tmp_path / "s.zarr"), study=CN, scenario=SC_CN, progress=False, max_blocks=0)
    assert r["blocks_done"] == 0 and not r["complete"]
    with pytest.raises(ValueError, match="different sweep"):
        sweep.run_sweep(spec._replace(seed=5), str(tmp_path / "s.zarr"), study=CN, scenario=SC_CN, progress=False)
    with pytest.raises(ValueError, match="different sweep"):  # other base parameters
        sweep.run_sweep(spec, str(tmp_path / "s.zarr"), study=CN, scenario=SC_CN, progress=False,
                        params=default_params()._replace(noise=default_params().noise._replace(uwb_sigma=0.2)))
