"""Initialisation of the relative filters from the first ranges: a grid posterior, and when to start.

With x_hat_0 = 0 (the paper's start) a filter spends its first seconds pulled toward a
wrong point: while the relative motion since the first range spans less than the range
noise in one direction, the position is not observable (a ring after one range, two mirror
images across the line of motion after a straight stretch). Instead, until the geometry
suffices, the best estimate is the posterior over the ranges so far:

* theta = p_ij at the pair's first range; the k-th range of the pair constrains it through
  d_k = ||theta + s_k + l_k|| + e_k, s_k the relative VIO displacement since the first range,
  l_k the lever arm;
* e_k: Student-t (``nu`` degrees of freedom, robust to the long-tailed UWB errors) with
  scale^2 = range_var + drift_var n_k (n_k periods since the first range: the VIO drift
  accumulated since theta's epoch);
* ranges closer in time than the range errors' decorrelation time are not independent
  (multipath changes slowly; at 10 Hz the naive product of likelihoods collapses onto a wrong
  image): each range's log-likelihood is weighted by min(1, (n_k - n_{k-1}) / ``decorrelation``)
  (periods), so a burst of ranges counts as about one range per decorrelation time;
* the posterior is evaluated on a ``cells`` x ``cells`` grid centred on -l_0 with half-width
  d_0 + ``margin`` (it holds the first range's ring); its mean and covariance (plus the
  cell's own spread, h^2 / 12 per axis) summarise it.

Start criterion (documented choice): at the first range where at least ``min_ranges`` ranges
have been taken and the posterior's standard deviation along its major axis,
sqrt(lambda_max(C)), is below ``start_std``. A bimodal posterior (the mirror ambiguity) has a
large major axis, so the filter starts only once one image remains. The filter is then
started at the posterior mean moved to that range's time, with covariance C
(:attr:`~circumnav_jax.estimation.vio_clock_kf.EventFilter.start`); before, the posterior
mean moved on by the VIO is the pair's estimate.

Pure functions of the ranges and the VIO: the same posterior serves every filter.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["InitParams", "GridPosterior", "grid_posterior", "start_inputs", "run_started"]


class InitParams(NamedTuple):
    """Grid posterior and start criterion (module docstring).

    Attributes:
      range_var: () range error scale^2 (m^2).
      drift_var: () VIO drift variance per period, per axis, of the relative displacement (m^2).
      nu: () Student-t degrees of freedom of the range error.
      margin: () grid half-width beyond the first range (m).
      start_std: () start when sqrt(lambda_max(C)) is below this (m).
      min_ranges: () at least this many ranges before a start.
      decorrelation: () periods over which range errors count as one (weights above).
      cells: grid cells per axis (static: a Python int).
    """

    range_var: float | np.ndarray = 0.02
    drift_var: float | np.ndarray = 2e-4
    nu: float | np.ndarray = 4.0
    margin: float | np.ndarray = 1.0
    start_std: float | np.ndarray = 0.3
    min_ranges: float | np.ndarray = 3.0
    decorrelation: float | np.ndarray = 10.0
    cells: int = 101


class GridPosterior(NamedTuple):
    """Per range event k (a pair's K events): mean (K, 2) of theta (m), cov (K, 2, 2) (m^2),
    major_std (K,) sqrt(lambda_max(cov)) (m), ready (K,) bool the start criterion holds,
    start (K,) bool the first event where it holds."""

    mean: jnp.ndarray
    cov: jnp.ndarray
    major_std: jnp.ndarray
    ready: jnp.ndarray
    start: jnp.ndarray


def grid_posterior(d, s, lever, n, valid, params: InitParams = InitParams()) -> GridPosterior:
    """The posterior over theta after each of one pair's range events (module docstring).

    Args:
      d: (K,) planar tag-to-tag ranges (m). s: (K, 2) relative VIO displacement since the
        first event (s[0] = 0; m). lever: (K, 2) lever arms (m). n: (K,) periods since the
        first event. valid: (K,) bool, the event exists (padding after the last).
    Returns:
      :class:`GridPosterior`.
    """
    dtype = jnp.result_type(d)
    G = int(params.cells)
    w = d[0] + params.margin
    u = jnp.linspace(-1.0, 1.0, G, dtype=dtype)
    gx, gy = jnp.meshgrid(u, u, indexing="ij")
    cx, cy = -lever[0, 0] + w * gx, -lever[0, 1] + w * gy  # theta grid (G, G)
    h = 2.0 * w / (G - 1)
    nu = jnp.asarray(params.nu, dtype)

    gap = jnp.concatenate([jnp.full((1,), jnp.inf, dtype), n[1:] - n[:-1]])
    weight = jnp.clip(gap / params.decorrelation, 0.0, 1.0)

    def body(ll, ev):
        dk, sk, lk, nk, vk, wk = ev
        ok = vk & jnp.isfinite(dk)
        rx, ry = cx + sk[0] + lk[0], cy + sk[1] + lk[1]
        r = jnp.where(ok, dk, 0.0) - jnp.sqrt(rx * rx + ry * ry)
        scale2 = params.range_var + params.drift_var * nk
        ll = ll + jnp.where(ok, -0.5 * wk * (nu + 1.0) * jnp.log1p(r * r / (nu * scale2)), 0.0)
        wts = jnp.exp(ll - jnp.max(ll))
        wts = wts / jnp.sum(wts)
        mx, my = jnp.sum(wts * cx), jnp.sum(wts * cy)
        cxx = jnp.sum(wts * (cx - mx) ** 2) + h * h / 12.0
        cyy = jnp.sum(wts * (cy - my) ** 2) + h * h / 12.0
        cxy = jnp.sum(wts * (cx - mx) * (cy - my))
        lam = 0.5 * (cxx + cyy) + jnp.sqrt(0.25 * (cxx - cyy) ** 2 + cxy * cxy)
        cov = jnp.stack([jnp.stack([cxx, cxy]), jnp.stack([cxy, cyy])])
        return ll, (jnp.stack([mx, my]), cov, jnp.sqrt(lam))

    ll0 = jnp.zeros((G, G), dtype)
    _, (mean, cov, major) = jax.lax.scan(body, ll0, (d, s, lever, n, valid, weight))
    count = jnp.cumsum(valid & jnp.isfinite(d))
    ready = valid & (count >= params.min_ranges) & (major < params.start_std)
    first = jnp.cumsum(ready) == 1
    return GridPosterior(mean, cov, major, ready, ready & first)


def start_inputs(post: GridPosterior, ev_step, s_ev, n_steps: int):
    """Per VIO step: (start (T,) bool, p0 (T, 2), P0 (T, 2, 2)) for :func:`run_started`, from
    the posterior of events at steps ``ev_step`` (K,) with displacements ``s_ev`` (K, 2)."""
    dtype = post.mean.dtype
    idx = jnp.where(post.start, ev_step, n_steps)  # padding / not-start events write out of range (dropped)
    start = jnp.zeros(n_steps, bool).at[idx].set(True, mode="drop")
    p0 = jnp.zeros((n_steps, 2), dtype).at[idx].set(post.mean + s_ev, mode="drop")
    P0 = jnp.zeros((n_steps, 2, 2), dtype).at[idx].set(post.cov, mode="drop")
    return start, p0, P0


def run_started(filt, params, inputs, start, p0, P0):
    """Scan ``filt`` over a pair's VIO samples; after the sample where ``start`` holds the
    filter is started at p0, P0 (:attr:`EventFilter.start`).

    Returns (x (T, 4), P (T, 4, 4), info with a leading T axis, started (T,) bool).
    """

    def body(carry, inp):
        state, started = carry
        x_in, st, p, Pp = inp
        state, info = filt.step(state, x_in, params)
        restarted = filt.start(state, p, Pp, params)
        state = jax.tree_util.tree_map(lambda a, b: jnp.where(st, a, b), restarted, state)
        started = started | st
        return (state, started), (state.x, state.P, info, started)

    carry0 = (filt.init(params), jnp.zeros((), bool))
    _, (x, P, info, started) = jax.lax.scan(body, carry0, (inputs, start, p0, P0))
    return x, P, info, started
