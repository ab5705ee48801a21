"""Setup of the circumnavigation study: its constants, configuration, scenario and closed-loop arguments."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from circumnav_jax.estimation.event_triggered_dkf import ci_dkf, event_triggered_dkf
from circumnav_jax.sim import visibility
from circumnav_jax.sim.closed_loop import ClosedLoopParams, TargetPath, default_closed_loop_params
from circumnav_jax.sim.scenario import Params, Scenario

__all__ = ["StudyConfig", "default_scenario", "scenario_params"]


N_SLOTS = 8

T_FAIL = 60.0

STEADY_S = 30.0

REFORM_TOL_DEG = 10.0

HOLD_S = 10.0

WAYPOINTS = np.array([[25.0, 0.0], [8.0, 4.0], [-8.0, -4.0], [-25.0, 0.0]])

OCCLUDERS = np.array([[15.0, 3.5, 0.6], [3.0, 1.0, 0.5], [-4.0, -4.5, 0.7], [-14.0, -1.0, 0.5]])

DKF = {"event_dkf": event_triggered_dkf, "ci_dkf": ci_dkf}


class StudyConfig(NamedTuple):
    trials: int = 200
    seed: int = 0
    per_n_trials: int = 24
    dkf: str = "ci_dkf"
    chunk_size: int | None = None
    progress: bool | None = None


def default_scenario(n_slots: int = N_SLOTS) -> Scenario:
    return Scenario(n_agents=n_slots, n_steps=1200, dt=0.1, burn_in_s=STEADY_S, record_every=5)


def scenario_params(n_present: int, fail_slot: int | None, params: Params, dtype=np.float64,
                    n_slots: int = N_SLOTS) -> ClosedLoopParams:
    """n_present quadrotors spread over half a circle, the walking target, the occluders,
    slot ``fail_slot`` failing at T_FAIL (None: no failure)."""
    cl = default_closed_loop_params(n_slots, 0.1, dtype, accel_sigma=float(params.noise.accel_sigma))
    fail = np.full(n_slots, -1.0)
    fail[:n_present] = np.inf
    if fail_slot is not None:
        fail[fail_slot] = T_FAIL
    ang = np.full(n_slots, 0.0)
    ang[:n_present] = np.linspace(-np.pi / 2, np.pi / 2, n_present) if n_present > 1 else 0.0
    return cl._replace(
        path=TargetPath(waypoints=WAYPOINTS.astype(dtype), speed=np.asarray(0.5, dtype),
                        jitter=np.asarray(0.05, dtype), kp=np.asarray(1.0, dtype), kv=np.asarray(2.0, dtype)),
        occluders=visibility.Occluders(circles=OCCLUDERS.astype(dtype), boxes=np.zeros((0, 5), dtype)),
        fail_time=fail.astype(dtype), init_angle=(ang + np.pi).astype(dtype))
