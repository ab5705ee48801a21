"""Sweep parameters and the study adapter a sweep receives.

* :class:`SweepParameter`: a sweepable scalar (getter, setter, description, bounds);
  :func:`field_parameter` and :func:`element_parameter` build one from a field path into the
  trial's array arguments, :func:`params_parameters` the ones of
  :class:`~circumnav_jax.sim.scenario.Params` (:data:`PARAMETERS`).
* :class:`SweepStudy`: what the engine (:mod:`circumnav_jax.experiment.sweep`) knows of a
  study: its name, its sweepable parameters, its default scenario, its trial's array
  arguments and its per-trial metrics. The adapters live with their studies
  (``circumnav_jax.studies.<study>.sweep``; by name: ``circumnav_jax.studies.registry``).
* A grid is given as ``name=lo:hi:n`` (linspace) or ``name=v1,v2,...`` per parameter
  (:func:`parse_param`); an unknown name is refused with the list of the study's names.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import numpy as np

from circumnav_jax.numerics.tree_paths import field_path

__all__ = ["PARAMETERS", "LOOP_PARAMS", "SweepParameter", "SweepStudy", "field_parameter", "element_parameter",
           "params_parameters", "set_param", "parameters", "describe", "default_scenario", "base_args", "set_value",
           "parse_param", "grid_args", "validate_grid"]

PARAMETERS = {
    "a": ("filt", "a"), "p0": ("filt", "p0"), "rls_lambda": ("filt", "rls_lambda"),
    "uwb_sigma": ("noise", "uwb_sigma"), "uwb_outlier_prob": ("noise", "uwb_outlier_prob"),
    "vio_sigma": ("noise", "vio_sigma"), "vio_bias": ("noise", "vio_bias"), "accel_sigma": ("noise", "accel_sigma"),
    "uwb_bias_sigma": ("noise", "uwb_bias_sigma"), "sigma_star_uwb": ("uwb", "sigma_star"), "beta": ("uwb", "beta"),
    "radius": ("traj", "radius"), "period": ("traj", "period"),
}
"""Sweepable scalar parameters of :class:`~circumnav_jax.sim.scenario.Params`: name -> (Params field, subfield)."""

LOOP_PARAMS = ("a", "p0", "uwb_sigma", "uwb_outlier_prob", "vio_sigma", "vio_bias", "accel_sigma", "uwb_bias_sigma",
               "sigma_star_uwb", "beta")
"""The Params names that the open and closed loops use (their trajectories are not Params.traj's)."""


class SweepParameter(NamedTuple):
    """A sweepable scalar: ``get(args)`` its value, ``set(args, v)`` args with it replaced (args
    may carry a leading grid axis, then v has it too); bounds checked on the grid values
    (Params fields are also checked by :func:`~circumnav_jax.sim.scenario.validate`).

    units, long_name: the attributes of its coordinate in a sweep store (units "1" for a
    dimensionless number; a store is not written for a parameter without units)."""

    get: Callable
    set: Callable
    doc: str
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    units: str | None = None
    long_name: str | None = None


@dataclasses.dataclass(frozen=True)
class SweepStudy:
    """A study as the sweep engine sees it (equal and hashed by ``name`` only, so the engine's
    compiled block functions are cached per study; it pickles for Dask: module-level
    functions, no lambdas).

    name: the study's name (recorded in the store and its fingerprint);
    parameters: {name: SweepParameter}; scenario(): the default Scenario; base(scenario,
    params): the trial's array arguments; metrics(scenario): (trial_fn(key, args) -> {metric:
    (n_methods,) or ()}, methods, metric names with a method axis, per-trial metric names);
    variables: {metric: (units, long_name)}, the attributes of each metric's variable in the
    store (every metric needs one);
    params_of(args) -> Params (for validate); batched: trial_fn takes the block's keys (C,)
    itself (trials as the loop's fast axis); digest_args: the store's fingerprint includes a
    digest of the base arguments (False only where earlier stores had none).
    """

    name: str
    parameters: dict = dataclasses.field(compare=False)
    scenario: Callable = dataclasses.field(compare=False)
    base: Callable = dataclasses.field(compare=False)
    metrics: Callable = dataclasses.field(compare=False)
    params_of: Callable = dataclasses.field(compare=False)
    variables: dict = dataclasses.field(default_factory=dict, compare=False)
    batched: bool = dataclasses.field(default=False, compare=False)
    digest_args: bool = dataclasses.field(default=True, compare=False)

    def parameter(self, name: str) -> SweepParameter:
        """The sweep parameter ``name``; a clear error listing the study's names otherwise."""
        if name not in self.parameters:
            raise ValueError(f"unknown sweep parameter {name!r} for study {self.name!r}; choose from "
                             f"{sorted(self.parameters)}")
        return self.parameters[name]


def set_param(params, name: str, value):
    """Params with the parameter ``name`` (:data:`PARAMETERS`) replaced."""
    group, field = PARAMETERS[name]
    sub = getattr(params, group)
    return params._replace(**{group: sub._replace(**{field: value})})


def field_parameter(path: tuple, doc: str, **fields) -> SweepParameter:
    """The scalar field at ``path`` in the trial's arguments, e.g. ("cl", "control", "kp");
    ``fields``: the bounds, ``units`` and ``long_name`` of :class:`SweepParameter`."""
    get, put = field_path(path)
    return SweepParameter(get, put, doc, **fields)


def element_parameter(path: tuple, index, doc: str, **fields) -> SweepParameter:
    """Element(s) ``index`` of the last axis of an array field (every element set to v)."""
    get_arr, put = field_path(path)

    def get(a):
        return np.asarray(get_arr(a))[..., index]

    def set_(a, v):
        arr = np.array(get_arr(a), copy=True)
        v = np.asarray(v, arr.dtype)
        arr[..., index] = v[..., None] if np.ndim(arr[..., index]) > np.ndim(v) else v
        return put(a, arr)

    return SweepParameter(get, set_, doc, **fields)


_PARAM_INFO = {
    "a": ("modified KF tanh(a k) rate", "1", "tanh rate a of the modified KF"),
    "p0": ("relative filters' initial covariance p0 * I", "m^2", "initial covariance p0 of the relative filters "
           "(P_0 = p0 I; m^2 on the position, m^2/s^2 on the velocity entries)"),
    "rls_lambda": ("RLS forgetting factor", "1", "RLS forgetting factor lambda"),
    "uwb_sigma": ("raw UWB range noise (m)", "m", "raw UWB range noise std"),
    "uwb_outlier_prob": ("raw UWB outlier probability", "1", "raw UWB outlier probability"),
    "vio_sigma": ("VIO displacement noise (m per axis and step)", "m", "VIO displacement noise std per axis and step"),
    "vio_bias": ("VIO velocity bias std (m/s)", "m/s", "VIO velocity bias std"),
    "accel_sigma": ("quadrotor acceleration disturbance (m/s^2)", "m/s^2", "quadrotor acceleration disturbance std"),
    "uwb_bias_sigma": ("time-correlated UWB range error std (m)", "m", "time-correlated UWB range error std"),
    "sigma_star_uwb": ("Algorithm 1 sigma*_uwb (m)", "m", "Algorithm 1 range noise sigma*_uwb"),
    "beta": ("Algorithm 1 EWM weight", "1", "Algorithm 1 EWM weight beta"),
    "radius": ("reference circle radius (m)", "m", "reference circle radius"),
    "period": ("reference circle period (s)", "s", "reference circle period"),
}
"""Of each :data:`PARAMETERS` name: (description, units, long name)."""


def params_parameters(names, prefix: tuple) -> dict:
    """{name: SweepParameter} of the Params names ``names``, the Params at field path ``prefix``
    of the trial's arguments (() when the arguments are the Params)."""
    out = {}
    for n in names:
        doc, units, long_name = _PARAM_INFO[n]
        out[n] = field_parameter(prefix + PARAMETERS[n], "Params." + ".".join(PARAMETERS[n]) + ": " + doc,
                                 units=units, long_name=long_name)
    return out


# ---- what the engine asks of a study ----------------------------------------------------------

def parameters(study: SweepStudy) -> list:
    """The sweepable names of ``study``, sorted."""
    return sorted(study.parameters)


def describe(study: SweepStudy) -> dict:
    """{name: description} of the study's sweepable parameters."""
    return {n: p.doc for n, p in sorted(study.parameters.items())}


def default_scenario(study: SweepStudy):
    """The Scenario a sweep of ``study`` uses unless given one."""
    return study.scenario()


def base_args(study: SweepStudy, scenario=None, params=None):
    """The study's trial arguments at the defaults (Params, and the study's own parameters)."""
    from circumnav_jax.sim.scenario import default_params

    return study.base(scenario or study.scenario(), params if params is not None else default_params())


def set_value(study: SweepStudy, args, name: str, value):
    """``args`` (from :func:`base_args`, optionally with a leading grid axis) with ``name`` set."""
    return study.parameter(name).set(args, value)


def parse_param(spec: str, study: SweepStudy):
    """``name=lo:hi:n`` -> (name, linspace(lo, hi, n)); ``name=v1,v2`` -> (name, [v1, v2])."""
    if "=" not in spec:
        raise ValueError(f"--param must look like name=lo:hi:n or name=v1,v2,...; got {spec!r}")
    name, rhs = spec.split("=", 1)
    name = name.strip()
    study.parameter(name)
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


def grid_args(study: SweepStudy, base, grid: dict, rows: slice):
    """Trial arguments with a leading axis over the block's grid points (first parameter's rows x the rest)."""
    names = list(grid)
    axes = [np.asarray(grid[names[0]])[rows]] + [np.asarray(grid[n]) for n in names[1:]]
    mesh = np.meshgrid(*axes, indexing="ij")
    flat = [m.reshape(-1) for m in mesh]
    G = flat[0].size
    dtype = np.asarray(study.params_of(base).filt.q).dtype

    def bcast(v):
        v = np.asarray(v)
        if np.issubdtype(v.dtype, np.floating):
            v = v.astype(dtype)
        return np.broadcast_to(v, (G,) + v.shape)

    p = jax.tree_util.tree_map(bcast, base)
    for n, v in zip(names, flat):
        p = set_value(study, p, n, v.astype(dtype))
    return p, G


def validate_grid(study: SweepStudy, grid: dict, scenario, args) -> None:
    """Every grid name known, its values finite and within the parameter's bounds, and each
    grid's extremes valid parameters of the scenario."""
    from circumnav_jax.sim.scenario import validate

    for n, v in grid.items():
        p = study.parameter(n)
        v = np.asarray(v, float)
        if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)):
            raise ValueError(f"the grid of {n!r} must be a non-empty 1-D array of finite values")
        if p.lo is not None and (np.any(v <= p.lo) if p.lo_open else np.any(v < p.lo)):
            raise ValueError(f"{n} ({p.doc}) must be {'>' if p.lo_open else '>='} {p.lo}, got {v}")
        if p.hi is not None and (np.any(v >= p.hi) if p.hi_open else np.any(v > p.hi)):
            raise ValueError(f"{n} ({p.doc}) must be {'<' if p.hi_open else '<='} {p.hi}, got {v}")
        dtype = np.asarray(study.params_of(args).filt.q).dtype
        for x in (np.min(v), np.max(v)):  # validate every grid value as a parameter
            validate(scenario, study.params_of(p.set(args, np.asarray(x, dtype))))
