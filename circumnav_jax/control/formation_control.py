"""Formation and yaw control (paper Sec. V "Circumnavigation Control"), per agent, pure.

* :func:`oscillator_gains` -- the gain vector G for the number of live agents: G_l = g for
  1 <= l <= floor(N/2), 0 above, which makes the evenly spaced (splay) state the stable one
  (Sepulchre, Paley, Leonard 2007; DESIGN pitfall 1). It is recomputed whenever N changes.
* :func:`oscillator_step` -- eq:oscillator,
  theta_i <- theta_i + Delta_theta + dt sum_j sum_l G_l / (l N) sin(l (theta_i - theta_j)),
  over the live agents j (the self term is zero).
* :func:`desired_states` -- eq:desired_pos_i0 and eq:desired_pos_ij; v*_i0 uses p*_i0
  (DESIGN pitfall 7).
* :func:`formation_control` -- eq:formationtrackingcontrol with the saturation
  s(U, u) = min(U, ||u||) / ||u|| u, the PD term u1 over neighbours and the target, the
  radius term u2 and the feed-forward (R_Delta_theta - I) v*_i0 / dt.
* :func:`yaw_control` -- eq:yawcontrol with the error wrapped to (-pi, pi] (DESIGN pitfall 2).

All inputs are what agent i has: its own estimates and its neighbours' broadcast phases.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from circumnav_jax.numerics import vecmath
from circumnav_jax.numerics.angles import wrap_angle

__all__ = ["ControlParams", "default_control_params", "oscillator_gains", "oscillator_step",
           "desired_states", "desired_xy", "saturate", "saturate_xy", "formation_control", "formation_control_xy", "yaw_control", "bearing_phase"]


class ControlParams(NamedTuple):
    """Gains of the formation and yaw controllers (arrays: sweepable and differentiable).

    rho: circle radius (m); period: seconds a revolution (Delta_theta = 2 pi dt / period);
    g: oscillator coupling G_l for l <= floor(N/2); kp, kv: PD gains of u1; k_rho: radius
    gain of u2; u1_max, u2_max: saturation bounds U1, U2 (m/s^2); k_psi: yaw gain (per step).

    Defaults (the paper gives none): rho 3 m and 30 s a revolution (DESIGN.md, outdoors);
    kp = kv = 1.5 and g = 3 chosen from eight (kp, kv, g) settings in the circumnavigation
    scenario (24 trials, seed 5; N = 3 with a failure, N = 5 and 8 without) as the one with the
    smallest spacing error at N = 8 (8.0 deg, against 10.5 deg for kp 0.6, kv 1.2, g 1);
    k_rho 0.3, U1 2, U2 1 m/s^2, k_psi 0.5 per step. The tuning issue may improve them.
    """

    rho: float | np.ndarray = 3.0
    period: float | np.ndarray = 30.0
    g: float | np.ndarray = 3.0
    kp: float | np.ndarray = 1.5
    kv: float | np.ndarray = 1.5
    k_rho: float | np.ndarray = 0.3
    u1_max: float | np.ndarray = 2.0
    u2_max: float | np.ndarray = 1.0
    k_psi: float | np.ndarray = 0.5


def default_control_params(dtype=np.float64) -> ControlParams:
    import jax

    return jax.tree_util.tree_map(lambda v: np.asarray(v, dtype=dtype), ControlParams())


def oscillator_gains(n_live, n_max: int, g):
    """G (n_max,): g for harmonics 1 <= l <= floor(n_live / 2), else 0 (n_live may be traced)."""
    return _gain(jnp.arange(1, n_max + 1), n_live, g)


def _gain(l, n_live, g):
    """G_l: g for harmonic l <= floor(n_live / 2), else 0 (broadcasting)."""
    return jnp.where(l <= n_live // 2, g, 0.0)


def oscillator_step(theta_i, theta_j, alive_j, n_live, params: ControlParams, dt: float):
    """eq:oscillator for agent i.

    Args:
      theta_i: own phase; theta_j: (M,) neighbours' phases (as received or predicted);
      alive_j: (M,) bool, neighbour counted as live; n_live: live agents including i.
      Any trailing batch shape A works: theta_i, n_live of shape A, theta_j, alive_j (M,) + A.
    """
    n_max = theta_j.shape[0] + 1
    # sin(l d), d = theta_i - theta_j, from the phases' sin and cos (those of the desired
    # states) by the angle-difference formula and sin((l+1) d) = 2 cos d sin(l d) - sin((l-1) d)
    si, ci = vecmath.sincos(theta_i)
    sj, cj = vecmath.sincos(theta_j)
    sin_d, cos_d = si * cj - ci * sj, ci * cj + si * sj  # (M,) + A
    coupling = 0.0
    sin_prev, sin_l = jnp.zeros_like(sin_d), sin_d
    for l in range(1, n_max + 1):
        G_l = _gain(l, n_live, params.g)
        coupling = coupling + G_l / (l * n_live) * jnp.sum(jnp.where(alive_j, sin_l, 0.0), axis=0)
        sin_prev, sin_l = sin_l, 2.0 * cos_d * sin_l - sin_prev
    dtheta = 2.0 * jnp.pi * dt / params.period
    return wrap_angle(theta_i + dtheta + dt * coupling)


def desired_xy(theta, params: ControlParams, dt: float):
    """(p*_x, p*_y, v*_x, v*_y) for phases theta of any shape (eq:desired_pos_i0; v*_i0 =
    (R_Delta_theta - I) p*_i0 / dt, DESIGN pitfall 7)."""
    s_th, c_th = vecmath.sincos(theta)
    px, py = params.rho * c_th, params.rho * s_th
    dtheta = 2.0 * jnp.pi * dt / params.period
    c, s = jnp.cos(dtheta) - 1.0, jnp.sin(dtheta)
    return px, py, (c * px - s * py) / dt, (s * px + c * py) / dt


def desired_states(theta, params: ControlParams, dt: float):
    """p*_i0, v*_i0 (..., 2) for phases theta (...,) (eq:desired_pos_i0, with p*_i0 in v*: pitfall 7)."""
    px, py, vx, vy = desired_xy(theta, params, dt)
    return jnp.stack([px, py], -1), jnp.stack([vx, vy], -1)


def saturate_xy(U, ux, uy, sharpness=None):
    """s(U, u) on the components of u (any shape), with s(U, 0) = 0 (safe gradient at 0).

    ``sharpness`` p (None: the exact clip, which is what flies): the smooth surrogate used for
    gradient-based tuning, s_p(U, u) = (1 + (||u|| / U)^p)^(-1/p) u, a smooth norm clip that is
    infinitely differentiable for p >= 2 and tends to s(U, u) as p -> inf; its largest
    deviation is at ||u|| = U, a factor 2^(-1/p) (p = 20: 3.4 %).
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
    """s(U, u) = min(U, ||u||) / ||u|| u for u (..., 2), with s(U, 0) = 0."""
    return jnp.stack(saturate_xy(U, u[..., 0], u[..., 1]), -1)


def formation_control_xy(theta_i, theta_j, alive_j, p_i0, v_i0, p_ij, v_ij, params: ControlParams, dt: float,
                         sharpness=None):
    """eq:formationtrackingcontrol for agent i on components (the implementation).

    Args:
      theta_i (A), theta_j and alive_j ((M,) + A): own and neighbours' phases, neighbours
        counted as live.
      p_i0, v_i0: pairs (x, y) of shape A, the DKF's estimate of the relative state to the target.
      p_ij, v_ij: pairs of shape (M,) + A, the relative filters' estimates to each neighbour.
      sharpness: None (the exact saturation) or the smooth surrogate's p (:func:`saturate_xy`).
    Returns:
      pairs (u, u1 before saturation, u2 before saturation).
    """
    psx, psy, vsx, vsy = desired_xy(theta_i, params, dt)
    pjx, pjy, vjx, vjy = desired_xy(theta_j, params, dt)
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

    Args:
      theta_i, theta_j (M,), alive_j (M,): own and neighbours' phases, neighbours counted as live.
      p_i0, v_i0: the DKF's estimate of the relative state to the target (2,), (2,).
      p_ij, v_ij: (M, 2) the relative filters' estimates to each neighbour.
    Returns:
      (u (2,), u1 (2,) before saturation, u2 (2,) before saturation).
    """
    u, u1, u2 = formation_control_xy(theta_i, theta_j, alive_j, (p_i0[..., 0], p_i0[..., 1]),
                                     (v_i0[..., 0], v_i0[..., 1]), (p_ij[..., 0], p_ij[..., 1]),
                                     (v_ij[..., 0], v_ij[..., 1]), params, dt)
    return jnp.stack(u, -1), jnp.stack(u1, -1), jnp.stack(u2, -1)


def bearing_phase(p_i0):
    """theta_i = atan2 of p_i0 = p_i - p_0: the agent's angle about the target (initial phase)."""
    return jnp.arctan2(p_i0[..., 1], p_i0[..., 0])


def yaw_control(psi, p_i0, params: ControlParams):
    """eq:yawcontrol: u_psi = -K_psi wrap(psi - psihat), psihat = atan2(-p_y, -p_x); returns (u_psi, psihat).
    p_i0: an array (..., 2) or a pair (x, y)."""
    px, py = (p_i0[0], p_i0[1]) if isinstance(p_i0, tuple) else (p_i0[..., 0], p_i0[..., 1])
    psihat = jnp.arctan2(-py, -px)
    return -params.k_psi * wrap_angle(psi - psihat), psihat
