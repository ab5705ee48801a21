"""The circumnavigation study's sweep adapter (:data:`SWEEP`, for :mod:`circumnav_jax.experiment.sweep`).

3 quadrotors, slot :data:`FAIL_SLOT` failing at ``fail_time``, the study's walking target;
method ``ci_dkf``, the default target filter. Parameters: the loops' Params fields and the
:class:`~circumnav_jax.sim.closed_loop.ClosedLoopParams` gains, packet loss, failure time, ...
Metrics per trial: ``radius_rms`` (m), ``spacing_mean`` (deg), ``reform`` (s after the
failure until the spacing error stays below 10 deg for 10 s; inf if never), ``target_mse``
(m^2), ``min_sep`` (m), ``effort`` (mean ||u||^2) and ``success`` (0/1: the study's success
criterion). These are the study's definitions (:mod:`circumnav_jax.studies.circumnavigation`),
which use fixed windows (30 s of formation, a 30 s re-formation budget), so a run should last
at least fail_time + 40 s.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from circumnav_jax.experiment.sweep_grid import (
    LOOP_PARAMS,
    SweepStudy,
    element_parameter,
    field_parameter,
    params_parameters,
)
from circumnav_jax.studies.circumnavigation.per_trial import trial
from circumnav_jax.studies.circumnavigation.setup import STEADY_S, default_scenario, scenario_params

__all__ = ["FAIL_SLOT", "METRICS", "SWEEP", "VARIABLES", "CircumnavigationArgs"]

FAIL_SLOT = 1
"""The circumnavigation sweep's failing quadrotor (as in the study)."""

METRICS = ("radius_rms", "spacing_mean", "reform", "target_mse", "min_sep", "effort", "success")

VARIABLES = {
    "radius_rms": ("m", "RMS radius error of the live quadrotors after the first 30 s"),
    "spacing_mean": ("deg", "mean over the steady steps of the largest spacing error |gap - 360/N|"),
    "reform": ("s", "time after the failure until the spacing error stays below 10 deg for 10 s (inf: never)"),
    "target_mse": ("m^2", "mean squared error of the live quadrotors' target estimates after the first 30 s"),
    "min_sep": ("m", "minimum separation between live quadrotors"),
    "effort": ("m^2/s^4", "mean squared control input ||u||^2 of the live quadrotors after the first 30 s"),
    "success": ("1", "success of the trial (1: the study's success criterion met)"),
}
"""Units and long name of each metric's variable in the store."""


class CircumnavigationArgs(NamedTuple):
    """The array arguments of a circumnavigation trial."""

    params: object  # Params
    cl: object  # ClosedLoopParams


def _parameters() -> dict:
    c = ("cl", "control")
    f = field_parameter
    p = params_parameters(LOOP_PARAMS, ("params",))
    p.update({
        "kp": f(c + ("kp",), "formation PD gain kp of u1 (default 1.5)", lo=0.0, units="1/s^2",
                long_name="formation PD gain K_p of u1"),
        "kv": f(c + ("kv",), "formation PD gain kv of u1 (default 1.5)", lo=0.0, units="1/s",
                long_name="formation PD gain K_v of u1"),
        "k_rho": f(c + ("k_rho",), "radius gain k_rho of u2 (default 0.3)", lo=0.0, units="1/(m s^2)",
                   long_name="radius gain K_rho of u2"),
        "k_psi": f(c + ("k_psi",), "yaw gain per step (default 0.5)", lo=0.0, units="1",
                   long_name="yaw gain K_psi per step"),
        "g": f(c + ("g",), "oscillator coupling G_l (default 3)", lo=0.0, units="rad/s",
               long_name="oscillator coupling G_l"),
        "U1": f(c + ("u1_max",), "saturation bound U1 of u1 (m/s^2; default 2)", lo=0.0, lo_open=True,
                units="m/s^2", long_name="saturation bound U1 of u1"),
        "U2": f(c + ("u2_max",), "saturation bound U2 of u2 (m/s^2; default 1)", lo=0.0, lo_open=True,
                units="m/s^2", long_name="saturation bound U2 of u2"),
        "rho": f(c + ("rho",), "circle radius (m; default 3)", lo=0.0, lo_open=True, units="m",
                 long_name="circle radius rho"),
        "period": f(c + ("period",), "seconds a revolution (default 30)", lo=0.0, lo_open=True, units="s",
                    long_name="seconds a revolution of the formation"),
        "epsilon": f(("cl", "dkf", "epsilon"), "DKF consensus gain epsilon (default 0.5)", lo=0.0, hi=1.0,
                     lo_open=True, hi_open=True, units="1", long_name="consensus gain epsilon of the DKF"),
        "loss": f(("cl", "comm", "loss"), "packet-loss probability of every link (default 0)", lo=0.0, hi=1.0,
                  units="1", long_name="packet-loss probability of every link"),
        "timeout_s": f(("cl", "comm", "timeout_s"), "silence before a neighbour is dropped (s; default 1)",
                       lo=0.0, lo_open=True, units="s", long_name="silence before a neighbour is dropped"),
        "fail_time": element_parameter(("cl", "fail_time"), FAIL_SLOT,
                                       "failure time of the failing quadrotor (s; default 60)", lo=0.0, lo_open=True,
                                       units="s", long_name="failure time of the failing quadrotor"),
        "target_speed": f(("cl", "path", "speed"), "target walking speed (m/s; default 0.5)", lo=0.0, units="m/s",
                          long_name="target walking speed"),
    })
    return p


def _scenario():
    return default_scenario(3)


def _base(scenario, params):
    if scenario.n_agents != 3:
        raise ValueError(f"the circumnavigation sweep has 3 agent slots, got n_agents={scenario.n_agents}")
    return CircumnavigationArgs(params, scenario_params(3, FAIL_SLOT, params, np.asarray(params.filt.q).dtype,
                                                        n_slots=3))


def _params_of(args):
    return args.params


def _metrics(scenario, dkf: str = "ci_dkf"):
    def fn(keys, a: CircumnavigationArgs):  # a block of trials at once (the closed loop's fast form)
        o = trial(keys, a.params, a.cl, scenario, dkf)
        success = ((o["reform"] <= STEADY_S) & (o["min_sep"] > 0.5) & (o["radius_rms"] < 0.35)
                   & (jnp.sqrt(o["target_mse"]) < 0.5) & o["finite"])
        r = {m: o[m][..., None] for m in METRICS if m != "success"}
        r["success"] = success.astype(o["radius_rms"].dtype)[..., None]
        return r

    return fn, (dkf,), METRICS, ()


SWEEP = SweepStudy("circumnavigation", _parameters(), _scenario, _base, _metrics, _params_of,
                   variables=VARIABLES, batched=True)
"""The circumnavigation sweep."""
