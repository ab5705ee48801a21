"""Parameter sweeps: a grid of array parameters x M trials, from one compiled function, into a
resumable xarray/Zarr store.

* A grid is given as ``name=lo:hi:n`` (linspace) or ``name=v1,v2,...`` per parameter
  (:func:`parse_param`); names map to fields of :class:`~circumnav_jax.scenario.Params`
  (:data:`PARAMETERS`).
* The trial function returns per-trial scalars only (metrics reduced inside the compiled
  loop), so memory is O(grid x trials). One function, vmapped over a block of grid points and
  a block of trials, is compiled once and serves every block (the last blocks are padded).
* Trial t of every grid point uses ``fold_in(key, t)``: common random numbers across the
  grid, and numbers that do not depend on the block sizes.
* The store is a Zarr group written by xarray: one variable per metric with dimensions
  (swept parameters..., trial, method), a ``done`` mask per block, and attributes recording
  the study, grid, seed, trials, package version and git commit. Re-running the same sweep
  skips finished blocks (an interrupted run loses at most the block in flight) and gives
  identical numbers; a different sweep in the same store is refused.

Backends: this process, or a Dask distributed cluster (blocks become tasks, each worker
compiles the block function once; this process is the only writer of the store).

Status (issue 5, first pieces): the relative-localization study; the other studies, the
sweep studies and the notebooks are still to come.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import subprocess
import sys
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["PARAMETERS", "parse_param", "set_param", "SweepSpec", "run_sweep", "open_sweep"]

PARAMETERS = {
    "a": ("filt", "a"), "p0": ("filt", "p0"), "rls_lambda": ("filt", "rls_lambda"),
    "uwb_sigma": ("noise", "uwb_sigma"), "uwb_outlier_prob": ("noise", "uwb_outlier_prob"),
    "vio_sigma": ("noise", "vio_sigma"), "vio_bias": ("noise", "vio_bias"), "accel_sigma": ("noise", "accel_sigma"),
    "uwb_bias_sigma": ("noise", "uwb_bias_sigma"), "sigma_star_uwb": ("uwb", "sigma_star"), "beta": ("uwb", "beta"),
    "radius": ("traj", "radius"), "period": ("traj", "period"),
}
"""Sweepable scalar parameters of the relative-localization study: name -> (Params field, subfield)."""


def parse_param(spec: str):
    """``name=lo:hi:n`` -> (name, linspace(lo, hi, n)); ``name=v1,v2`` -> (name, [v1, v2])."""
    if "=" not in spec:
        raise ValueError(f"--param must look like name=lo:hi:n or name=v1,v2,...; got {spec!r}")
    name, rhs = spec.split("=", 1)
    name = name.strip()
    if name not in PARAMETERS:
        raise ValueError(f"unknown sweep parameter {name!r}; choose from {sorted(PARAMETERS)}")
    try:
        if ":" in rhs:
            lo, hi, n = rhs.split(":")
            if int(n) < 1:
                raise ValueError
            values = np.linspace(float(lo), float(hi), int(n))
        else:
            values = np.array([float(v) for v in rhs.split(",")])
    except ValueError:
        raise ValueError(f"cannot parse the values of --param {spec!r} (lo:hi:n with n >= 1, or v1,v2,...)") from None
    if values.size == 0 or not np.all(np.isfinite(values)):
        raise ValueError(f"--param {spec!r} must give finite values")
    return name, values


def set_param(params, name: str, value):
    group, field = PARAMETERS[name]
    sub = getattr(params, group)
    return params._replace(**{group: sub._replace(**{field: value})})


class SweepSpec(NamedTuple):
    """study: its name; grid: ordered {name: values}; trials: M; seed; grid_rows: rows of the
    first parameter per block; trial_chunk: trials per block."""

    study: str
    grid: dict
    trials: int
    seed: int = 0
    grid_rows: int = 1
    trial_chunk: int = 100


def _git_commit() -> str:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                              timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def _fingerprint(spec: SweepSpec, scenario) -> str:
    blob = json.dumps({"study": spec.study, "grid": {k: np.asarray(v).tolist() for k, v in spec.grid.items()},
                       "trials": spec.trials, "seed": spec.seed, "grid_rows": spec.grid_rows,
                       "trial_chunk": spec.trial_chunk, "scenario": repr(scenario)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _relative_localization_metrics(scenario):
    """(trial_fn(key, params) -> {metric: (n_methods,)}, method names, metric names)."""
    from .studies import relative_localization as rl

    methods = rl.METHODS
    metric_names = ("mse_steady", "radial_steady", "nees_steady", "nis_steady")

    def fn(key, params):
        out = rl.trial(key, params, scenario)
        return {m: jnp.stack([out[meth][m] for meth in methods]) for m in metric_names}

    return fn, methods, metric_names


STUDIES = {"relative-localization": _relative_localization_metrics}


def _grid_params(base, grid: dict, rows: slice):
    """Params with a leading axis over the block's grid points (first parameter's rows x the rest)."""
    names = list(grid)
    axes = [np.asarray(grid[names[0]])[rows]] + [np.asarray(grid[n]) for n in names[1:]]
    mesh = np.meshgrid(*axes, indexing="ij")
    flat = [m.reshape(-1) for m in mesh]
    G = flat[0].size
    dtype = np.asarray(base.filt.q).dtype
    p = jax.tree_util.tree_map(lambda v: np.broadcast_to(np.asarray(v, dtype), (G,) + np.shape(v)), base)
    for n, v in zip(names, flat):
        p = set_param(p, n, v.astype(dtype))
    return p, G


@functools.lru_cache(maxsize=8)
def _block_function(study: str, scenario):
    """jit(vmap over grid points of vmap over trials) of the study's trial metrics (cached: one
    compilation per study, scenario and block shape, also inside each Dask worker)."""
    trial_fn, methods, metric_names = STUDIES[study](scenario)
    per_point = jax.vmap(trial_fn, in_axes=(0, None))
    return jax.jit(jax.vmap(per_point, in_axes=(None, 0))), methods, metric_names


def compute_block(spec: SweepSpec, scenario, params, g: int, t: int) -> dict:
    """Metrics of block (g, t): rows g*R .. of the first parameter (padded) x all other grid
    values x trials t*C .. (padded); arrays (R, n2, ..., C, n_methods)."""
    from .montecarlo import trial_keys

    fn, methods, metric_names = _block_function(spec.study, scenario)
    names = list(spec.grid)
    shape = tuple(len(spec.grid[n]) for n in names)
    rows = min(spec.grid_rows, shape[0])
    tchunk = min(spec.trial_chunk, spec.trials)
    r0, r1 = g * rows, min((g + 1) * rows, shape[0])
    first = np.asarray(spec.grid[names[0]])
    block_rows = np.concatenate([first[r0:r1], np.repeat(first[r1 - 1:r1], rows - (r1 - r0))])
    pr, _ = _grid_params(params, {**spec.grid, names[0]: block_rows}, slice(None))
    keys = trial_keys(jax.random.PRNGKey(spec.seed), t * tchunk, tchunk)
    out = jax.device_get(fn(keys, pr))
    return {m: np.asarray(out[m], np.float64).reshape((rows,) + shape[1:] + (tchunk, len(methods)))
            for m in metric_names}


def _dask_block(spec, scenario, params, g, t, x64: bool):
    """A block as a Dask task: the worker process enables x64 like an entry point would."""
    jax.config.update("jax_enable_x64", bool(x64))
    return compute_block(spec, scenario, params, g, t)


def open_sweep(path: str):
    """The store as an xarray Dataset (lazy)."""
    import xarray as xr

    return xr.open_zarr(path, consolidated=False)


def run_sweep(spec: SweepSpec, store: str, scenario=None, params=None, progress: bool | None = None,
              max_blocks: int | None = None, on_block: Callable | None = None, scheduler=None) -> dict:
    """Run (or resume) a sweep into the Zarr store ``store``; returns a summary dict.

    max_blocks: stop after computing this many blocks (used to test interruption).
    scheduler: None (this process), a ``distributed.Client`` or a scheduler address
      ("tcp://HOST:PORT"): blocks become Dask tasks, this process writes the store.
    """
    import xarray as xr

    from . import __version__
    from .scenario import Scenario, default_params, validate

    if spec.study not in STUDIES:
        raise ValueError(f"sweeps support {sorted(STUDIES)}; got {spec.study!r}")
    if not spec.grid:
        raise ValueError("a sweep needs at least one --param")
    if spec.trials < 1 or spec.trial_chunk < 1 or spec.grid_rows < 1:
        raise ValueError("trials, trial_chunk and grid_rows must be >= 1")
    scenario = scenario or Scenario(n_agents=2, n_steps=900, dt=0.1)
    params = params or default_params()
    validate(scenario, params)
    for n, v in spec.grid.items():  # validate every grid value as a parameter
        for x in (np.min(v), np.max(v)):
            validate(scenario, set_param(params, n, np.asarray(x, np.asarray(params.filt.q).dtype)))
    t0 = time.perf_counter()
    _, methods, metric_names = STUDIES[spec.study](scenario)
    names = list(spec.grid)
    shape = tuple(len(spec.grid[n]) for n in names)
    rows = min(spec.grid_rows, shape[0])
    tchunk = min(spec.trial_chunk, spec.trials)
    n_gblocks = -(-shape[0] // rows)
    n_tblocks = -(-spec.trials // tchunk)
    fp = _fingerprint(spec, scenario)

    dims = tuple(names) + ("trial", "method")
    if os.path.exists(store):
        ds0 = xr.open_zarr(store, consolidated=False)
        if ds0.attrs.get("fingerprint") != fp:
            raise ValueError(f"{store} holds a different sweep (fingerprint {ds0.attrs.get('fingerprint')} != {fp}); "
                             "choose another --out")
        done = np.asarray(ds0["done"].values, bool)
    else:
        coords = {n: np.asarray(spec.grid[n], float) for n in names}
        coords.update(trial=np.arange(spec.trials), method=list(methods))
        full = shape + (spec.trials, len(methods))
        data = {m: (dims, np.full(full, np.nan)) for m in metric_names}
        data["done"] = (("grid_block", "trial_block"), np.zeros((n_gblocks, n_tblocks), bool))
        ds0 = xr.Dataset(data, coords=coords, attrs={
            "study": spec.study, "fingerprint": fp, "seed": spec.seed, "trials": spec.trials,
            "grid": json.dumps({n: np.asarray(spec.grid[n]).tolist() for n in names}),
            "scenario": repr(scenario), "package_version": __version__, "git_commit": _git_commit(),
            "dtype": str(np.asarray(params.filt.q).dtype), "created": time.strftime("%Y-%m-%dT%H:%M:%S")})
        enc = {m: {"chunks": (rows,) + shape[1:] + (tchunk, len(methods))} for m in metric_names}
        enc["done"] = {"chunks": (1, 1)}
        ds0.to_zarr(store, mode="w", encoding=enc, consolidated=False, zarr_format=2)
        done = np.zeros((n_gblocks, n_tblocks), bool)

    todo = [(g, t) for g in range(n_gblocks) for t in range(n_tblocks) if not done[g, t]]
    if max_blocks is not None:
        todo = todo[:max_blocks]
    skipped = int(done.sum())
    bar = None
    if progress is None:
        progress = sys.stderr.isatty()
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=f"sweep {spec.study}", unit="block", file=sys.stderr)
    x64 = np.asarray(params.filt.q).dtype == np.float64

    def write(g, t, values):
        r0, r1 = g * rows, min((g + 1) * rows, shape[0])
        t_0, t_1 = t * tchunk, min((t + 1) * tchunk, spec.trials)
        vars_ = {m: (dims, values[m][: r1 - r0, ..., : t_1 - t_0, :]) for m in metric_names}
        region = {names[0]: slice(r0, r1), **{n: slice(None) for n in names[1:]}, "trial": slice(t_0, t_1),
                  "method": slice(None)}
        xr.Dataset(vars_).to_zarr(store, region=region, consolidated=False, zarr_format=2)
        xr.Dataset({"done": (("grid_block", "trial_block"), np.ones((1, 1), bool))}).to_zarr(
            store, region={"grid_block": slice(g, g + 1), "trial_block": slice(t, t + 1)}, consolidated=False,
            zarr_format=2)
        if on_block is not None:
            on_block(g, t)
        if bar is not None:
            bar.update(1)

    computed = 0
    if scheduler is None:
        for g, t in todo:
            write(g, t, compute_block(spec, scenario, params, g, t))
            computed += 1
    else:
        # chunks become Dask tasks; results come back to this process, the only writer
        from distributed import Client, as_completed

        client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
        try:
            futures = {client.submit(_dask_block, spec, scenario, params, g, t, x64, pure=False): (g, t)
                       for g, t in todo}
            for fut in as_completed(futures):
                g, t = futures[fut]
                write(g, t, fut.result())
                computed += 1
        finally:
            if client is not scheduler:
                client.close()
    if bar is not None:
        bar.close()
    ds = xr.open_zarr(store, consolidated=False)
    done = np.asarray(ds["done"].values, bool)
    return {"store": store, "study": spec.study, "dims": {n: len(spec.grid[n]) for n in names},
            "trials": spec.trials, "blocks": int(done.size), "blocks_done": int(done.sum()),
            "blocks_computed_now": computed, "blocks_skipped": skipped,
            "complete": bool(done.all()), "fingerprint": fp, "seconds": time.perf_counter() - t0}
