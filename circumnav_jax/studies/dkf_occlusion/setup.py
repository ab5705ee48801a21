"""Setup of the dkf-occlusion study: methods, the occluding box, variants (still, walking), the DKF's parameters."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from circumnav_jax.estimation.event_triggered_dkf import (
    DkfParams,
    always_fuse_dkf,
    ci_dkf,
    event_triggered_dkf,
    local_kf,
)
from circumnav_jax.sim.open_loop import OpenLoopParams, default_open_loop_params
from circumnav_jax.sim.scenario import Params, Scenario

__all__ = ["METHODS", "DIAGNOSTICS", "StudyConfig", "default_scenario", "occlusion_centres", "dkf_params",
           "variant_params"]


METHODS = ("event_dkf", "always_fuse_dkf", "ci_dkf", "local_kf", "centralized_kf")

DIAGNOSTICS = ("event_dkf_true_rel", "always_fuse_dkf_true_rel")

ALL = METHODS + DIAGNOSTICS

LABELS = {"event_dkf": "event-triggered DKF (paper)", "always_fuse_dkf": "always-fuse DKF",
          "ci_dkf": "event-triggered DKF + covariance intersection", "local_kf": "local KF",
          "centralized_kf": "centralized oracle KF",
          "event_dkf_true_rel": "event-triggered DKF, true relative state",
          "always_fuse_dkf_true_rel": "always-fuse DKF, true relative state"}

FACTORIES = {"event_dkf": event_triggered_dkf, "always_fuse_dkf": always_fuse_dkf, "ci_dkf": ci_dkf,
             "local_kf": local_kf}

GROUPS = {"event_dkf": ("event_dkf", "event_dkf_true_rel"), "always_fuse_dkf": ("always_fuse_dkf", "always_fuse_dkf_true_rel"),
          "ci_dkf": ("ci_dkf",), "local_kf": ("local_kf",)}

VARIANTS = ("still", "walking")

BOX = (0.9, 0.0, 0.1, 0.7, 0.0)  # centre offset from the target (x, y), half-length, half-width, angle

EPSILON = 0.5

SINCE_BIN_S = 0.5

SINCE_BINS = 24  # 0 .. 12 s after the occlusion began (last bin: 11.5 s and later)

TRUE_REL_VAR = 1e-4


class StudyConfig(NamedTuple):
    trials: int = 500
    seed: int = 0
    chunk_size: int | None = None
    progress: bool | None = None
    sensitivity_trials: int = 100  # walking-target reruns with other epsilon / Q_i0 (0: skip)


def default_scenario() -> Scenario:
    return Scenario(n_agents=2, n_steps=1200, dt=0.1, burn_in_s=30.0, record_every=2)


def occlusion_centres(phase0, period, box_angle, t_end):
    """Times at which each quadrotor is straight behind the box (bearing from the target =
    box direction), sorted: the centres of the occluded intervals for the nominal circle."""
    w = 2.0 * np.pi / period
    out = []
    for ph in np.atleast_1d(phase0):
        t = np.mod(box_angle - ph, 2 * np.pi) / w
        while t < t_end:
            out.append(t)
            t += period
    return np.sort(np.array(out))


def dkf_params(params: Params, dt: float, jitter: float = 0.05) -> DkfParams:
    """Q_i0 matched to the simulated disturbances, epsilon = 0.5 (module docstring)."""
    dtype = np.asarray(params.traj.radius).dtype
    qv = dt * dt * (float(params.noise.accel_sigma) ** 2 + jitter ** 2)
    return DkfParams(q=np.array([1e-5, 1e-5, qv, qv], dtype), epsilon=np.asarray(EPSILON, dtype))


def variant_params(variant: str, scenario: Scenario, params: Params) -> OpenLoopParams:
    """The open-loop parameters of the ``still`` or ``walking`` variant."""
    dtype = np.asarray(params.traj.radius).dtype
    ol = default_open_loop_params(scenario.n_agents, dtype)
    t_end = scenario.n_steps * scenario.dt
    turns = occlusion_centres(ol.phase0, float(params.traj.period), BOX[4], t_end).astype(dtype)
    boxes = np.array([BOX], dtype)
    ol = ol._replace(occluders=ol.occluders._replace(boxes=boxes), occluders_follow=np.asarray(1.0, dtype))
    if variant == "still":
        tgt = ol.target._replace(speed=np.asarray(0.0, dtype), jitter=np.asarray(0.0, dtype), turn_times=turns)
    elif variant == "walking":
        tgt = ol.target._replace(speed=np.asarray(0.5, dtype), jitter=np.asarray(0.05, dtype), turn_times=turns)
    else:
        raise ValueError(f"unknown variant {variant!r}; choose from {VARIANTS}")
    return ol._replace(target=tgt)


def _sensitivity_settings(dkfp: DkfParams) -> dict:
    """Other epsilon and position entries of Q_i0 (the paper gives neither)."""
    dtype = np.asarray(dkfp.q).dtype
    out = {f"epsilon {e}": dkfp._replace(epsilon=np.asarray(e, dtype)) for e in (0.1, 0.9)}
    for qp in (0.0, 1e-3):
        q = np.array(dkfp.q, dtype)
        q[:2] = qp
        out[f"Q position {qp:g}"] = dkfp._replace(q=q)
    return out
