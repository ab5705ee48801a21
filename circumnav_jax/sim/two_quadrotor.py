"""Open-loop simulation of the paper's Sec. V-A set-up: two quadrotors on one circle.

The quadrotors fly a circle of radius ``traj.radius`` about the origin, symmetric
(phases 0 and pi), ``traj.period`` seconds a revolution, tracked by a truth-side
controller (this study's control may follow the true circle; the closed loop with the
paper's formation controller is a separate module). Each step produces exactly what
quadrotor 1 has for neighbour 2: the Algorithm 1 range, the relative VIO displacement
and the relative control of the previous step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from circumnav_jax.sim import dynamics, sensors
from circumnav_jax.estimation import uwb_preprocessing
from circumnav_jax.estimation.relative_kf import RelInputs
from circumnav_jax.sim.scenario import Params, Scenario

__all__ = ["PairTrajectory", "simulate_circle_pair"]


class PairTrajectory(NamedTuple):
    """Truth and measurements for the ordered pair (1, 2), steps k = 1..n_steps.

    p_ij, v_ij: true relative position and velocity (T, 2).
    inputs: RelInputs with leading time axis (what the filters consume).
    d_true: true range at t_k (T,).
    uwb: Algorithm 1 counts per step (UwbInfo with (T,) fields).
    """

    p_ij: jnp.ndarray
    v_ij: jnp.ndarray
    inputs: RelInputs
    d_true: jnp.ndarray
    uwb: uwb_preprocessing.UwbInfo


def simulate_circle_pair(key, scenario: Scenario, params: Params, dtype=None) -> PairTrajectory:
    """Simulate one trial (unbatched; vmap over keys for Monte-Carlo).

    All random draws of the trial are made up front in a few vectorised calls (fast on
    every backend), then the truth is integrated with its tracking controller, the raw
    200 Hz ranges are formed, and Algorithm 1 runs over each filter period.
    """
    dtype = dtype or jnp.asarray(params.traj.radius).dtype
    n, tr = params.noise, params.traj
    dt, T, R = scenario.dt, scenario.n_steps, scenario.uwb_ratio
    phases = jnp.array([0.0, jnp.pi], dtype)
    ka, kg, ko, km, kb, kvio, kvb, kb0 = jax.random.split(key, 8)
    w = n.accel_sigma * jax.random.normal(ka, (T, 2, 2), dtype)
    gauss = n.uwb_sigma * jax.random.normal(kg, (T, R), dtype)
    is_out = jax.random.uniform(ko, (T, R), dtype) < n.uwb_outlier_prob
    out_mag = jax.random.uniform(km, (T, R), dtype, n.uwb_outlier_low, n.uwb_outlier_high)
    eps_b = jax.random.normal(kb, (T, R), dtype)
    mu = n.vio_sigma * jax.random.normal(kvio, (T, 2, 2), dtype)
    vel_bias = n.vio_bias * jax.random.normal(kvb, (2, 2), dtype)
    b0 = n.uwb_bias_sigma * jax.random.normal(kb0, (), dtype)

    # truth: double integrators tracking their reference circles (eq:dynamic_uav)
    p0, v0, a0 = dynamics.circle_reference(jnp.zeros((), dtype), tr.radius, tr.period, phases)
    x0 = jnp.concatenate([p0, v0], axis=-1)  # (2 agents, 4)
    u0 = dynamics.tracking_control(x0, p0, v0, a0, tr.kp, tr.kv)

    def truth_step(carry, inp):
        x, u = carry
        k, wk = inp
        x_new = dynamics.double_integrator_step(x, u, wk, dt)
        pr, vr, ar = dynamics.circle_reference(k * dt, tr.radius, tr.period, phases)
        u_new = dynamics.tracking_control(x_new, pr, vr, ar, tr.kp, tr.kv)
        return (x_new, u_new), (x_new, u)

    ks = jnp.arange(1, T + 1, dtype=dtype)
    _, (xs, us) = jax.lax.scan(truth_step, (x0, u0), (ks, w))
    x_all = jnp.concatenate([x0[None], xs], axis=0)  # (T + 1, 2, 4)
    p_rel = x_all[:, 0, :2] - x_all[:, 1, :2]

    # raw UWB: linear motion within a period (exact for the discrete model)
    bias = sensors.ou_bias_series(b0, eps_b, dt / R, n)
    raw, true_r = sensors.uwb_raw_series(p_rel, gauss, jnp.where(is_out, out_mag, 0.0), bias)

    def uwb_step(state, raw_k):
        state, d_k, info = uwb_preprocessing.filter_period(state, raw_k, params.uwb, scenario.uwb_reset_after)
        return state, (d_k, info)

    _, (d, uinfo) = jax.lax.scan(uwb_step, uwb_preprocessing.init(dtype), raw)

    # VIO displacements (eq:vio) and what agent 1 receives from agent 2
    delta_i = sensors.vio_displacement_series(x_all[:, :, :2], vel_bias, mu, dt)  # (T, 2, 2)
    inputs = RelInputs(d=d, delta=delta_i[:, 0] - delta_i[:, 1], u_prev=us[:, 0] - us[:, 1])
    v_rel = xs[:, 0, 2:] - xs[:, 1, 2:]
    return PairTrajectory(p_rel[1:], v_rel, inputs, true_r[:, -1], uinfo)
