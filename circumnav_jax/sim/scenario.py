"""Scenario (static configuration) and Params (array parameters) of a simulated run.

Params bundles the truth noise (:class:`NoiseParams`), what the filters assume
(:class:`~circumnav_jax.estimation.uwb_preprocessing.UwbParams`,
:class:`~circumnav_jax.estimation.relative_kf.RelFilterParams`, defined beside the filters
they parameterise) and the reference trajectory (:class:`TrajectoryParams`).

The split is what lets one compiled function serve a whole sweep: everything in
:class:`Scenario` is a Python value baked into the trace (array shapes, loop lengths,
flags), everything in :class:`Params` is a pytree of arrays that can be vmapped over,
swept and differentiated.

Defaults follow ``shared/DESIGN.md`` ("Decisions where the paper is silent") and the
paper's Sec. V-A set-up for Table I.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from circumnav_jax.estimation.relative_kf import RelFilterParams
from circumnav_jax.estimation.uwb_preprocessing import UwbParams

__all__ = [
    "Scenario",
    "NoiseParams",
    "UwbParams",
    "RelFilterParams",
    "TrajectoryParams",
    "Params",
    "default_params",
    "validate",
]


@dataclasses.dataclass(frozen=True)
class Scenario:
    """Static configuration of a simulated run (hashable; part of the compiled trace).

    Attributes:
      n_agents: number of quadrotors N (>= 2).
      n_steps: filter steps simulated (k = 1..n_steps after the initial state).
      dt: filter period Delta t in seconds (10 Hz detection rate by default).
      uwb_rate_hz: raw UWB sampling rate; ``uwb_rate_hz * dt`` raw samples per filter
        period must be an integer (Algorithm 1 downsamples by it).
      uwb_reset_after: Algorithm 1 resets to the raw sample after this many consecutive
        3-sigma rejections (DESIGN pitfall 8).
      burn_in_s: seconds excluded from the "steady" metrics (one revolution = 30 s).
      record_every: keep per-step diagnostics every this many steps (coarse time grid).
    """

    n_agents: int = 2
    n_steps: int = 900
    dt: float = 0.1
    uwb_rate_hz: float = 200.0
    uwb_reset_after: int = 20
    burn_in_s: float = 30.0
    record_every: int = 5

    def __post_init__(self):
        validate_scenario(self)

    @property
    def uwb_ratio(self) -> int:
        """Raw UWB samples per filter period (20 for 200 Hz / 10 Hz)."""
        return int(round(self.uwb_rate_hz * self.dt))

    @property
    def burn_in_steps(self) -> int:
        return int(round(self.burn_in_s / self.dt))


class NoiseParams(NamedTuple):
    """Truth noise of the simulator (what the world does, not what the filter assumes).

    uwb_sigma: raw UWB Gaussian range noise (m).
    uwb_outlier_prob: probability that a raw sample is an NLOS-like outlier.
    uwb_outlier_low, uwb_outlier_high: outliers add U(low, high) metres (positive).
    uwb_bias_sigma, uwb_bias_tau: optional time-correlated range error, a per-link
      Ornstein-Uhlenbeck process with stationary std ``uwb_bias_sigma`` (m) and
      correlation time ``uwb_bias_tau`` (s); 0 disables it (default).
    vio_sigma: white VIO displacement noise per axis, per agent, per filter step (m).
    vio_bias: optional VIO velocity bias std (m/s per axis, drawn once per agent and
      trial); 0 disables it (default).
    accel_sigma: white acceleration disturbance of each quadrotor (m/s^2 per axis).
    """

    uwb_sigma: float | np.ndarray = 0.10
    uwb_outlier_prob: float | np.ndarray = 0.02
    uwb_outlier_low: float | np.ndarray = 0.3
    uwb_outlier_high: float | np.ndarray = 1.5
    uwb_bias_sigma: float | np.ndarray = 0.0
    uwb_bias_tau: float | np.ndarray = 2.0
    vio_sigma: float | np.ndarray = 0.01
    vio_bias: float | np.ndarray = 0.0
    accel_sigma: float | np.ndarray = 0.2


class TrajectoryParams(NamedTuple):
    """Reference circle flown by the quadrotors (paper Sec. V-A: 2 m, 30 s a revolution).

    kp, kv: gains of the truth-side tracking controller that keeps each simulated
      quadrotor on its reference circle (this study's controller may use truth).
    """

    radius: float | np.ndarray = 2.0
    period: float | np.ndarray = 30.0
    kp: float | np.ndarray = 1.0
    kv: float | np.ndarray = 1.5


class Params(NamedTuple):
    """All array parameters of a run: a pytree, so it can be vmapped, swept and differentiated."""

    noise: NoiseParams = NoiseParams()
    uwb: UwbParams = UwbParams()
    filt: RelFilterParams = RelFilterParams()
    traj: TrajectoryParams = TrajectoryParams()


def default_params(dtype=np.float64) -> Params:
    """The DESIGN.md / paper defaults as numpy arrays of ``dtype``."""
    import jax

    return jax.tree_util.tree_map(lambda v: np.asarray(v, dtype=dtype), Params())


def validate_scenario(sc: Scenario) -> None:
    """Raise ValueError naming the offending field of a Scenario."""
    if not isinstance(sc.n_agents, (int, np.integer)) or sc.n_agents < 2:
        raise ValueError(f"Scenario.n_agents must be an integer >= 2, got {sc.n_agents!r}")
    if not isinstance(sc.n_steps, (int, np.integer)) or sc.n_steps < 2:
        raise ValueError(f"Scenario.n_steps must be an integer >= 2, got {sc.n_steps!r}")
    if not (isinstance(sc.dt, (int, float)) and sc.dt > 0 and math.isfinite(sc.dt)):
        raise ValueError(f"Scenario.dt must be a positive finite number, got {sc.dt!r}")
    if not (sc.uwb_rate_hz > 0 and math.isfinite(sc.uwb_rate_hz)):
        raise ValueError(f"Scenario.uwb_rate_hz must be positive, got {sc.uwb_rate_hz!r}")
    ratio = sc.uwb_rate_hz * sc.dt
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
        raise ValueError(
            f"Scenario.uwb_rate_hz * Scenario.dt must be a positive integer (raw UWB samples "
            f"per filter period), got {sc.uwb_rate_hz} * {sc.dt} = {ratio}"
        )
    if not isinstance(sc.uwb_reset_after, (int, np.integer)) or sc.uwb_reset_after < 1:
        raise ValueError(f"Scenario.uwb_reset_after must be an integer >= 1, got {sc.uwb_reset_after!r}")
    if not (sc.burn_in_s >= 0 and round(sc.burn_in_s / sc.dt) < sc.n_steps):
        raise ValueError(
            f"Scenario.burn_in_s must be >= 0 and shorter than the run, got {sc.burn_in_s!r}"
        )
    if not isinstance(sc.record_every, (int, np.integer)) or sc.record_every < 1:
        raise ValueError(f"Scenario.record_every must be an integer >= 1, got {sc.record_every!r}")


def _concrete(v):
    """The numpy value of v, or None when v is a tracer (validation is skipped under jit)."""
    try:
        return np.asarray(v, dtype=np.float64)
    except Exception:  # a jax tracer cannot be converted
        return None


def validate(scenario: Scenario, params: Params) -> None:
    """Check a Scenario and a Params; raise ValueError naming the first bad field.

    Only concrete (non-traced) values are checked, so this can be called at entry points
    and is a no-op inside jit. Array parameters may carry leading sweep axes.
    """
    validate_scenario(scenario)

    def check(path: str, value, lo=None, hi=None, lo_open=False, hi_open=False, shape=None):
        v = _concrete(value)
        if v is None:
            return
        if shape is not None and v.shape[-len(shape):] != shape:
            raise ValueError(f"{path} must have trailing shape {shape}, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{path} must be finite, got {v}")
        if lo is not None and (np.any(v <= lo) if lo_open else np.any(v < lo)):
            raise ValueError(f"{path} must be {'>' if lo_open else '>='} {lo}, got {v}")
        if hi is not None and (np.any(v >= hi) if hi_open else np.any(v > hi)):
            raise ValueError(f"{path} must be {'<' if hi_open else '<='} {hi}, got {v}")

    n = params.noise
    for name in ("uwb_sigma", "uwb_outlier_low", "uwb_outlier_high", "uwb_bias_sigma",
                 "vio_sigma", "vio_bias", "accel_sigma"):
        check(f"Params.noise.{name}", getattr(n, name), lo=0.0)
    check("Params.noise.uwb_outlier_prob", n.uwb_outlier_prob, lo=0.0, hi=1.0)
    check("Params.noise.uwb_bias_tau", n.uwb_bias_tau, lo=0.0, lo_open=True)
    lo_v, hi_v = _concrete(n.uwb_outlier_low), _concrete(n.uwb_outlier_high)
    if lo_v is not None and hi_v is not None and np.any(hi_v < lo_v):
        raise ValueError("Params.noise.uwb_outlier_high must be >= uwb_outlier_low")
    check("Params.uwb.sigma_star", params.uwb.sigma_star, lo=0.0, lo_open=True)
    check("Params.uwb.beta", params.uwb.beta, lo=0.0, hi=1.0, hi_open=True)
    f = params.filt
    check("Params.filt.q", f.q, lo=0.0, shape=(4,))
    check("Params.filt.sigma_star", f.sigma_star, lo=0.0, lo_open=True, shape=(3,))
    check("Params.filt.sigma_delta", f.sigma_delta, lo=0.0, shape=(2,))
    check("Params.filt.a", f.a, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    check("Params.filt.p0", f.p0, lo=0.0, lo_open=True)
    check("Params.filt.rls_lambda", f.rls_lambda, lo=0.0, hi=1.0, lo_open=True)
    check("Params.filt.rls_p0", f.rls_p0, lo=0.0, lo_open=True)
    t = params.traj
    check("Params.traj.radius", t.radius, lo=0.0, lo_open=True)
    check("Params.traj.period", t.period, lo=0.0, lo_open=True)
    check("Params.traj.kp", t.kp, lo=0.0)
    check("Params.traj.kv", t.kv, lo=0.0)
