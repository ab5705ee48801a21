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
