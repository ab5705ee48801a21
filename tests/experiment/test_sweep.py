"""Sweeps: grid parsing, one compiled function per sweep, interruption and resume with identical numbers."""

import jax
import numpy as np
import pytest

from circumnav_jax.experiment import sweep
from circumnav_jax.sim.scenario import Scenario, default_params
from circumnav_jax.studies import relative_localization as rl
from circumnav_jax.studies.registry import SWEEP_STUDIES

RL = SWEEP_STUDIES["relative-localization"]

SC = Scenario(n_agents=2, n_steps=200, dt=0.1, burn_in_s=5.0)
GRID = {"a": np.linspace(0.01, 0.5, 3), "vio_sigma": np.array([0.005, 0.01])}
METRICS = ("mse_steady", "radial_steady", "nees_steady", "nis_steady")


def test_parse_param():
    n, v = sweep.parse_param("a=0.01:0.5:20", RL)
    assert n == "a" and v.size == 20 and v[0] == 0.01 and v[-1] == 0.5
    n, v = sweep.parse_param("vio_sigma=0.005,0.01", RL)
    np.testing.assert_array_equal(v, [0.005, 0.01])
    for bad in ("a", "nope=1,2", "a=1:2", "a=x,y", "a=0:1:0", "a=nan"):
        with pytest.raises(ValueError):
            sweep.parse_param(bad, RL)


@pytest.fixture(scope="module")
def full_and_resumed(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweeps")
    spec = sweep.SweepSpec("relative-localization", GRID, trials=5, seed=2, grid_rows=2, trial_chunk=3)
    full = sweep.run_sweep(spec, str(d / "full.zarr"), study=RL, scenario=SC, progress=False)
    part = sweep.run_sweep(spec, str(d / "resumed.zarr"), study=RL, scenario=SC, progress=False,
                           max_blocks=2)  # "crash"
    rest = sweep.run_sweep(spec, str(d / "resumed.zarr"), study=RL, scenario=SC, progress=False)
    return d, spec, full, part, rest


def test_interrupted_sweep_resumes_with_identical_numbers(full_and_resumed):
    d, spec, full, part, rest = full_and_resumed
    assert full["complete"] and full["blocks"] == 4 and not part["complete"] and part["blocks_done"] == 2
    assert rest["complete"] and rest["blocks_skipped"] == 2 and rest["blocks_computed_now"] == 2
    a, b = sweep.open_sweep(str(d / "full.zarr")), sweep.open_sweep(str(d / "resumed.zarr"))
    for m in METRICS:
        assert not np.any(np.isnan(a[m].values))
        np.testing.assert_array_equal(a[m].values, b[m].values)  # bit for bit: same blocks, same function
    assert a.attrs["seed"] == 2 and a.attrs["study"] == "relative-localization" and a.attrs["git_commit"]
    assert a["mse_steady"].dims == ("a", "vio_sigma", "trial", "method")


def test_sweep_values_are_the_study_trial_at_each_grid_point(full_and_resumed):
    d, spec, *_ = full_and_resumed
    ds = sweep.open_sweep(str(d / "full.zarr"))
    p = default_params()
    p = sweep.set_param(sweep.set_param(p, "a", np.asarray(GRID["a"][2])), "vio_sigma", np.asarray(GRID["vio_sigma"][1]))
    key = jax.random.fold_in(jax.random.PRNGKey(2), 4)  # trial 4: in the last, padded trial block
    out = jax.jit(lambda k: rl.trial(k, p, SC))(key)
    for i, m in enumerate(rl.METHODS):
        np.testing.assert_allclose(ds["mse_steady"].values[2, 1, 4, i], float(out[m]["mse_steady"]), rtol=1e-12)


def test_block_sizes_do_not_change_the_numbers(full_and_resumed, tmp_path):
    d, spec, *_ = full_and_resumed
    other = spec._replace(grid_rows=1, trial_chunk=5)
    sweep.run_sweep(other, str(tmp_path / "other.zarr"), study=RL, scenario=SC, progress=False)
    a, b = sweep.open_sweep(str(d / "full.zarr")), sweep.open_sweep(str(tmp_path / "other.zarr"))
    for m in METRICS:  # same draws; only XLA's vector width may differ between block shapes
        np.testing.assert_allclose(a[m].values, b[m].values, rtol=1e-12, atol=1e-14)


def test_a_different_sweep_in_the_same_store_is_refused(full_and_resumed):
    d, spec, *_ = full_and_resumed
    with pytest.raises(ValueError, match="different sweep"):
        sweep.run_sweep(spec._replace(trials=6), str(d / "full.zarr"), study=RL, scenario=SC, progress=False)


def test_a_local_dask_cluster_gives_identical_numbers(full_and_resumed, tmp_path):
    from distributed import Client, LocalCluster

    d, spec, *_ = full_and_resumed
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        r = sweep.run_sweep(spec, str(tmp_path / "dask.zarr"), study=RL, scenario=SC, progress=False, scheduler=client)
    assert r["complete"] and r["blocks_computed_now"] == 4
    a, b = sweep.open_sweep(str(d / "full.zarr")), sweep.open_sweep(str(tmp_path / "dask.zarr"))
    for m in METRICS:
        np.testing.assert_array_equal(a[m].values, b[m].values)


def test_the_adapter_is_named_hashed_by_name_and_pickles():
    import cloudpickle

    from circumnav_jax.studies.registry import sweep_study

    assert set(SWEEP_STUDIES) == {"relative-localization", "dkf-occlusion", "circumnavigation"}
    assert all(s.name == n for n, s in SWEEP_STUDIES.items())
    back = cloudpickle.loads(cloudpickle.dumps(RL))  # what a Dask worker receives
    assert back == RL and hash(back) == hash(RL) and back.name == "relative-localization"
    assert sorted(back.parameters) == sweep.parameters(RL)
    with pytest.raises(ValueError, match="sweeps support"):
        sweep_study("nope")


def test_the_spec_and_the_adapter_must_name_the_same_study(tmp_path):
    spec = sweep.SweepSpec("relative-localization", GRID, trials=2)
    with pytest.raises(ValueError, match="adapter"):
        sweep.run_sweep(spec, str(tmp_path / "x.zarr"), study=SWEEP_STUDIES["dkf-occlusion"], scenario=SC)
    assert not (tmp_path / "x.zarr").exists()


def test_sweep_bias_study_writes_figures_and_table(tmp_path):
    from circumnav_jax.studies import sweep_bias

    s = sweep_bias.run(str(tmp_path), a_values=[0.01, 0.3], vio_values=[0.005, 0.02], trials=4, scenario=SC,
                       progress=False, trial_chunk=4)
    for f in s["figures"]:
        assert (tmp_path / f).stat().st_size > 0
    assert set(s["figures"]) == {"heatmap_rmse.png", "heatmap_radial_bias.png", "vs_vio_sigma.png"}
    assert "| VIO sigma |" in (tmp_path / "report.md").read_text()
    # only the modified KF depends on a: the classical KF's numbers are identical along a
    kf = np.asarray(s["rmse_steady"]["kf"])
    np.testing.assert_array_equal(kf[0], kf[1])
    assert not np.array_equal(np.asarray(s["rmse_steady"]["modified_kf"])[0], np.asarray(s["rmse_steady"]["modified_kf"])[1])


def _check_store_metadata(path, study):
    """The store's metadata is consolidated and complete, and every variable and coordinate
    has units and a long name."""
    import json
    import os

    import xarray as xr

    meta = json.load(open(os.path.join(path, ".zmetadata")))["metadata"]
    plain = xr.open_zarr(path, consolidated=False)
    cons = xr.open_zarr(path, consolidated=True)
    assert set(cons.variables) == set(plain.variables)
    for name, v in plain.variables.items():
        assert f"{name}/.zarray" in meta and f"{name}/.zattrs" in meta
        assert cons[name].attrs == v.attrs  # the consolidated copy is current
        assert isinstance(v.attrs.get("units"), str) and v.attrs.get("long_name"), (study.name, name, v.attrs)
    for n in json.loads(plain.attrs["grid"]):
        assert plain[n].attrs["units"] == study.parameters[n].units
    for m in study.variables:
        if m in plain:
            assert (plain[m].attrs["units"], plain[m].attrs["long_name"]) == study.variables[m]
            assert plain[m].dtype == np.float64  # units such as "s" are not decoded as times
    return plain


def test_stores_are_consolidated_with_units_and_long_names(full_and_resumed, tmp_path):
    import os
    import shutil

    d, *_ = full_and_resumed
    for store in ("full.zarr", "resumed.zarr"):  # made in one run; interrupted and resumed
        ds = _check_store_metadata(str(d / store), RL)
    assert ds["mse_steady"].attrs == {"units": "m^2",
                                      "long_name": "steady-state mean squared error of the relative position"}
    assert ds["a"].attrs["units"] == "1" and ds["vio_sigma"].attrs["units"] == "m"
    # a store without consolidated metadata or attributes (an older one) gets both when re-run
    old = tmp_path / "old.zarr"
    shutil.copytree(d / "full.zarr", old)
    os.remove(old / ".zmetadata")
    with open(old / "mse_steady" / ".zattrs", "w") as f:
        f.write('{"_ARRAY_DIMENSIONS": ["a", "vio_sigma", "trial", "method"]}')
    assert "units" not in sweep.open_sweep(str(old))["mse_steady"].attrs  # read without consolidation
    spec = full_and_resumed[1]
    r = sweep.run_sweep(spec, str(old), study=RL, scenario=SC, progress=False)
    assert r["blocks_computed_now"] == 0 and r["blocks_skipped"] == 4
    _check_store_metadata(str(old), RL)


@pytest.mark.parametrize("name,grid,scenario", [
    ("dkf-occlusion", {"epsilon": np.array([0.1, 0.9]), "occlusion_fraction": np.array([0.0, 0.3])},
     Scenario(n_agents=2, n_steps=300, dt=0.1, burn_in_s=10.0, record_every=2)),
    ("circumnavigation", {"kp": np.array([0.5, 1.5]), "fail_time": np.array([20.0, 60.0])},
     Scenario(n_agents=3, n_steps=450, dt=0.1, burn_in_s=30.0, record_every=5)),
])
def test_every_adapter_writes_units_and_long_names(name, grid, scenario, tmp_path):
    """The store of each adapter (made, nothing computed: max_blocks=0) has every variable's
    units and long name, consolidated; every sweepable parameter and metric has them."""
    study = SWEEP_STUDIES[name]
    spec = sweep.SweepSpec(name, grid, trials=2, grid_rows=1, trial_chunk=2)
    r = sweep.run_sweep(spec, str(tmp_path / "s.zarr"), study=study, scenario=scenario, progress=False, max_blocks=0)
    assert r["blocks_done"] == 0
    ds = _check_store_metadata(str(tmp_path / "s.zarr"), study)
    _, _, metric_names, trial_metrics = study.metrics(scenario)
    assert set(metric_names) | set(trial_metrics) <= set(ds.data_vars)


def test_every_parameter_and_metric_of_every_study_has_units():
    for study in SWEEP_STUDIES.values():
        attrs = sweep.variable_attrs(study, sorted(study.parameters))
        assert all(isinstance(a["units"], str) and a["long_name"] for a in attrs.values())
        assert {"trial", "method", "done"} <= set(attrs)
    assert attrs["epsilon"] == {"units": "1", "long_name": "consensus gain epsilon of the DKF"}  # circumnavigation
    assert attrs["reform"]["units"] == "s" and attrs["kp"]["units"] == "1/s^2"
    import dataclasses

    bare = dataclasses.replace(RL, variables={})
    with pytest.raises(ValueError, match="mse_steady.*no units"):
        sweep.variable_attrs(bare, ["a"])


def test_sweep_progress_shows_compiling_and_the_count(full_and_resumed, tmp_path, capsys):
    d, spec, *_ = full_and_resumed  # same block shape: compiled already
    r = sweep.run_sweep(spec, str(tmp_path / "p.zarr"), study=RL, scenario=SC, progress=True, max_blocks=1)
    err = capsys.readouterr().err
    assert r["blocks_computed_now"] == 1
    assert "sweep relative-localization" in err and "compiling" in err and "1/1" in err
    sweep.run_sweep(spec, str(tmp_path / "p.zarr"), study=RL, scenario=SC, progress=False)
    assert capsys.readouterr().err == ""
