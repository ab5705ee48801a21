"""One trial of the real-uwb study: every relative filter on the VIO clock over the real ranges.

A trial is one draw of the simulated VIO noise (the sample has no VIO: each drone's VIO
position is its motion capture plus a Brownian walk, std ``vio_sigma`` per period per
axis). Every pair's filters step once per sample of the global time base (the 10 Hz grid
and the range instants: dt varies) and take each real range when it arrives
(:mod:`~circumnav_jax.estimation.vio_clock_kf`), with the tags' lever arms in the
measurement model. They are started from the grid posterior over the first ranges
(:mod:`~circumnav_jax.estimation.range_initialisation`), or from x_hat_0 = 0 (the paper).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from circumnav_jax.estimation import range_initialisation as init_mod
from circumnav_jax.estimation.filter_registry import make_event_filter
from circumnav_jax.estimation.vio_clock_kf import STATUS_GATED, EventInputs
from circumnav_jax.experiment import metrics
from circumnav_jax.studies.real_uwb.data import PairArrays, planar_range
from circumnav_jax.studies.real_uwb.setup import Variant

__all__ = ["PairRun", "pair_inputs", "pair_setup", "run_method", "vio_positions", "trial"]


def vio_positions(key, times, p_agents, vio_sigma, vio_bias, period: float):
    """Each drone's simulated VIO position (T, A, 2): motion capture + Brownian walk + bias drift."""
    dtype = times.dtype
    kw, kb = jax.random.split(key)
    n_t, n_a = p_agents.shape[0], p_agents.shape[1]
    scale = jnp.sqrt(jnp.diff(times) / period)[:, None, None]
    inc = vio_sigma * scale * jax.random.normal(kw, (n_t - 1, n_a, 2), dtype)
    walk = jnp.concatenate([jnp.zeros((1, n_a, 2), dtype), jnp.cumsum(inc, axis=0)])
    bias = vio_bias * jax.random.normal(kb, (n_a, 2), dtype)
    return p_agents + walk + bias[None] * (times - times[0])[:, None, None]


def pair_inputs(pa: PairArrays, d_rel, rho, lever, times, period: float) -> EventInputs:
    """The VIO-clock inputs (T,) of one pair: the range rho_k at its event's sample (NaN elsewhere),
    the relative VIO displacement of each sample, its dt, the lever arm at the range samples."""
    n_t = times.shape[0]
    dtype = times.dtype
    at = jnp.where(pa.ev_valid, pa.ev_tidx, n_t)  # padding writes out of range (dropped)
    d = jnp.full((n_t,), jnp.nan, dtype).at[at].set(rho, mode="drop")
    lv = jnp.zeros((n_t, 2), dtype).at[at].set(lever, mode="drop")
    delta = jnp.concatenate([jnp.zeros((1, 2), dtype), d_rel[1:] - d_rel[:-1]])
    dt = jnp.concatenate([jnp.full((1,), period, dtype), times[1:] - times[:-1]])
    return EventInputs(d=d, delta=delta, u_prev=jnp.zeros((n_t, 2), dtype), dt=dt, lever=lv)


def _masked_mean(x, mask):
    m = mask.astype(x.dtype)
    return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


class PairRun(NamedTuple):
    """One pair's filter inputs and initialisation (:func:`pair_setup`)."""

    inputs: EventInputs  # (T,)
    start: jnp.ndarray  # (T,) bool
    p0: jnp.ndarray  # (T, 2)
    P0: jnp.ndarray  # (T, 2, 2)
    post_est: jnp.ndarray  # (T, 2) the grid posterior's estimate
    start_s: jnp.ndarray  # () time of the start after the pair's first range (s; NaN never; 0 paper start)
    d_rel: jnp.ndarray  # (T, 2) relative VIO position


def pair_setup(pa: PairArrays, odo, eps_p, times, iparams, variant: Variant, period: float,
               k_init: int | None = None) -> PairRun:
    """The VIO-clock inputs and the grid-posterior start of one pair for one VIO draw ``odo`` (T, A, 2).

    ``k_init`` (static): the grid posterior runs over the first k_init events only (the most any
    pair has; the rest is padding), None: all."""
    n_t = times.shape[0]
    d_rel = odo[:, pa.i] - odo[:, pa.j]  # relative VIO position (T, 2)
    d_used = jnp.where(variant.gauss_ranges > 0.5, pa.ev_gt + variant.gauss_sigma * eps_p, pa.ev_d)
    rho = jnp.where(pa.ev_valid, planar_range(d_used, pa.ev_h), jnp.nan)
    lever = pa.ev_lever * variant.lever_on
    inputs = pair_inputs(pa, d_rel, rho, lever, times, period)
    tidx = pa.ev_tidx
    s_ev = d_rel[tidx] - d_rel[tidx[0]]
    n_ev = (times[tidx] - times[tidx[0]]) / period
    kk = slice(0, k_init)
    post = init_mod.grid_posterior(rho[kk], s_ev[kk], lever[kk], n_ev[kk], pa.ev_valid[kk], iparams)
    tidx, n_ev = tidx[kk], n_ev[kk]
    start, p0, P0 = init_mod.start_inputs(post, tidx, s_ev[kk], n_t)
    start = start & (variant.grid_start > 0.5)
    n_valid = jnp.sum(pa.ev_valid[kk])
    # the pair's last event at or before each sample (padded events repeat the last index)
    k_last = jnp.clip(jnp.searchsorted(tidx, jnp.arange(n_t), side="right") - 1, 0, n_valid - 1)
    post_est = post.mean[k_last] + (d_rel - d_rel[tidx[0]])
    start_s = jnp.where(jnp.any(post.start), jnp.sum(jnp.where(post.start, n_ev, 0.0)) * period, jnp.nan)
    start_s = jnp.where(variant.grid_start > 0.5, start_s, 0.0)
    return PairRun(inputs, start, p0, P0, post_est, start_s, d_rel)


def run_method(method: str, ep, run: PairRun, variant: Variant):
    """One filter over one pair: (estimate (T, 2), P (T, 4, 4), info (T,), uses_filter (T,) bool).
    Before its start the estimate is the grid posterior's (paper start: the filter's from x_hat_0 = 0)."""
    x, P, info, started = init_mod.run_started(make_event_filter(method), ep, run.inputs, run.start, run.p0, run.P0)
    use_filter = started | (variant.grid_start < 0.5)
    est = jnp.where(use_filter[:, None], x[:, :2], run.post_est)
    return est, P, info, use_filter


def trial(key, data: PairArrays, times, p_agents, eparams: dict, iparams, noise, variant: Variant,
          period: float = 0.1, k_init: int | None = None):
    """One VIO-noise seed: every pair, every method in ``eparams`` (unbatched; vmap over keys).

    Args:
      eparams: {method: EventParams with a leading pair axis (each pair its own fit)};
        iparams: InitParams (static); noise: (vio_sigma, vio_bias).
    Returns {method: {...}} with a leading pair axis: mse, mse_steady, radial_steady,
    nees_steady (10 Hz grid, once started), updates, gated, loglik, err_t and p_hat on the
    grid (M,); "posterior" (the grid posterior alone), "vio_only" (dead reckoning from
    x_hat_0 = 0 at the first range) and "start" (the time after the first range when the
    filters started, s; NaN: never).
    """
    dtype = times.dtype
    kv, kr = jax.random.split(key)
    odo = vio_positions(kv, times, p_agents, noise[0], noise[1], period)
    eps = jax.random.normal(kr, data.ev_d.shape, dtype)

    def one_pair(pa: PairArrays, eps_p, ep_pair):
        run = pair_setup(pa, odo, eps_p, times, iparams, variant, period, k_init)
        g = pa.grid_tidx
        out = {}
        for m, ep in ep_pair.items():
            est, P, info, use_filter = run_method(m, ep, run, variant)
            p_hat = est[g]
            e2 = metrics.squared_error(p_hat, pa.grid_p_true)
            rad = metrics.radial_error(p_hat, pa.grid_p_true)
            nees = metrics.nees_2d(p_hat, pa.grid_p_true, P[g][:, :2, :2])
            nmask = pa.grid_steady & use_filter[g]
            out[m] = dict(
                mse=_masked_mean(e2, pa.grid_valid), mse_steady=_masked_mean(e2, pa.grid_steady),
                radial_steady=_masked_mean(rad, pa.grid_steady),
                nees_steady=_masked_mean(jnp.where(nmask, nees, 0.0), nmask),
                updates=jnp.sum(info.updated), gated=jnp.sum(info.status == STATUS_GATED),
                loglik=jnp.sum(info.loglik), err_t=jnp.sqrt(e2), p_hat=p_hat)
        e2 = metrics.squared_error(run.post_est[g], pa.grid_p_true)
        out["posterior"] = dict(mse=_masked_mean(e2, pa.grid_valid), mse_steady=_masked_mean(e2, pa.grid_steady))
        p_dr = run.d_rel[g] - run.d_rel[pa.ev_tidx[0]]  # x_hat_0 = 0 at the first range, then VIO only
        e2 = metrics.squared_error(p_dr, pa.grid_p_true)
        out["vio_only"] = dict(mse=_masked_mean(e2, pa.grid_valid), mse_steady=_masked_mean(e2, pa.grid_steady))
        out["start"] = run.start_s
        return out

    return jax.vmap(one_pair)(data, eps, eparams)
