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

from . import dynamics, sensors, uwb_preprocessing
from .relative_kf import RelInputs
from .scenario import Params, Scenario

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
    """Simulate one trial (unbatched; vmap over keys for Monte-Carlo)."""
    dtype = dtype or jnp.asarray(params.traj.radius).dtype
    n, tr = params.noise, params.traj
    dt = scenario.dt
    R = scenario.uwb_ratio
    dt_uwb = dt / R
    phases = jnp.array([0.0, jnp.pi], dtype)

    k_init, k_steps = jax.random.split(key)
    kb, kv = jax.random.split(k_init)
    p0, v0, a0 = dynamics.circle_reference(jnp.zeros((), dtype), tr.radius, tr.period, phases)
    x0 = jnp.concatenate([p0, v0], axis=-1)  # (2, 4)
    u0 = dynamics.tracking_control(x0, p0, v0, a0, tr.kp, tr.kv)
    vel_bias = n.vio_bias * jax.random.normal(kv, (2, 2), dtype)
    b0 = n.uwb_bias_sigma * jax.random.normal(kb, (), dtype)

    def step(carry, inp):
        x, u, uwb_state, b = carry
        k, kk = inp
        ka, kb_, ku, kvio = jax.random.split(kk, 4)
        w = n.accel_sigma * jax.random.normal(ka, (2, 2), dtype)
        x_new = dynamics.double_integrator_step(x, u, w, dt)
        p_prev = x[0, :2] - x[1, :2]
        p_now = x_new[0, :2] - x_new[1, :2]
        b, bias_path = sensors.ou_bias_path(kb_, b, R, dt_uwb, n)
        raw = sensors.uwb_raw_ranges(ku, p_prev, p_now, bias_path, n)
        uwb_state, d_k, uinfo = uwb_preprocessing.filter_period(uwb_state, raw, params.uwb, scenario.uwb_reset_after)
        delta_i = sensors.vio_displacement(kvio, x[:, :2], x_new[:, :2], vel_bias, dt, n)
        inputs = RelInputs(d=d_k, delta=delta_i[0] - delta_i[1], u_prev=u[0] - u[1])
        t = k * dt
        pr, vr, ar = dynamics.circle_reference(t, tr.radius, tr.period, phases)
        u_new = dynamics.tracking_control(x_new, pr, vr, ar, tr.kp, tr.kv)
        out = (p_now, x_new[0, 2:] - x_new[1, 2:], inputs, jnp.sqrt(jnp.sum(p_now ** 2)), uinfo)
        return (x_new, u_new, uwb_state, b), out

    ks = jnp.arange(1, scenario.n_steps + 1, dtype=dtype)
    keys = jax.random.split(k_steps, scenario.n_steps)
    carry0 = (x0, u0, uwb_preprocessing.init(dtype), b0)
    _, (p_ij, v_ij, inputs, d_true, uinfo) = jax.lax.scan(step, carry0, (ks, keys))
    return PairTrajectory(p_ij, v_ij, inputs, d_true, uinfo)
