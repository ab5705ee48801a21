"""Gains of the formation and yaw controllers (:class:`ControlParams`: arrays, so sweepable and differentiable)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = ["ControlParams", "default_control_params"]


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

    Attributes (each () for one setting; a sweep or a batch may give arrays that broadcast
    with the agent shape A):
      rho: circle radius rho of eq:desired_pos_i0 (m).
      period: seconds a revolution (s); Delta_theta = 2 pi dt / period (eq:oscillator).
      g: oscillator coupling G_l for l <= floor(N/2) (rad/s; eq:oscillator).
      kp: K_p of u1 (1/s^2; eq:formationtrackingcontrol).
      kv: K_v of u1 (1/s).
      k_rho: K_rho of u2 (1/(m s^2)).
      u1_max: U1, the bound of s(U1, u1) (m/s^2).
      u2_max: U2, the bound of s(U2, u2) (m/s^2).
      k_psi: K_psi of eq:yawcontrol (per step, dimensionless: u_psi is a yaw increment).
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
    """The defaults of :class:`ControlParams` as () NumPy arrays of ``dtype``."""
    import jax

    return jax.tree_util.tree_map(lambda v: np.asarray(v, dtype=dtype), ControlParams())
