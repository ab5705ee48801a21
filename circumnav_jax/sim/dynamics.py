"""Truth dynamics: discrete double integrators (eq:dynamic_target, eq:dynamic_uav).

x = [p, v] in the plane, A = [[I, dt I], [0, I]], B = [0; dt I]:
  p_{k+1} = p_k + dt v_k,  v_{k+1} = v_k + dt (u_k + w_k),
with w_k the white acceleration disturbance (wind, tracking error) of DESIGN.md.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["double_integrator_step", "circle_reference", "tracking_control"]




def double_integrator_step(x, u, w, dt):
    """x_{k+1} = A x_k + B (u_k + w_k) for x of shape (..., 4)."""
    p, v = x[..., :2], x[..., 2:]
    return jnp.concatenate([p + dt * v, v + dt * (u + w)], axis=-1)


def circle_reference(t, radius, period, phase, center=(0.0, 0.0)):
    """Position, velocity and acceleration on a circle flown counter-clockwise.

    theta(t) = phase + 2 pi t / period; p = c + radius [cos, sin].
    """
    w = 2.0 * jnp.pi / period
    th = phase + w * t
    c, s = jnp.cos(th), jnp.sin(th)
    p = jnp.stack([center[0] + radius * c, center[1] + radius * s], axis=-1)
    v = jnp.stack([-radius * w * s, radius * w * c], axis=-1)
    a = jnp.stack([-radius * w * w * c, -radius * w * w * s], axis=-1)
    return p, v, a


def tracking_control(x, p_ref, v_ref, a_ref, kp, kv):
    """Feed-forward plus PD tracking: u = a_ref + kp (p_ref - p) + kv (v_ref - v)."""
    return a_ref + kp * (p_ref - x[..., :2]) + kv * (v_ref - x[..., 2:])
