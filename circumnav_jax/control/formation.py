"""The formation controller (paper Sec. V "Circumnavigation Control"), per agent, pure.

* :func:`desired_states` -- eq:desired_pos_i0 and eq:desired_pos_ij; v*_i0 uses p*_i0
  (DESIGN pitfall 7).
* :func:`formation_control` -- eq:formationtrackingcontrol with the saturation
  s(U, u) = min(U, ||u||) / ||u|| u, the PD term u1 over neighbours and the target, the
  radius term u2 and the feed-forward (R_Delta_theta - I) v*_i0 / dt.

All inputs are what agent i has: its own estimates and its neighbours' broadcast phases.
"""

from __future__ import annotations

import jax.numpy as jnp

from circumnav_jax.control import oscillator
from circumnav_jax.control.params import ControlParams
from circumnav_jax.numerics import vecmath

__all__ = ["desired_xy", "desired_states", "saturate_xy", "saturate", "formation_control_xy", "formation_control"]


def desired_xy(theta, params: ControlParams, dt: float, store: bool = False):
    """(p*_x, p*_y, v*_x, v*_y) for phases theta of any shape (eq:desired_pos_i0; v*_i0 =
    (R_Delta_theta - I) p*_i0 / dt, DESIGN pitfall 7).

    Args:
      theta: phases theta_i of any shape S (rad).
      params: :class:`ControlParams`; reads rho (m) and period (s), broadcast with S.
      dt: filter period Delta t (s).
      store: compute sin and cos of theta once and store them (:func:`vecmath.sincos`).
    Returns:
      4 arrays of shape S: p*_x, p*_y (m), v*_x, v*_y (m/s).
    """
    s_th, c_th = vecmath.sincos(theta, store)
    px, py = params.rho * c_th, params.rho * s_th
    dtheta = 2.0 * jnp.pi * dt / params.period
    c, s = jnp.cos(dtheta) - 1.0, jnp.sin(dtheta)
    return px, py, (c * px - s * py) / dt, (s * px + c * py) / dt


def desired_states(theta, params: ControlParams, dt: float):
    """p*_i0, v*_i0 (..., 2) for phases theta (...,) (eq:desired_pos_i0, with p*_i0 in v*: pitfall 7).

    Args:
      theta: (...,) phases (rad).
      params: :class:`ControlParams` (rho, period).
      dt: filter period (s).
    Returns:
      (p*_i0 (..., 2) (m), v*_i0 (..., 2) (m/s)).
    """
    px, py, vx, vy = desired_xy(theta, params, dt)
    return jnp.stack([px, py], -1), jnp.stack([vx, vy], -1)


def saturate_xy(U, ux, uy, sharpness=None):
    """s(U, u) on the components of u (any shape), with s(U, 0) = 0 (safe gradient at 0).

    ``sharpness`` p (None: the exact clip, which is what flies): the smooth surrogate used for
    gradient-based tuning, s_p(U, u) = (1 + (||u|| / U)^p)^(-1/p) u, a smooth norm clip that is
    infinitely differentiable for p >= 2 and tends to s(U, u) as p -> inf; its largest
    deviation is at ||u|| = U, a factor 2^(-1/p) (p = 20: 3.4 %).

    Args:
      U: bound U > 0 (m/s^2), a scalar or broadcast with ux, uy.
      ux, uy: the components of u, any (common, broadcast) shape S (m/s^2).
      sharpness: None, or the surrogate's p > 0 (a scalar; >= 2 for a smooth result).
    Returns:
      (s_x, s_y) of the broadcast shape S (m/s^2).
    """
    n2 = ux * ux + uy * uy
    pos = n2 > 0
    if sharpness is None:
        n = jnp.sqrt(jnp.where(pos, n2, 1.0))
        f = jnp.where(pos, jnp.minimum(U, n) / n, 0.0)
    else:  # exp(-softplus(p/2 log(n^2/U^2)) / p), in logs: no overflow for large ||u|| / U
        z = 0.5 * sharpness * jnp.log(jnp.where(pos, n2, 1.0) / (U * U))
        f = jnp.where(pos, jnp.exp(-jnp.logaddexp(0.0, z) / sharpness), 1.0)
    return f * ux, f * uy


def saturate(U, u):
    """s(U, u) = min(U, ||u||) / ||u|| u for u (..., 2), with s(U, 0) = 0.

    Args:
      U: bound U > 0 (m/s^2), a scalar or broadcast with u[..., 0].
      u: (..., 2) vectors (m/s^2).
    Returns:
      (..., 2) the saturated vectors (exact clip, eq:formationtrackingcontrol's s).
    """
    return jnp.stack(saturate_xy(U, u[..., 0], u[..., 1]), -1)


def formation_control_xy(theta_i, theta_j, alive_j, p_i0, v_i0, p_ij, v_ij, params: ControlParams, dt: float,
                         sharpness=None):
    """eq:formationtrackingcontrol for agent i on components (the implementation).

    Shapes follow :mod:`circumnav_jax.agent.messages`: A is () for one agent, (N,) + S in
    the simulator; sums over neighbours are over axis 0.

    Args:
      theta_i: A, own phase (rad).
      theta_j: (M,) + A, neighbours' phases (rad); with ``alive_j`` ((M,) + A bool):
        neighbours counted as live (a dead neighbour adds nothing to u1).
      alive_j: (M,) + A bool, see ``theta_j``.
      p_i0, v_i0: pairs (x, y) of shape A, the DKF's estimate of the relative state to the
        target (m, m/s).
      p_ij, v_ij: pairs of shape (M,) + A, the relative filters' estimates to each neighbour
        (m, m/s).
      sharpness: None (the exact saturation) or the smooth surrogate's p (:func:`saturate_xy`).
      params: :class:`ControlParams`; reads rho (m), period (s), kp (1/s^2), kv (1/s),
        k_rho (1/(m s^2)), u1_max, u2_max (U1, U2, m/s^2).
      dt: filter period Delta t (s), for v* (eq:desired_pos_i0) and the feed-forward.
    Returns:
      pairs (u, u1 before saturation, u2 before saturation).
      Each a pair (x, y) of shape A (m/s^2): u = s(U1, u1) + s(U2, u2) + (R_Delta_theta - I) v*_i0 / dt.
    """
    store = theta_j.shape[0] >= oscillator.STORE_SINCOS_FROM
    psx, psy, vsx, vsy = desired_xy(theta_i, params, dt, store)
    pjx, pjy, vjx, vjy = desired_xy(theta_j, params, dt, store)
    w = alive_j.astype(jnp.result_type(p_i0[0]))
    e_px = (p_i0[0] - psx) + jnp.sum(w * (p_ij[0] - (psx - pjx)), 0)
    e_py = (p_i0[1] - psy) + jnp.sum(w * (p_ij[1] - (psy - pjy)), 0)
    e_vx = (v_i0[0] - vsx) + jnp.sum(w * (v_ij[0] - (vsx - vjx)), 0)
    e_vy = (v_i0[1] - vsy) + jnp.sum(w * (v_ij[1] - (vsy - vjy)), 0)
    u1 = (-params.kp * e_px - params.kv * e_vx, -params.kp * e_py - params.kv * e_vy)
    r = jnp.sqrt(p_i0[0] * p_i0[0] + p_i0[1] * p_i0[1])
    u2 = (-params.k_rho * (r - params.rho) * p_i0[0], -params.k_rho * (r - params.rho) * p_i0[1])
    dtheta = 2.0 * jnp.pi * dt / params.period
    c, s = jnp.cos(dtheta) - 1.0, jnp.sin(dtheta)
    ffx, ffy = (c * vsx - s * vsy) / dt, (s * vsx + c * vsy) / dt
    s1, s2 = saturate_xy(params.u1_max, *u1, sharpness), saturate_xy(params.u2_max, *u2, sharpness)
    return (s1[0] + s2[0] + ffx, s1[1] + s2[1] + ffy), u1, u2


def formation_control(theta_i, theta_j, alive_j, p_i0, v_i0, p_ij, v_ij, params: ControlParams, dt: float):
    """eq:formationtrackingcontrol for agent i, on arrays.

    Trailing batch axes A work as in :func:`formation_control_xy` (theta_i A, theta_j and
    alive_j (M,) + A, p_i0 and v_i0 A + (2,), p_ij and v_ij (M,) + A + (2,)); below, A = ().

    Args:
      theta_i: () own phase (rad).
      theta_j, alive_j: (M,) neighbours' phases (rad) and (M,) bool, neighbours counted as live.
      p_i0, v_i0: the DKF's estimate of the relative state to the target (2,), (2,) (m, m/s).
      p_ij, v_ij: (M, 2) the relative filters' estimates to each neighbour (m, m/s).
      params: :class:`ControlParams` (see :func:`formation_control_xy`).
      dt: filter period (s).
    Returns:
      (u (2,), u1 (2,) before saturation, u2 (2,) before saturation).
      All in m/s^2; exact saturation (no ``sharpness``).
    """
    u, u1, u2 = formation_control_xy(theta_i, theta_j, alive_j, (p_i0[..., 0], p_i0[..., 1]),
                                     (v_i0[..., 0], v_i0[..., 1]), (p_ij[..., 0], p_ij[..., 1]),
                                     (v_ij[..., 0], v_ij[..., 1]), params, dt)
    return jnp.stack(u, -1), jnp.stack(u1, -1), jnp.stack(u2, -1)
