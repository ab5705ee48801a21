"""Parameter sweeps: a grid of array parameters x M trials, from one compiled function, into a
resumable xarray/Zarr store.

* Studies (:data:`STUDIES`): ``relative-localization``, ``dkf-occlusion`` and
  ``circumnavigation``. Each has a map of sweepable names to where they live in its array
  arguments (:func:`parameters`, :func:`describe`): :class:`~circumnav_jax.sim.scenario.Params`
  fields, and the study's own parameters (``dkf-occlusion``: the DKF's epsilon and Q_i0, the
  occlusion fraction, the target's speed and jitter; ``circumnavigation``: the
  :class:`~circumnav_jax.sim.closed_loop.ClosedLoopParams` gains, packet loss, failure time, ...).
* A grid is given as ``name=lo:hi:n`` (linspace) or ``name=v1,v2,...`` per parameter
  (:func:`parse_param`); an unknown name is refused with the list of the study's names.
* The trial function returns per-trial scalars only (metrics reduced inside the compiled
  loop), so memory is O(grid x trials). One function, vmapped over a block of grid points and
  a block of trials (and split over the host devices along the trials), is compiled once per
  study, scenario and block shape and serves every block (the last blocks are padded).
* Trial t of every grid point uses ``fold_in(key, t)``: common random numbers across the
  grid, and numbers that do not depend on the block sizes.
* The store is a Zarr group written by xarray: one variable per metric with dimensions
  (swept parameters..., trial, method) (per-trial diagnostics without ``method``), a ``done``
  mask per block, and attributes recording the study, grid, seed, trials, scenario, package
  version and git commit. Re-running the same sweep skips finished blocks (an interrupted run
  loses at most the block in flight) and gives identical numbers; a different sweep in the
  same store is refused.

Metrics per study (per trial):

* ``relative-localization``: mse_steady, radial_steady, nees_steady, nis_steady per method
  (RLS, KF, modified KF, bias-compensated KF).
* ``dkf-occlusion`` (the study's *walking* variant by default; target_speed=0 and
  target_jitter=0 give the still one): per method (event_dkf, always_fuse_dkf, ci_dkf,
  local_kf, centralized_kf) ``mse_occluded`` (squared error of the target estimate over both
  quadrotors' hidden steps after the burn-in, NaN in a trial without any), ``mse_visible``
  and ``anees`` (position NEES averaged over the steps after the burn-in); per trial
  ``occluded_share`` (hidden share of the quadrotor-steps after the burn-in).
* ``circumnavigation`` (3 quadrotors, slot 1 failing at ``fail_time``, the study's walking
  target; method ``ci_dkf``, the default target filter): ``radius_rms`` (m), ``spacing_mean``
  (deg), ``reform`` (s after the failure until the spacing error stays below 10 deg for
  10 s; inf if never), ``target_mse`` (m^2), ``min_sep`` (m), ``effort`` (mean ||u||^2) and
  ``success`` (0/1: the study's success criterion). These are the study's definitions
  (:mod:`circumnav_jax.studies.circumnavigation`), which use fixed windows (30 s of
  formation, a 30 s re-formation budget), so a run should last at least fail_time + 40 s.

The occlusion fraction (``dkf-occlusion``) is the share of the circle, seen from the target,
that the box hides: the box (centre at distance d from the target, half-thickness hl along
the line to the target, half-length hw across it) hides the directions within
atan(hw / (d - hl)) of its axis, so ``occlusion_fraction = atan(hw / (d - hl)) / pi`` and the
sweep sets hw = (d - hl) tan(pi f) (the study's box: d = 0.9, hl = 0.1, hw = 0.7, f = 0.229,
6.9 s of each 30 s revolution). With the quadrotors on the 2 m circle this holds up to
f = 0.369 (directions beyond 66 deg never reach the box's near face inside the circle); the
sweep accepts 0 <= f <= 0.35 (0: no occlusion, the occluded metrics are NaN).

Backends: this process, or a Dask distributed cluster (blocks become tasks, each worker
compiles the block function once; this process is the only writer of the store).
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

__all__ = ["PARAMETERS", "STUDIES", "SweepParameter", "SweepStudy", "DkfOcclusionArgs", "CircumnavigationArgs",
           "parameters", "describe", "parse_param", "set_param", "set_value", "base_args", "default_scenario",
           "occlusion_fraction", "box_half_length_for_fraction", "SweepSpec", "run_sweep", "open_sweep",
           "compute_block"]

PARAMETERS = {
    "a": ("filt", "a"), "p0": ("filt", "p0"), "rls_lambda": ("filt", "rls_lambda"),
    "uwb_sigma": ("noise", "uwb_sigma"), "uwb_outlier_prob": ("noise", "uwb_outlier_prob"),
    "vio_sigma": ("noise", "vio_sigma"), "vio_bias": ("noise", "vio_bias"), "accel_sigma": ("noise", "accel_sigma"),
    "uwb_bias_sigma": ("noise", "uwb_bias_sigma"), "sigma_star_uwb": ("uwb", "sigma_star"), "beta": ("uwb", "beta"),
    "radius": ("traj", "radius"), "period": ("traj", "period"),
}
"""Sweepable scalar parameters of the relative-localization study: name -> (Params field, subfield)."""

_LOOP_PARAMS = ("a", "p0", "uwb_sigma", "uwb_outlier_prob", "vio_sigma", "vio_bias", "accel_sigma", "uwb_bias_sigma",
                "sigma_star_uwb", "beta")
"""The Params names that the open and closed loops use (their trajectories are not Params.traj's)."""

FAIL_SLOT = 1
"""The circumnavigation sweep's failing quadrotor (as in the study)."""


class SweepParameter(NamedTuple):
    """A sweepable scalar: ``get(args)`` its value, ``set(args, v)`` args with it replaced (args
    may carry a leading grid axis, then v has it too); bounds checked on the grid values
    (Params fields are also checked by :func:`~circumnav_jax.sim.scenario.validate`)."""

    get: Callable
    set: Callable
    doc: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False


class DkfOcclusionArgs(NamedTuple):
    """The array arguments of a dkf-occlusion trial."""

    params: object  # Params
    ol: object  # OpenLoopParams
    dkf: object  # DkfParams


class CircumnavigationArgs(NamedTuple):
    """The array arguments of a circumnavigation trial."""

    params: object  # Params
    cl: object  # ClosedLoopParams


def set_param(params, name: str, value):
    """Params with the relative-localization parameter ``name`` (:data:`PARAMETERS`) replaced."""
    group, field = PARAMETERS[name]
    sub = getattr(params, group)
    return params._replace(**{group: sub._replace(**{field: value})})


def _nested(path: tuple):
    """Getter and setter of a NamedTuple field path, e.g. ("cl", "control", "kp")."""
    def get(a):
        for p in path:
            a = getattr(a, p)
        return a

    def put(a, v, p=path):
        if len(p) == 1:
            return a._replace(**{p[0]: v})
        return a._replace(**{p[0]: put(getattr(a, p[0]), v, p[1:])})

    return get, put


def _field(path, doc, **bounds) -> SweepParameter:
    get, put = _nested(path)
    return SweepParameter(get, put, doc, **bounds)


def _element(path, index, doc, **bounds) -> SweepParameter:
    """Element(s) ``index`` of the last axis of an array field (every element set to v)."""
    get_arr, put = _nested(path)

    def get(a):
        return np.asarray(get_arr(a))[..., index]

    def set_(a, v):
        arr = np.array(get_arr(a), copy=True)
        v = np.asarray(v, arr.dtype)
        arr[..., index] = v[..., None] if np.ndim(arr[..., index]) > np.ndim(v) else v
        return put(a, arr)

    return SweepParameter(get, set_, doc, **bounds)


_PARAM_DOCS = {
    "a": "modified KF tanh(a k) rate", "p0": "relative filters' initial covariance p0 * I",
    "rls_lambda": "RLS forgetting factor", "uwb_sigma": "raw UWB range noise (m)",
    "uwb_outlier_prob": "raw UWB outlier probability", "vio_sigma": "VIO displacement noise (m per axis and step)",
    "vio_bias": "VIO velocity bias std (m/s)", "accel_sigma": "quadrotor acceleration disturbance (m/s^2)",
    "uwb_bias_sigma": "time-correlated UWB range error std (m)", "sigma_star_uwb": "Algorithm 1 sigma*_uwb (m)",
    "beta": "Algorithm 1 EWM weight", "radius": "reference circle radius (m)", "period": "reference circle period (s)",
}


def _params_parameters(names, prefix: tuple) -> dict:
    return {n: _field(prefix + PARAMETERS[n], "Params." + ".".join(PARAMETERS[n]) + ": " + _PARAM_DOCS[n])
            for n in names}


# ---- occlusion fraction (dkf-occlusion) ---------------------------------------------------

def occlusion_fraction(boxes):
    """Share of the circle hidden by the first box (..., Nb, 5), seen from the target:
    atan(hw / (d - hl)) / pi (module docstring)."""
    b = np.asarray(boxes)[..., 0, :]
    d = np.hypot(b[..., 0], b[..., 1])
    return np.arctan2(b[..., 3], d - b[..., 2]) / np.pi


def box_half_length_for_fraction(boxes, fraction):
    """The boxes (..., Nb, 5) with the first box's half-length across the line of sight (hw,
    entry 3) set so that :func:`occlusion_fraction` is ``fraction``."""
    b = np.array(boxes, copy=True)
    f = np.asarray(fraction, b.dtype)
    d = np.hypot(b[..., 0, 0], b[..., 0, 1])
    b[..., 0, 3] = (d - b[..., 0, 2]) * np.tan(np.pi * f)
    return b


def _occlusion_parameter() -> SweepParameter:
    def get(a):
        return occlusion_fraction(a.ol.occluders.boxes)

    def set_(a, v):
        occ = a.ol.occluders
        return a._replace(ol=a.ol._replace(occluders=occ._replace(boxes=box_half_length_for_fraction(occ.boxes, v))))

    return SweepParameter(get, set_, "share of the circle hidden by the box, atan(hw / (d - hl)) / pi "
                          "(the box's length across the line of sight is scaled; default 0.229)", lo=0.0, hi=0.35)


# ---- the studies ----------------------------------------------------------------------------

class SweepStudy(NamedTuple):
    """parameters: {name: SweepParameter}; scenario(): the default Scenario; base(scenario,
    params): the trial's array arguments; metrics(scenario): (trial_fn(key, args) -> {metric:
    (n_methods,) or ()}, methods, metric names with a method axis, per-trial metric names)."""

    parameters: dict
    scenario: Callable
    base: Callable
    metrics: Callable
    params_of: Callable  # args -> Params (for validate)
    batched: bool = False  # trial_fn takes the block's keys (C,) itself (trials as the loop's fast axis)


def _rl_scenario():
    from circumnav_jax.sim.scenario import Scenario

    return Scenario(n_agents=2, n_steps=900, dt=0.1)


def _rl_metrics(scenario):
    from circumnav_jax.studies import relative_localization as rl

    methods = rl.METHODS
    metric_names = ("mse_steady", "radial_steady", "nees_steady", "nis_steady")

    def fn(key, params):
        out = rl.trial(key, params, scenario)
        return {m: jnp.stack([out[meth][m] for meth in methods]) for m in metric_names}

    return fn, methods, metric_names, ()


def _dkf_scenario():
    from circumnav_jax.studies import dkf_occlusion as dk

    return dk.default_scenario()


def _dkf_base(scenario, params):
    from circumnav_jax.studies import dkf_occlusion as dk

    return DkfOcclusionArgs(params, dk.variant_params("walking", scenario, params), dk.dkf_params(params, scenario.dt))


DKF_METRICS = ("mse_occluded", "mse_visible", "anees")


def _dkf_metrics(scenario):
    from circumnav_jax.studies import dkf_occlusion as dk

    methods = dk.METHODS

    def fn(key, a: DkfOcclusionArgs):
        out = dk.trial(key, a.params, a.ol, a.dkf, scenario)
        dg = out["diag"]
        n_vis, n_occ, n_after = jnp.sum(dg["n_vis"]), jnp.sum(dg["n_occ"]), jnp.sum(dg["n_after"])
        r = {
            "mse_occluded": jnp.stack([jnp.where(n_occ > 0, jnp.sum(out[m]["sse_occ"]) / jnp.maximum(n_occ, 1), jnp.nan)
                                       for m in methods]),
            "mse_visible": jnp.stack([jnp.sum(out[m]["sse_vis"]) / jnp.maximum(n_vis, 1) for m in methods]),
            "anees": jnp.stack([jnp.sum(out[m]["nees_sum"]) / jnp.maximum(n_after, 1) for m in methods]),
            "occluded_share": n_occ / jnp.maximum(n_after, 1),
        }
        return r

    return fn, methods, DKF_METRICS, ("occluded_share",)


def _dkf_parameters() -> dict:
    p = _params_parameters(_LOOP_PARAMS, ("params",))
    p.update({
        "epsilon": _field(("dkf", "epsilon"), "DKF consensus gain epsilon (default 0.5)", lo=0.0, hi=1.0,
                          lo_open=True, hi_open=True),
        "dkf_q_pos": _element(("dkf", "q"), slice(0, 2), "position entries of the DKF's Q_i0 (default 1e-5)", lo=0.0),
        "dkf_q_vel": _element(("dkf", "q"), slice(2, 4), "velocity entries of the DKF's Q_i0 (default dt^2 "
                              "(accel_sigma^2 + 0.05^2) = 4.25e-4)", lo=0.0),
        "occlusion_fraction": _occlusion_parameter(),
        "target_speed": _field(("ol", "target", "speed"), "target walking speed (m/s; default 0.5)", lo=0.0),
        "target_jitter": _field(("ol", "target", "jitter"), "target acceleration jitter (m/s^2; default 0.05)",
                                lo=0.0),
    })
    return p


def _cn_scenario():
    from circumnav_jax.studies import circumnavigation as cn

    return cn.default_scenario(3)


def _cn_base(scenario, params):
    from circumnav_jax.studies import circumnavigation as cn

    if scenario.n_agents != 3:
        raise ValueError(f"the circumnavigation sweep has 3 agent slots, got n_agents={scenario.n_agents}")
    return CircumnavigationArgs(params, cn.scenario_params(3, FAIL_SLOT, params, np.asarray(params.filt.q).dtype,
                                                           n_slots=3))


CN_METRICS = ("radius_rms", "spacing_mean", "reform", "target_mse", "min_sep", "effort", "success")


def _cn_metrics(scenario, dkf: str = "ci_dkf"):
    from circumnav_jax.studies import circumnavigation as cn

    def fn(keys, a: CircumnavigationArgs):  # a block of trials at once (the closed loop's fast form)
        o = cn.trial(keys, a.params, a.cl, scenario, dkf)
        success = ((o["reform"] <= cn.STEADY_S) & (o["min_sep"] > 0.5) & (o["radius_rms"] < 0.35)
                   & (jnp.sqrt(o["target_mse"]) < 0.5) & o["finite"])
        r = {m: o[m][..., None] for m in CN_METRICS if m != "success"}
        r["success"] = success.astype(o["radius_rms"].dtype)[..., None]
        return r

    return fn, (dkf,), CN_METRICS, ()


def _cn_parameters() -> dict:
    c = ("cl", "control")
    p = _params_parameters(_LOOP_PARAMS, ("params",))
    p.update({
        "kp": _field(c + ("kp",), "formation PD gain kp of u1 (default 1.5)", lo=0.0),
        "kv": _field(c + ("kv",), "formation PD gain kv of u1 (default 1.5)", lo=0.0),
        "k_rho": _field(c + ("k_rho",), "radius gain k_rho of u2 (default 0.3)", lo=0.0),
        "k_psi": _field(c + ("k_psi",), "yaw gain per step (default 0.5)", lo=0.0),
        "g": _field(c + ("g",), "oscillator coupling G_l (default 3)", lo=0.0),
        "U1": _field(c + ("u1_max",), "saturation bound U1 of u1 (m/s^2; default 2)", lo=0.0, lo_open=True),
        "U2": _field(c + ("u2_max",), "saturation bound U2 of u2 (m/s^2; default 1)", lo=0.0, lo_open=True),
        "rho": _field(c + ("rho",), "circle radius (m; default 3)", lo=0.0, lo_open=True),
        "period": _field(c + ("period",), "seconds a revolution (default 30)", lo=0.0, lo_open=True),
        "epsilon": _field(("cl", "dkf", "epsilon"), "DKF consensus gain epsilon (default 0.5)", lo=0.0, hi=1.0,
                          lo_open=True, hi_open=True),
        "loss": _field(("cl", "comm", "loss"), "packet-loss probability of every link (default 0)", lo=0.0, hi=1.0),
        "timeout_s": _field(("cl", "comm", "timeout_s"), "silence before a neighbour is dropped (s; default 1)",
                            lo=0.0, lo_open=True),
        "fail_time": _element(("cl", "fail_time"), FAIL_SLOT, "failure time of the failing quadrotor (s; default 60)",
                              lo=0.0, lo_open=True),
        "target_speed": _field(("cl", "path", "speed"), "target walking speed (m/s; default 0.5)", lo=0.0),
    })
    return p


STUDIES = {
    "relative-localization": SweepStudy(_params_parameters(PARAMETERS, ()), _rl_scenario,
                                        lambda scenario, params: params, _rl_metrics, lambda a: a),
    "dkf-occlusion": SweepStudy(_dkf_parameters(), _dkf_scenario, _dkf_base, _dkf_metrics, lambda a: a.params),
    "circumnavigation": SweepStudy(_cn_parameters(), _cn_scenario, _cn_base, _cn_metrics, lambda a: a.params,
                                   batched=True),
}
"""The sweepable studies."""


def _study(study: str) -> SweepStudy:
    if study not in STUDIES:
        raise ValueError(f"sweeps support {sorted(STUDIES)}; got {study!r}")
    return STUDIES[study]


def parameters(study: str = "relative-localization") -> list:
    """The sweepable names of ``study``, sorted."""
    return sorted(_study(study).parameters)


def describe(study: str) -> dict:
    """{name: description} of the study's sweepable parameters."""
    return {n: p.doc for n, p in sorted(_study(study).parameters.items())}


def default_scenario(study: str):
    """The Scenario a sweep of ``study`` uses unless given one."""
    return _study(study).scenario()


def base_args(study: str, scenario=None, params=None):
    """The study's trial arguments at the defaults (Params, and the study's own parameters)."""
    from circumnav_jax.sim.scenario import default_params

    s = _study(study)
    return s.base(scenario or s.scenario(), params if params is not None else default_params())


def set_value(study: str, args, name: str, value):
    """``args`` (from :func:`base_args`, optionally with a leading grid axis) with ``name`` set."""
    s = _study(study)
    if name not in s.parameters:
        raise ValueError(f"unknown sweep parameter {name!r} for study {study!r}; choose from {sorted(s.parameters)}")
    return s.parameters[name].set(args, value)


def parse_param(spec: str, study: str = "relative-localization"):
    """``name=lo:hi:n`` -> (name, linspace(lo, hi, n)); ``name=v1,v2`` -> (name, [v1, v2])."""
    if "=" not in spec:
        raise ValueError(f"--param must look like name=lo:hi:n or name=v1,v2,...; got {spec!r}")
    name, rhs = spec.split("=", 1)
    name = name.strip()
    names = _study(study).parameters
    if name not in names:
        raise ValueError(f"unknown sweep parameter {name!r} for study {study!r}; choose from {sorted(names)}")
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


def _args_digest(args) -> str:
    h = hashlib.sha256()
    for leaf in jax.tree_util.tree_leaves(args):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _fingerprint(spec: SweepSpec, scenario, args=None) -> str:
    d = {"study": spec.study, "grid": {k: np.asarray(v).tolist() for k, v in spec.grid.items()},
         "trials": spec.trials, "seed": spec.seed, "grid_rows": spec.grid_rows,
         "trial_chunk": spec.trial_chunk, "scenario": repr(scenario)}
    if spec.study != "relative-localization":  # (its stores keep their earlier fingerprint)
        d["base_args"] = _args_digest(args)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def _grid_args(study: str, base, grid: dict, rows: slice):
    """Trial arguments with a leading axis over the block's grid points (first parameter's rows x the rest)."""
    names = list(grid)
    axes = [np.asarray(grid[names[0]])[rows]] + [np.asarray(grid[n]) for n in names[1:]]
    mesh = np.meshgrid(*axes, indexing="ij")
    flat = [m.reshape(-1) for m in mesh]
    G = flat[0].size
    dtype = np.asarray(_study(study).params_of(base).filt.q).dtype

    def bcast(v):
        v = np.asarray(v)
        if np.issubdtype(v.dtype, np.floating):
            v = v.astype(dtype)
        return np.broadcast_to(v, (G,) + v.shape)

    p = jax.tree_util.tree_map(bcast, base)
    for n, v in zip(names, flat):
        p = set_value(study, p, n, v.astype(dtype))
    return p, G


def _grid_params(base, grid: dict, rows: slice):
    """(kept for the relative-localization API) Params with a leading grid axis."""
    return _grid_args("relative-localization", base, grid, rows)


@functools.lru_cache(maxsize=8)
def _block_function(study: str, scenario, n_devices: int = 1):
    """jit(vmap over grid points of vmap over trials) of the study's trial metrics, the trials
    split over ``n_devices`` host devices (cached: one compilation per study, scenario and
    block shape, also inside each Dask worker)."""
    st = _study(study)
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


def compute_block(spec: SweepSpec, scenario, params, g: int, t: int, args=None) -> dict:
    """Metrics of block (g, t): rows g*R .. of the first parameter (padded) x all other grid
    values x trials t*C .. (padded); arrays (R, n2, ..., C[, n_methods]).

    ``args``: the study's trial arguments (default :func:`base_args` of scenario, params)."""
    from circumnav_jax.experiment.montecarlo import trial_keys

    n_dev = _n_devices()
    fn, methods, metric_names, trial_metrics = _block_function(spec.study, scenario, n_dev)
    if args is None:
        args = _study(spec.study).base(scenario, params)
    names = list(spec.grid)
    shape = tuple(len(spec.grid[n]) for n in names)
    rows = min(spec.grid_rows, shape[0])
    tchunk = min(spec.trial_chunk, spec.trials)
    r0, r1 = g * rows, min((g + 1) * rows, shape[0])
    first = np.asarray(spec.grid[names[0]])
    block_rows = np.concatenate([first[r0:r1], np.repeat(first[r1 - 1:r1], rows - (r1 - r0))])
    pr, _ = _grid_args(spec.study, args, {**spec.grid, names[0]: block_rows}, slice(None))
    n_keys = -(-tchunk // n_dev) * n_dev  # extra trials (discarded) so the devices share the block evenly
    keys = trial_keys(jax.random.PRNGKey(spec.seed), t * tchunk, n_keys)
    out = jax.device_get(fn(keys, pr))
    res = {m: np.asarray(out[m], np.float64)[:, :tchunk].reshape((rows,) + shape[1:] + (tchunk, len(methods)))
           for m in metric_names}
    res.update({m: np.asarray(out[m], np.float64)[:, :tchunk].reshape((rows,) + shape[1:] + (tchunk,))
                for m in trial_metrics})
    return res


def _dask_block(spec, scenario, params, g, t, x64: bool, args=None):
    """A block as a Dask task: the worker process enables x64 like an entry point would."""
    jax.config.update("jax_enable_x64", bool(x64))
    return compute_block(spec, scenario, params, g, t, args)


def open_sweep(path: str):
    """The store as an xarray Dataset (lazy)."""
    import xarray as xr

    return xr.open_zarr(path, consolidated=False)


def _validate_grid(spec: SweepSpec, scenario, args) -> None:
    from circumnav_jax.sim.scenario import validate

    st = _study(spec.study)
    for n, v in spec.grid.items():
        if n not in st.parameters:
            raise ValueError(f"unknown sweep parameter {n!r} for study {spec.study!r}; choose from "
                             f"{sorted(st.parameters)}")
        p = st.parameters[n]
        v = np.asarray(v, float)
        if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)):
            raise ValueError(f"the grid of {n!r} must be a non-empty 1-D array of finite values")
        if p.lo is not None and (np.any(v <= p.lo) if p.lo_open else np.any(v < p.lo)):
            raise ValueError(f"{n} ({p.doc}) must be {'>' if p.lo_open else '>='} {p.lo}, got {v}")
        if p.hi is not None and (np.any(v >= p.hi) if p.hi_open else np.any(v > p.hi)):
            raise ValueError(f"{n} ({p.doc}) must be {'<' if p.hi_open else '<='} {p.hi}, got {v}")
        dtype = np.asarray(st.params_of(args).filt.q).dtype
        for x in (np.min(v), np.max(v)):  # validate every grid value as a parameter
            validate(scenario, st.params_of(p.set(args, np.asarray(x, dtype))))


def run_sweep(spec: SweepSpec, store: str, scenario=None, params=None, progress: bool | None = None,
              max_blocks: int | None = None, on_block: Callable | None = None, scheduler=None, args=None) -> dict:
    """Run (or resume) a sweep into the Zarr store ``store``; returns a summary dict.

    scenario: default :func:`default_scenario` of the study; params: default Params;
    args: the study's trial arguments (default :func:`base_args` of scenario and params).
    max_blocks: stop after computing this many blocks (used to test interruption).
    scheduler: None (this process), a ``distributed.Client`` or a scheduler address
      ("tcp://HOST:PORT"): blocks become Dask tasks, this process writes the store.
    """
    import xarray as xr

    from circumnav_jax import __version__
    from circumnav_jax.sim.scenario import default_params, validate

    st = _study(spec.study)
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
    _validate_grid(spec, scenario, args)
    t0 = time.perf_counter()
    _, methods, metric_names, trial_metrics = st.metrics(scenario)
    names = list(spec.grid)
    shape = tuple(len(spec.grid[n]) for n in names)
    rows = min(spec.grid_rows, shape[0])
    tchunk = min(spec.trial_chunk, spec.trials)
    n_gblocks = -(-shape[0] // rows)
    n_tblocks = -(-spec.trials // tchunk)
    fp = _fingerprint(spec, scenario, args)

    dims = tuple(names) + ("trial", "method")
    tdims = tuple(names) + ("trial",)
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
        data.update({m: (tdims, np.full(full[:-1], np.nan)) for m in trial_metrics})
        data["done"] = (("grid_block", "trial_block"), np.zeros((n_gblocks, n_tblocks), bool))
        defaults = {n: float(np.asarray(st.parameters[n].get(args)).reshape(-1)[0]) for n in names}
        ds0 = xr.Dataset(data, coords=coords, attrs={
            "study": spec.study, "fingerprint": fp, "seed": spec.seed, "trials": spec.trials,
            "grid": json.dumps({n: np.asarray(spec.grid[n]).tolist() for n in names}),
            "defaults": json.dumps(defaults),
            "parameters": json.dumps({n: st.parameters[n].doc for n in names}),
            "scenario": repr(scenario), "package_version": __version__, "git_commit": _git_commit(),
            "dtype": str(np.asarray(params.filt.q).dtype), "created": time.strftime("%Y-%m-%dT%H:%M:%S")})
        enc = {m: {"chunks": (rows,) + shape[1:] + (tchunk, len(methods))} for m in metric_names}
        enc.update({m: {"chunks": (rows,) + shape[1:] + (tchunk,)} for m in trial_metrics})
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
        vars_.update({m: (tdims, values[m][: r1 - r0, ..., : t_1 - t_0]) for m in trial_metrics})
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
            write(g, t, compute_block(spec, scenario, params, g, t, args))
            computed += 1
    else:
        # chunks become Dask tasks; results come back to this process, the only writer
        from distributed import Client, as_completed

        client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
        try:
            futures = {client.submit(_dask_block, spec, scenario, params, g, t, x64, args, pure=False): (g, t)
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
