"""The coupled phase oscillator (paper eq:oscillator), per agent, pure.

* :func:`oscillator_gains` -- the gain vector G for the number of live agents: G_l = g for
  1 <= l <= floor(N/2), 0 above, which makes the evenly spaced (splay) state the stable one
  (Sepulchre, Paley, Leonard 2007; DESIGN pitfall 1). It is recomputed whenever N changes.
* :func:`oscillator_step` -- eq:oscillator,
  theta_i <- theta_i + Delta_theta + dt sum_j sum_l G_l / (l N) sin(l (theta_i - theta_j)),
  over the live agents j (the self term is zero).

All inputs are what agent i has: its own phase and its neighbours' broadcast phases.
"""

from __future__ import annotations

import jax.numpy as jnp

from circumnav_jax.control.params import ControlParams
from circumnav_jax.numerics import vecmath
from circumnav_jax.numerics.angles import wrap_angle

# From this many neighbour slots (M = N - 1) the phases' sine and cosine are computed once and
# stored (vecmath.sincos(store=True)) in the oscillator and the formation controller, rather
# than recomputed inside every kernel that reads them, as XLA's CPU fusion does. Measured
# (docs/design.md, "Speed on CPU"; closed loop, one core, both variants in one process):
# N = 3 0.91-0.94x, N = 4 0.94x, N = 5 1.14x, N = 6 1.27x. The values are unchanged but for
# FMA contraction at the new kernel boundaries (bit for bit in the benchmark's loop).
STORE_SINCOS_FROM = 4

__all__ = ["oscillator_gains", "oscillator_step"]


def oscillator_gains(n_live, n_max: int, g):
    """G (n_max,): g for harmonics 1 <= l <= floor(n_live / 2), else 0 (n_live may be traced).

    Args:
      n_live: () int, live agents N including i (a traced value is fine; an array
        broadcasts against the trailing axis (n_max,) by NumPy rules).
      n_max: the number of harmonics l = 1..n_max, a Python int (static).
      g: () coupling gain (rad/s), :attr:`ControlParams.g`.
    Returns:
      (n_max,) the gains G_l of eq:oscillator (rad/s; g or 0).
    """
    return _gain(jnp.arange(1, n_max + 1), n_live, g)


def _gain(l, n_live, g):
    """G_l: g for harmonic l <= floor(n_live / 2), else 0 (broadcasting).

    Args:
      l: harmonic index (int, or an int array); n_live: live agents (int, any shape);
      g: gain (rad/s); all three broadcast together.
    Returns:
      G_l of the broadcast shape (rad/s).
    """
    return jnp.where(l <= n_live // 2, g, 0.0)


def oscillator_step(theta_i, theta_j, alive_j, n_live, params: ControlParams, dt: float):
    """eq:oscillator for agent i.

    Harmonics l = 1..M+1 (N = M + 1 slots), G_l from :func:`_gain` for the current ``n_live``.

    Any trailing batch shape A works (A = () for one agent): theta_i, n_live of shape A,
    theta_j, alive_j (M,) + A.

    Args:
      theta_i: A, own phase theta_i,k (rad).
      theta_j: (M,) + A, neighbours' phases (as received or predicted; rad, any branch).
      alive_j: (M,) + A bool, neighbour counted as live (a dead slot adds nothing).
      n_live: A int >= 1, live agents including i (the N of eq:oscillator; the coupling is
        divided by l N).
      params: :class:`ControlParams`; reads g (rad/s) and period (s).
      dt: filter period Delta t (s); Delta_theta = 2 pi dt / period.
    Returns:
      theta_i,k+1: A, wrapped to (-pi, pi] (rad).
    """
    n_max = theta_j.shape[0] + 1
    # sin(l d), d = theta_i - theta_j, from the phases' sin and cos (those of the desired
    # states) by the angle-difference formula and sin((l+1) d) = 2 cos d sin(l d) - sin((l-1) d)
    store = theta_j.shape[0] >= STORE_SINCOS_FROM
    si, ci = vecmath.sincos(theta_i, store)
    sj, cj = vecmath.sincos(theta_j, store)
    sin_d, cos_d = si * cj - ci * sj, ci * cj + si * sj  # (M,) + A
    coupling = 0.0
    sin_prev, sin_l = jnp.zeros_like(sin_d), sin_d
    for l in range(1, n_max + 1):
        G_l = _gain(l, n_live, params.g)
        coupling = coupling + G_l / (l * n_live) * jnp.sum(jnp.where(alive_j, sin_l, 0.0), axis=0)
        sin_prev, sin_l = sin_l, 2.0 * cos_d * sin_l - sin_prev
    dtheta = 2.0 * jnp.pi * dt / params.period
    return wrap_angle(theta_i + dtheta + dt * coupling)
