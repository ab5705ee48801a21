"""The yaw controller (paper eq:yawcontrol): turn the camera towards the estimated target, the
error wrapped to (-pi, pi] (DESIGN pitfall 2).
"""

from __future__ import annotations

import jax.numpy as jnp

from circumnav_jax.control.params import ControlParams
from circumnav_jax.numerics.angles import wrap_angle

__all__ = ["bearing_phase", "yaw_control"]


def bearing_phase(p_i0):
    """theta_i = atan2 of p_i0 = p_i - p_0: the agent's angle about the target (initial phase).

    Args:
      p_i0: (..., 2) relative position p_i - p_0 (m).
    Returns:
      (...,) theta_i in (-pi, pi] (rad), the phase of eq:desired_pos_i0.
    """
    return jnp.arctan2(p_i0[..., 1], p_i0[..., 0])


def yaw_control(psi, p_i0, params: ControlParams):
    """eq:yawcontrol: u_psi = -K_psi wrap(psi - psihat), psihat = atan2(-p_y, -p_x); returns (u_psi, psihat).
    p_i0: an array (..., 2) or a pair (x, y).

    Args:
      psi: yaw psi_i,k of shape A (rad, counter-clockwise from x).
      p_i0: estimated target-relative position phat_i0 = p_i - p_0 (m): an array A + (2,)
        or a pair (x, y) of leaves of shape A (the flat DKF state's first two leaves).
      params: :class:`ControlParams`; reads k_psi (K_psi, per step).
    Returns:
      (u_psi: A, the yaw increment psi_i,k+1 - psi_i,k (rad); psihat: A, the bearing to
      the target (rad, (-pi, pi])), broadcast between psi and p_i0.
    """
    px, py = (p_i0[0], p_i0[1]) if isinstance(p_i0, tuple) else (p_i0[..., 0], p_i0[..., 1])
    psihat = jnp.arctan2(-py, -px)
    return -params.k_psi * wrap_angle(psi - psihat), psihat
