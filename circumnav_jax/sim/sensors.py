"""Simulated onboard sensors: raw UWB ranges (200 Hz) and VIO displacements (eq:vio).

UWB: the true range at each raw sample time plus Gaussian noise, NLOS-like positive
outliers (probability ``uwb_outlier_prob``, +U(low, high) m) and an optional
time-correlated error (Ornstein-Uhlenbeck, per link). Within a filter period the
positions move linearly, which is exact for the discrete double integrator
(p_k = p_{k-1} + dt v_{k-1}).

VIO: delta_i,k = p_i,k - p_i,k-1 + mu_i,k (eq:vio), mu white with ``vio_sigma`` per axis,
plus an optional constant velocity bias (drift) per agent and trial.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from circumnav_jax.sim.scenario import NoiseParams

__all__ = ["uwb_raw_series", "ou_bias_series", "vio_displacement_series", "standard_normals"]


def uwb_raw_series(p_rel, gauss, outlier, bias):
    """Raw ranges for every filter period: samples n = 1..R at t_{k-1} + n dt / R.

    Args:
      p_rel: true relative position p_ij at t_0..t_T, shape (T + 1, 2).
      gauss, outlier, bias: additive errors of shape (T, R): Gaussian noise, the positive
        NLOS-like outlier (0 where none) and the correlated error.
    Returns:
      (raw (T, R), true range at the sample times (T, R)); sample R of period k is at t_k.
    """
    R = gauss.shape[-1]
    frac = jnp.arange(1, R + 1, dtype=p_rel.dtype) / R
    p = p_rel[:-1, None, :] + frac[None, :, None] * (p_rel[1:] - p_rel[:-1])[:, None, :]
    true = jnp.sqrt(jnp.sum(p * p, axis=-1))
    return true + gauss + outlier + bias, true


def ou_bias_series(b0, eps, dt_uwb, noise: NoiseParams):
    """The correlated range error at every raw sample, for eps of shape (T, R).

    b_m = phi b_{m-1} + c_m with phi = exp(-dt_uwb / tau), c_m = sqrt(1 - phi^2) sigma_b eps_m
    (stationary std sigma_b). Within a filter period k the samples are
    b_{k,n} = phi^n b_{k,0} + sum_{m<=n} phi^(n-m) c_{k,m}: one (R, R) lower-triangular
    product for all periods, then a scalar recursion over periods for b_{k,0} = b_{k-1,R}.
    Returns (T, R).
    """
    R = eps.shape[-1]
    phi = jnp.exp(-dt_uwb / noise.uwb_bias_tau)
    c = jnp.sqrt(1.0 - phi * phi) * noise.uwb_bias_sigma * eps
    n = jnp.arange(R)
    expo = n[:, None] - n[None, :]
    L = jnp.where(expo >= 0, phi ** jnp.maximum(expo, 0), 0.0)  # L[n, m] = phi^(n - m), m <= n
    within = c @ L.T  # (T, R)
    powers = phi ** (n + 1.0)  # phi^n for n = 1..R

    def carry_over(b_prev, w_last):
        b = powers[-1] * b_prev + w_last
        return b, b_prev

    _, b_start = jax.lax.scan(carry_over, b0, within[:, -1])
    return powers[None, :] * b_start[:, None] + within


def vio_displacement_series(p_all, vel_bias, mu, dt):
    """delta_i,k = p_i,k - p_i,k-1 + dt bias_i + mu_i,k for a position series (T + 1, N, 2)."""
    return p_all[1:] - p_all[:-1] + dt * vel_bias[None] + mu


def standard_normals(key, shapes: dict, dtype):
    """{name: standard normals of shapes[name]} from one draw of their total size, split in
    order (each random call costs compile time, so a trial draws once)."""
    import numpy as np

    sizes = [int(np.prod(v)) for v in shapes.values()]
    flat = jax.random.normal(key, (sum(sizes),), dtype)
    parts = jnp.split(flat, np.cumsum(sizes)[:-1])
    return {name: a.reshape(shp) for (name, shp), a in zip(shapes.items(), parts)}
