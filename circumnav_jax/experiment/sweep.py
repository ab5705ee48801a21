"""Parameter sweeps: a grid of array parameters x M trials, from one compiled function, into a
resumable xarray/Zarr store.

The engine knows no study: it receives a study adapter
(:class:`~circumnav_jax.experiment.sweep_grid.SweepStudy`: the study's sweepable parameters,
default scenario, trial arguments and per-trial metrics). The adapters live with their
studies (``circumnav_jax.studies.<study>.sweep``) and are looked up by name in
``circumnav_jax.studies.registry.SWEEP_STUDIES`` (``relative-localization``,
``dkf-occlusion``, ``circumnavigation``; the metrics of each are described there).

* A grid is given as ``name=lo:hi:n`` (linspace) or ``name=v1,v2,...`` per parameter
  (:func:`~circumnav_jax.experiment.sweep_grid.parse_param`); an unknown name is refused
  with the list of the study's names.
* The trial function returns per-trial scalars only (metrics reduced inside the compiled
  loop), so memory is O(grid x trials). One function, vmapped over a block of grid points and
  a block of trials (and split over the host devices along the trials), is compiled once per
  study, scenario and block shape and serves every block (the last blocks are padded).
* Trial t of every grid point uses ``fold_in(key, t)``: common random numbers across the
  grid, and numbers that do not depend on the block sizes.
* The store is a Zarr group written by xarray: one variable per metric with dimensions
  (swept parameters..., trial, method) (per-trial diagnostics without ``method``), a ``done``
  mask per block, and attributes recording the study, grid, seed, trials, scenario, package
  version and git commit; every variable and coordinate carries ``units`` and ``long_name``
  attributes (the metrics' from the adapter's ``variables``, the swept parameters' from their
  :class:`~circumnav_jax.experiment.sweep_grid.SweepParameter`, ``trial``/``method``/``done``
  from :data:`ENGINE_VARIABLES`), and the metadata is consolidated (``.zmetadata``, written
  when the store is made and again at the end of every run, so
  ``xr.open_zarr(store, consolidated=True)`` sees every variable; the block writes change no
  metadata). Re-running the same sweep skips finished blocks (an interrupted run
  loses at most the block in flight) and gives identical numbers; a different sweep in the
  same store is refused. Crash safety: the store is created beside its path and renamed into
  place, a block's ``done`` marker is written after its data, and the store writes each chunk
  file atomically, so a SIGKILL at any moment leaves a store that resumes.

Backends: this process, or a Dask distributed cluster (blocks become tasks, each worker
compiles the block function once; this process is the only writer of the store).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import shutil
import time
from typing import Callable, NamedTuple

import jax
import numpy as np

from circumnav_jax.experiment.sweep_grid import (  # noqa: F401  (re-exported: the sweep's API in one place)
    LOOP_PARAMS,
    PARAMETERS,
    SweepParameter,
    SweepStudy,
    base_args,
    default_scenario,
    describe,
    element_parameter,
    field_parameter,
    grid_args,
    parameters,
    params_parameters,
    parse_param,
    set_param,
    set_value,
    validate_grid,
)
from circumnav_jax.numerics.provenance import git_commit

__all__ = ["PARAMETERS", "SweepParameter", "SweepStudy", "parameters", "describe", "parse_param", "set_param",
           "set_value", "base_args", "default_scenario", "SweepSpec", "run_sweep", "open_sweep", "compute_block",
           "ENGINE_VARIABLES", "variable_attrs"]

ENGINE_VARIABLES = {
    "trial": ("1", "trial index t (its key: fold_in(PRNGKey(seed), t))"),
    "method": ("", "method (estimator) compared on the same trials"),
    "done": ("1", "block finished (true once its data are written)"),
}
"""Units and long name of the store's own variables (the metrics' and the parameters' come from the study)."""


class SweepSpec(NamedTuple):
    """study: its name; grid: ordered {name: values}; trials: M; seed; grid_rows: rows of the
    first parameter per block; trial_chunk: trials per block."""

    study: str
    grid: dict
    trials: int
    seed: int = 0
    grid_rows: int = 1
    trial_chunk: int = 100


def _args_digest(args) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(args):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _fingerprint(spec: SweepSpec, study: SweepStudy, scenario, args=None) -> str:
    d = {"study": spec.study, "grid": {k: np.asarray(v).tolist() for k, v in spec.grid.items()},
         "trials": spec.trials, "seed": spec.seed, "grid_rows": spec.grid_rows,
         "trial_chunk": spec.trial_chunk, "scenario": repr(scenario)}
    if study.digest_args:  # (False: relative-localization, whose stores keep their earlier fingerprint)
        d["base_args"] = _args_digest(args)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@functools.lru_cache(maxsize=8)
def _block_function(study: SweepStudy, scenario, n_devices: int = 1):
    """jit(vmap over grid points of vmap over trials) of the study's trial metrics, the trials
    split over ``n_devices`` host devices (cached: one compilation per study, scenario and
    block shape, also inside each Dask worker; the adapter is hashed by its name)."""
    st = study
    trial_fn, methods, metric_names, trial_metrics = st.metrics(scenario)
    per_point = trial_fn if st.batched else jax.vmap(trial_fn, in_axes=(0, None))
    block = jax.vmap(per_point, in_axes=(None, 0))
    if n_devices > 1:
        from jax.sharding import Mesh, PartitionSpec as P

        mesh = Mesh(np.array(jax.devices()[:n_devices]), ("trials",))
        block = jax.shard_map(block, mesh=mesh, in_specs=(P("trials"), P()), out_specs=P(None, "trials"),
                              check_vma=False)
    return jax.jit(block), methods, metric_names, trial_metrics


def _n_devices() -> int:
    return max(1, jax.device_count()) if jax.default_backend() == "cpu" else 1


def compute_block(spec: SweepSpec, study: SweepStudy, scenario, params, g: int, t: int, args=None) -> dict:
    """Metrics of block (g, t): rows g*R .. of the first parameter (padded) x all other grid
    values x trials t*C .. (padded); arrays (R, n2, ..., C[, n_methods]).

    ``args``: the study's trial arguments (default :func:`base_args` of scenario, params)."""
    from circumnav_jax.experiment.montecarlo import trial_keys

    n_dev = _n_devices()
    _check_study(spec, study)
    fn, methods, metric_names, trial_metrics = _block_function(study, scenario, n_dev)
    if args is None:
        args = study.base(scenario, params)
    names = list(spec.grid)
    shape = tuple(len(spec.grid[n]) for n in names)
    rows = min(spec.grid_rows, shape[0])
    tchunk = min(spec.trial_chunk, spec.trials)
    r0, r1 = g * rows, min((g + 1) * rows, shape[0])
    first = np.asarray(spec.grid[names[0]])
    block_rows = np.concatenate([first[r0:r1], np.repeat(first[r1 - 1:r1], rows - (r1 - r0))])
    pr, _ = grid_args(study, args, {**spec.grid, names[0]: block_rows}, slice(None))
    n_keys = -(-tchunk // n_dev) * n_dev  # extra trials (discarded) so the devices share the block evenly
    keys = trial_keys(jax.random.PRNGKey(spec.seed), t * tchunk, n_keys)
    out = jax.device_get(fn(keys, pr))
    res = {m: np.asarray(out[m], np.float64)[:, :tchunk].reshape((rows,) + shape[1:] + (tchunk, len(methods)))
           for m in metric_names}
    res.update({m: np.asarray(out[m], np.float64)[:, :tchunk].reshape((rows,) + shape[1:] + (tchunk,))
                for m in trial_metrics})
    return res


def _dask_block(spec, study, scenario, params, g, t, x64: bool, args=None):
    """A block as a Dask task: the worker process enables x64 like an entry point would."""
    jax.config.update("jax_enable_x64", bool(x64))
    return compute_block(spec, study, scenario, params, g, t, args)


def open_sweep(path: str):
    """The store as an xarray Dataset (lazy), read through its consolidated metadata (a store
    written before consolidation, not yet re-run, is read without)."""
    import xarray as xr

    consolidated = not os.path.isdir(path) or os.path.exists(os.path.join(path, ".zmetadata"))
    return xr.open_zarr(path, consolidated=consolidated)


def variable_attrs(study: SweepStudy, names, scenario=None) -> dict:
    """{variable: {"units", "long_name"}} of a store of ``study`` sweeping ``names``: the
    swept parameters, the study's metrics (at ``scenario``, default the study's), and
    :data:`ENGINE_VARIABLES`; a parameter or metric without them is refused."""
    _, _, metric_names, trial_metrics = study.metrics(scenario or study.scenario())
    out = {}
    for n in names:
        p = study.parameter(n)
        if p.units is None:
            raise ValueError(f"sweep parameter {n!r} of study {study.name!r} has no units (SweepParameter.units)")
        out[n] = (p.units, p.long_name or p.doc)
    for m in tuple(metric_names) + tuple(trial_metrics):
        if m not in study.variables:
            raise ValueError(f"metric {m!r} of study {study.name!r} has no units and long name (SweepStudy.variables)")
        out[m] = study.variables[m]
    out.update(ENGINE_VARIABLES)
    return {k: {"units": u, "long_name": ln} for k, (u, ln) in out.items()}


def _finish_store(store: str, attrs: dict) -> None:
    """Give every variable its units and long name where missing (a store from before they
    were written) and consolidate the metadata (zarr writes each file atomically)."""
    import zarr

    group = zarr.open_group(store, mode="r+", zarr_format=2)
    for name, a in attrs.items():
        if name in group and any(group[name].attrs.get(k) != v for k, v in a.items()):
            group[name].attrs.update(a)
    zarr.consolidate_metadata(store, zarr_format=2)


def _check_study(spec: SweepSpec, study: SweepStudy) -> None:
    if not isinstance(study, SweepStudy):
        raise TypeError(f"study must be a SweepStudy adapter (circumnav_jax.studies.registry), got {study!r}")
    if spec.study != study.name:
        raise ValueError(f"the sweep names study {spec.study!r} but was given the adapter of {study.name!r}")


def run_sweep(spec: SweepSpec, store: str, study: SweepStudy, scenario=None, params=None,
              progress: bool | None = None, max_blocks: int | None = None, on_block: Callable | None = None,
              scheduler=None, args=None) -> dict:
    """Run (or resume) a sweep into the Zarr store ``store``; returns a summary dict.

    study: the study's adapter (its name is ``spec.study``;
      ``circumnav_jax.studies.registry.SWEEP_STUDIES[name]``);
    scenario: default :func:`default_scenario` of the study; params: default Params;
    args: the study's trial arguments (default :func:`base_args` of scenario and params).
    progress: a progress bar over the blocks (``tqdm.auto``; the status "compiling" until the
      first block returns); None: when stderr is a terminal or inside a Jupyter kernel.
    max_blocks: stop after computing this many blocks (used to test interruption).
    scheduler: None (this process), a ``distributed.Client`` or a scheduler address
      ("tcp://HOST:PORT"): blocks become Dask tasks, this process writes the store.
    """
    import xarray as xr

    from circumnav_jax import __version__
    from circumnav_jax.sim.scenario import default_params, validate

    _check_study(spec, study)
    st = study
    if not spec.grid:
        raise ValueError("a sweep needs at least one --param")
    if spec.trials < 1 or spec.trial_chunk < 1 or spec.grid_rows < 1:
        raise ValueError("trials, trial_chunk and grid_rows must be >= 1")
    scenario = scenario or st.scenario()
    params = params if params is not None else default_params()
    if args is None:
        args = st.base(scenario, params)
    params = st.params_of(args)
    validate(scenario, params)
    validate_grid(st, spec.grid, scenario, args)
    t0 = time.perf_counter()
    _, methods, metric_names, trial_metrics = st.metrics(scenario)
    names = list(spec.grid)
    shape = tuple(len(spec.grid[n]) for n in names)
    rows = min(spec.grid_rows, shape[0])
    tchunk = min(spec.trial_chunk, spec.trials)
    n_gblocks = -(-shape[0] // rows)
    n_tblocks = -(-spec.trials // tchunk)
    fp = _fingerprint(spec, st, scenario, args)
    attrs = variable_attrs(st, names, scenario)

    dims = tuple(names) + ("trial", "method")
    tdims = tuple(names) + ("trial",)
    if os.path.exists(store):
        ds0 = xr.open_zarr(store, consolidated=False)
        if ds0.attrs.get("fingerprint") != fp:
            raise ValueError(f"{store} holds a different sweep (fingerprint {ds0.attrs.get('fingerprint')} != {fp}); "
                             "choose another --out")
        done = np.asarray(ds0["done"].values, bool)
    else:
        coords = {n: (n, np.asarray(spec.grid[n], float), attrs[n]) for n in names}
        coords.update(trial=("trial", np.arange(spec.trials), attrs["trial"]),
                      method=("method", list(methods), attrs["method"]))
        full = shape + (spec.trials, len(methods))
        data = {m: (dims, np.full(full, np.nan), attrs[m]) for m in metric_names}
        data.update({m: (tdims, np.full(full[:-1], np.nan), attrs[m]) for m in trial_metrics})
        data["done"] = (("grid_block", "trial_block"), np.zeros((n_gblocks, n_tblocks), bool), attrs["done"])
        defaults = {n: float(np.asarray(st.parameters[n].get(args)).reshape(-1)[0]) for n in names}
        ds0 = xr.Dataset(data, coords=coords, attrs={
            "study": spec.study, "fingerprint": fp, "seed": spec.seed, "trials": spec.trials,
            "grid": json.dumps({n: np.asarray(spec.grid[n]).tolist() for n in names}),
            "defaults": json.dumps(defaults),
            "parameters": json.dumps({n: st.parameters[n].doc for n in names}),
            "scenario": repr(scenario), "package_version": __version__, "git_commit": git_commit() or "unknown",
            "dtype": str(np.asarray(params.filt.q).dtype), "created": time.strftime("%Y-%m-%dT%H:%M:%S")})
        enc = {m: {"chunks": (rows,) + shape[1:] + (tchunk, len(methods))} for m in metric_names}
        enc.update({m: {"chunks": (rows,) + shape[1:] + (tchunk,)} for m in trial_metrics})
        enc["done"] = {"chunks": (1, 1)}
        # built beside the store and renamed into place: a kill while creating leaves no half-made
        # store (which would be refused as "a different sweep"), only a leftover removed next time
        tmp = os.fspath(store).rstrip("/") + ".partial"
        if os.path.exists(tmp):
            shutil.rmtree(tmp)
        ds0.to_zarr(tmp, mode="w", encoding=enc, consolidated=True, zarr_format=2)
        os.replace(tmp, store)
        done = np.zeros((n_gblocks, n_tblocks), bool)

    todo = [(g, t) for g in range(n_gblocks) for t in range(n_tblocks) if not done[g, t]]
    if max_blocks is not None:
        todo = todo[:max_blocks]
    skipped = int(done.sum())
    from circumnav_jax.experiment.montecarlo import progress_bar, show_progress, step_bar

    bar = progress_bar(len(todo), f"sweep {spec.study}", "block") if show_progress(progress) and todo else None
    x64 = np.asarray(params.filt.q).dtype == np.float64

    def write(g, t, values):
        r0, r1 = g * rows, min((g + 1) * rows, shape[0])
        t_0, t_1 = t * tchunk, min((t + 1) * tchunk, spec.trials)
        vars_ = {m: (dims, values[m][: r1 - r0, ..., : t_1 - t_0, :]) for m in metric_names}
        vars_.update({m: (tdims, values[m][: r1 - r0, ..., : t_1 - t_0]) for m in trial_metrics})
        region = {names[0]: slice(r0, r1), **{n: slice(None) for n in names[1:]}, "trial": slice(t_0, t_1),
                  "method": slice(None)}
        xr.Dataset(vars_).to_zarr(store, region=region, consolidated=False, zarr_format=2)
        xr.Dataset({"done": (("grid_block", "trial_block"), np.ones((1, 1), bool))}).to_zarr(
            store, region={"grid_block": slice(g, g + 1), "trial_block": slice(t, t + 1)}, consolidated=False,
            zarr_format=2)
        if on_block is not None:
            on_block(g, t)
        step_bar(bar)

    computed = 0
    try:
        if scheduler is None:
            for g, t in todo:
                write(g, t, compute_block(spec, st, scenario, params, g, t, args))
                computed += 1
        else:
            # chunks become Dask tasks; results come back to this process, the only writer
            from distributed import Client, as_completed

            client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
            try:
                futures = {client.submit(_dask_block, spec, st, scenario, params, g, t, x64, args, pure=False): (g, t)
                           for g, t in todo}
                for fut in as_completed(futures):
                    g, t = futures[fut]
                    write(g, t, fut.result())
                    computed += 1
            finally:
                if client is not scheduler:
                    client.close()
    finally:
        if bar is not None:
            bar.close()
    _finish_store(store, attrs)
    ds = xr.open_zarr(store, consolidated=True)
    done = np.asarray(ds["done"].values, bool)
    return {"store": store, "study": spec.study, "dims": {n: len(spec.grid[n]) for n in names},
            "trials": spec.trials, "blocks": int(done.size), "blocks_done": int(done.sum()),
            "blocks_computed_now": computed, "blocks_skipped": skipped,
            "complete": bool(done.all()), "fingerprint": fp, "seconds": time.perf_counter() - t0}
