"""Centralized oracle KF for the target (issue-3 baseline: the lower bound).

It knows every quadrotor's true global position p_i and fuses every visible stereo
measurement: each q_i0 = p_i - p_0 + mu_i gives p_0 = p_i - q_i0 - mu_i, a direct
measurement z_i = C x_0 + noise of the target state x_0 = [p_0, v_0] with covariance
Sigma^i_i0,q. The target follows the double integrator eq:dynamic_target with process
noise Q_0 (diagonal ``q``). Agent i's estimate of x_i0 is then x_i - xhat_0 with the true x_i.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from circumnav_jax.numerics.smallmat import inv2_array, inv4_array

__all__ = ["CentralState", "CentralInfo", "init", "step", "relative_estimate"]


class CentralState(NamedTuple):
    """x: target state estimate [p_0, v_0] (4,); P (4, 4).

    Attributes:
      x: (4,) target state estimate xhat_0 = [p_0, v_0] in the global frame (m, m/s).
      P: (4, 4) its covariance.
    """

    x: jnp.ndarray
    P: jnp.ndarray


class CentralInfo(NamedTuple):
    """n_used: visible measurements fused; updated: at least one.

    Attributes:
      n_used: () int32, visible measurements fused this step.
      updated: () bool, at least one.
    """

    n_used: jnp.ndarray
    updated: jnp.ndarray


def init(x0, P0) -> CentralState:
    """The oracle's initial state.

    Args:
      x0: (4,) initial target state [p_0, v_0] (m, m/s).
      P0: (4, 4) its covariance.
    Returns:
      :class:`CentralState` (x0, P0) as JAX arrays.
    """
    return CentralState(jnp.asarray(x0), jnp.asarray(P0))


def step(state: CentralState, q_all, R_all, p_true, q_diag, dt: float):
    """Predict (eq:dynamic_target, no input) and fuse every finite q_i0 (N, 2) in information form.

    Args:
      state: :class:`CentralState` of step k-1 (x (4,), P (4, 4)).
      q_all: (N, 2) stereo measurements, NaN when not visible (m).
      R_all: (N, 2, 2) their covariances (m^2).
      p_true: (N, 2) true quadrotor positions (the oracle's privilege) (m).
      q_diag: (4,) diagonal of Q_0 (m^2, m^2, m^2/s^2, m^2/s^2 per step).
      dt: filter period (s) of the double integrator A = [[I, dt I], [0, I]].
    Returns:
      (:class:`CentralState` of step k, x (4,), P (4, 4); :class:`CentralInfo` n_used (), updated ()).
    """
    dtype = state.x.dtype
    I, Z = jnp.eye(2, dtype=dtype), jnp.zeros((2, 2), dtype)
    A = jnp.block([[I, dt * I], [Z, I]])
    C = jnp.concatenate([I, Z], axis=1)
    xb = A @ state.x
    Pm = A @ state.P @ A.T + jnp.diag(jnp.asarray(q_diag, dtype))
    seen = jnp.all(jnp.isfinite(q_all), -1)
    w = seen.astype(dtype)
    z = jnp.where(seen[:, None], p_true - q_all, 0.0)
    Rinv = inv2_array(jnp.where(seen[:, None, None], R_all, I)) * w[:, None, None]
    P = inv4_array(inv4_array(Pm) + C.T @ jnp.sum(Rinv, 0) @ C)
    P = 0.5 * (P + P.T)
    innov_info = jnp.einsum("nab,nb->a", Rinv, z - (C @ xb)[None, :])
    x = xb + P @ C.T @ innov_info
    return CentralState(x, P), CentralInfo(n_used=jnp.sum(seen).astype(jnp.int32), updated=jnp.any(seen))


def relative_estimate(state: CentralState, x_true_i):
    """Agent i's x_i0 = x_i - x_0 from the oracle's target estimate and the true x_i (4,).

    Args:
      state: :class:`CentralState` (x (4,)).
      x_true_i: (4,) true [p_i, v_i] (m, m/s); (N, 4) for every agent at once (broadcast).
    Returns:
      x_i0 of the shape of ``x_true_i`` (m, m/s).
    """
    return x_true_i - state.x
