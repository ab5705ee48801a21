"""Study ``circumnavigation``: the closed loop with a walking target and a failure (paper Sec. V-C, Fig. 8).

Three quadrotors circumnavigate a target that walks at 0.5 m/s from right to left along a
piecewise-linear path past occluders (circles: trees, posts); radius 3 m (DESIGN.md,
outdoors), 30 s a revolution. At t2 = 60 s one quadrotor fails (stops sending and leaves
the formation's plane); the other two detect it by a 1 s message timeout, re-derive N and G
and must end on opposite sides. Every agent runs the loop of
:mod:`circumnav_jax.sim.closed_loop` on its own sensors and its neighbours' messages.

Two compiled functions: 3 agent slots for the main scenario and the same without a failure,
8 slots for N = 2..8 without a failure (absent slots have fail_time <= 0).

Metrics (truth side, live quadrotors, 95 % CIs over trials):
* radius error RMS: ||p_i - p_0|| - rho over steps after 30 s of formation;
* spacing error: per step, the largest |gap - 360/N| between angularly adjacent live
  quadrotors about the target (deg); reported as its mean over the steady steps (after 30 s,
  excluding the 30 s after the failure);
* re-formation time: seconds after the failure until the spacing error stays below 10 deg
  for at least 10 s;
* target-estimate RMSE: ||phat_i0 - p_i0|| after 30 s;
* minimum inter-agent distance (all steps, live pairs); control effort: mean ||u||^2;
* success: formed (spacing error below 10 deg for 10 s) within 30 s of the failure (without a
  failure: of the start), minimum separation above 0.5 m, radius RMS below 0.35 m and
  target RMSE below 0.5 m in that trial.

Modules: ``setup`` (constants, configuration, scenario), ``per_trial`` (one trial), ``report``
(figures and REPORT.md), ``study`` (the study: trials, summary, outputs), ``sweep`` (its sweep
adapter). The trial and the report read the setup, never each other.
"""

from circumnav_jax.studies.circumnavigation.study import main_summary, run
from circumnav_jax.studies.circumnavigation.setup import (
    DKF,
    HOLD_S,
    N_SLOTS,
    OCCLUDERS,
    REFORM_TOL_DEG,
    STEADY_S,
    T_FAIL,
    WAYPOINTS,
    StudyConfig,
    default_scenario,
    scenario_params,
)
from circumnav_jax.studies.circumnavigation.per_trial import trial

__all__ = ["DKF", "HOLD_S", "N_SLOTS", "OCCLUDERS", "REFORM_TOL_DEG", "STEADY_S", "StudyConfig", "T_FAIL",
           "WAYPOINTS", "default_scenario", "main_summary", "run", "scenario_params", "trial"]
