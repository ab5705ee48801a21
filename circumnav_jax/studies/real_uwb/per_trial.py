"""One trial of the real-uwb study: every relative filter stepped once per range event on the real ranges."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from circumnav_jax.estimation.filter_registry import make_filter
from circumnav_jax.estimation.relative_kf import RelInputs
from circumnav_jax.experiment import metrics
from circumnav_jax.sim.scenario import Params
from circumnav_jax.studies.real_uwb.data import PairArrays, center_range, planar_range
from circumnav_jax.studies.real_uwb.setup import LEVER_IGNORE, LEVER_TRUE, Variant
from circumnav_jax.studies.relative_localization.setup import METHODS, method_filter_params

__all__ = ["event_params", "run_events", "trial"]


def event_params(fparams, n, scale=1.0):
    """The per-0.1 s filter parameters scaled to a step of n periods (see the module docstring);
    with ``scale`` = 0 they are returned unscaled (n taken as 1)."""
    one = jnp.ones_like(n)
    n = jnp.where(scale > 0.5, n, one)
    return fparams._replace(q=fparams.q * n, sigma_star=fparams.sigma_star * jnp.stack([one, n, n]),
                            sigma_delta=fparams.sigma_delta * n)


def run_events(name: str, fparams, dt, delta, rho, lever, p_true, lever_mode, n_events, period: float,
               scale_params=1.0):
    """Run one filter over a pair's range events (event-driven steps of length dt (K,)).

    Each step converts the planar tag range rho_k to a centre range (:func:`center_range`,
    direction by ``lever_mode``), then runs the filter's own ``step`` with dt_k, the
    relative displacement delta_k since the previous event and u = 0. Only the first
    ``n_events`` entries are stepped (a ``while_loop``: buffers padded to one length serve
    sparse and dense event sets with one compilation); the rest of the outputs stay zero.
    Padded entries (NaN range) are prediction-only steps. Keep ``n_events`` unbatched
    under ``vmap`` (the same for every pair): a batched trip count turns the in-place
    output writes into scatters.
    Returns (posterior p (K, 2), posterior P_pp (K, 2, 2), updated (K,), centre range (K,)).
    """
    filt0 = make_filter(name, period)
    K = dt.shape[0]
    dtype = dt.dtype
    outs0 = (jnp.zeros((K, 2), dtype), jnp.zeros((K, 2, 2), dtype), jnp.zeros((K,), bool), jnp.zeros((K,), dtype))

    def body(carry):
        k, state, outs = carry
        dt_k, dl, r, lv, pt = dt[k], delta[k], rho[k], lever[k], p_true[k]
        prior = state.x[:2] + dl
        r_est = center_range(r, lv, prior)
        r_true = center_range(r, lv, pt)
        d_c = jnp.where(lever_mode == LEVER_IGNORE, r, jnp.where(lever_mode == LEVER_TRUE, r_true, r_est))
        filt = make_filter(name, dt_k)  # dt is traced: one compiled step for every interval
        step_params = event_params(fparams, dt_k / period, scale_params)
        state, info = filt.step(state, RelInputs(d_c, dl, jnp.zeros_like(dl)), step_params)
        rec = (state.x[:2], state.P[:2, :2], info.updated, d_c)
        outs = tuple(o.at[k].set(v) for o, v in zip(outs, rec))
        return k + 1, state, outs

    start = (jnp.zeros((), jnp.int32), filt0.init(fparams), outs0)
    _, _, outs = jax.lax.while_loop(lambda c: c[0] < n_events, body, start)
    return outs


def _masked_mean(x, mask):
    m = mask.astype(x.dtype)
    return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


def trial(key, data: PairArrays, times, p_agents, params: Params, variant: Variant, period: float = 0.1):
    """One VIO-noise seed: every pair, every method. Unbatched (vmap over keys).

    Returns {method: {...}} with leading pair axis: mse, mse_steady, radial_steady,
    nees_steady (posterior at range events), err_t and p_hat on the grid (M,), centre-range
    error at the events; and "vio_only" (dead-reckoned VIO from xhat_0 = 0, no range).
    """
    dtype = times.dtype
    kw, kb, kr = jax.random.split(key, 3)
    n_t, n_a = p_agents.shape[0], p_agents.shape[1]
    scale = jnp.sqrt(jnp.diff(times) / period)[:, None, None]
    inc = params.noise.vio_sigma * scale * jax.random.normal(kw, (n_t - 1, n_a, 2), dtype)
    walk = jnp.concatenate([jnp.zeros((1, n_a, 2), dtype), jnp.cumsum(inc, axis=0)])
    bias = params.noise.vio_bias * jax.random.normal(kb, (n_a, 2), dtype)
    odo = p_agents + walk + bias[None] * (times - times[0])[:, None, None]  # each drone's VIO position
    eps = jax.random.normal(kr, data.ev_d.shape, dtype)
    fparams = method_filter_params(params)
    n_ev = jnp.max(jnp.sum(data.ev_valid, axis=-1)).astype(jnp.int32)  # steps for every pair (unbatched)

    def one_pair(pa: PairArrays, eps_p):
        d_rel = odo[:, pa.i] - odo[:, pa.j]  # relative VIO position (T, 2): differences are delta_ij
        d_ev = d_rel[pa.ev_tidx]
        delta = jnp.concatenate([jnp.zeros((1, 2), dtype), d_ev[1:] - d_ev[:-1]])
        d_used = jnp.where(variant.gauss_ranges > 0.5, pa.ev_gt + variant.gauss_sigma * eps_p, pa.ev_d)
        rho = jnp.where(pa.ev_valid, planar_range(d_used, pa.ev_h), jnp.nan)
        r_true = jnp.sqrt(jnp.sum(pa.ev_p_true ** 2, axis=-1))
        move = d_rel[pa.grid_tidx] - d_ev[pa.grid_k]  # relative VIO since the last range event
        out = {}
        for m in METHODS:
            p_ev, P_ev, upd, d_c = run_events(m, fparams[m], pa.ev_dt, delta, rho, pa.ev_lever, pa.ev_p_true,
                                              variant.lever_mode, n_ev, period, variant.scale_params)
            p_hat = p_ev[pa.grid_k] + move
            e2 = metrics.squared_error(p_hat, pa.grid_p_true)
            rad = metrics.radial_error(p_hat, pa.grid_p_true)
            nees = metrics.nees_2d(p_ev, pa.ev_p_true, P_ev)
            ev_upd = pa.ev_steady & upd
            out[m] = dict(
                mse=_masked_mean(e2, pa.grid_valid), mse_steady=_masked_mean(e2, pa.grid_steady),
                radial_steady=_masked_mean(rad, pa.grid_steady),
                nees_steady=_masked_mean(jnp.where(ev_upd, nees, 0.0), ev_upd),
                updates=jnp.sum(upd & pa.ev_valid),
                range_err_rms=jnp.sqrt(_masked_mean(jnp.where(pa.ev_valid, (d_c - r_true) ** 2, 0.0), pa.ev_valid)),
                err_t=jnp.sqrt(e2), p_hat=p_hat)
        p_dr = d_rel[pa.grid_tidx] - d_ev[0]  # xhat_0 = 0 at the first range, then VIO only
        e2 = metrics.squared_error(p_dr, pa.grid_p_true)
        out["vio_only"] = dict(mse=_masked_mean(e2, pa.grid_valid), mse_steady=_masked_mean(e2, pa.grid_steady))
        return out

    return jax.vmap(one_pair)(data, eps)
