"""Study ``real-uwb``: the four relative-localization filters on real UWB ranges (MILUV).

Data: the MILUV sample ``cirObstacles_3_random_0`` (three quadrotors among obstacles, about
75 s; :mod:`circumnav_jax.datasets.miluv`). For each drone pair (i, j), i < j, the filters estimate
the planar relative position p_ij = p_i - p_j (the paper's convention, eq:relative_displacement;
"drone j seen from i" is -p_ij, the RMSE is the same) in the motion-capture (world) axes,
with the relative height known. Truth: motion capture.

Design choices (all measured against, none tuned on, the real data):

* Filter period = the interval between consecutive range events of the pair (event-driven
  steps, Delta t_k = t_k - t_{k-1}, 0.13 .. 9.4 s, median about 1.4 s). A fixed 0.1 s period
  with NaN where no range arrived does not work with these filters: the pseudo-measurement
  y_ij,k = (d_k^2 - d_{k-1}^2 - ||delta_k||^2)/2 (eq:relative_measurement_uav) needs ranges
  at both ends of the step, and a NaN range at k-1 makes step k prediction-only
  (``STATUS_NO_PREVIOUS_RANGE``); with isolated ~1 Hz ranges almost no step would update
  (the count is in results.json, ``fixed_period_usable_updates``). The filters' ``dt`` is
  a traced value, so one compiled step serves every interval; the per-0.1 s parameters of
  the simulation study are scaled with n_k = Delta t_k / 0.1 s: Q_k = n_k Q,
  Sigma*_k = diag(Sigma*_0, n_k Sigma*_1, n_k Sigma*_2), Sigma_delta,k = n_k Sigma_delta
  (white per-period noise adds up over n_k periods); a (tanh(a k)) and the RLS forgetting
  factor count events. u_ij = 0 (no control inputs in the data). Algorithm 1 is not applied:
  its 3-sigma gate against the last kept value and its EWM assume 200 Hz samples, and
  between ranges 1-8 s apart the true range changes by metres; the filters see every
  real range, outliers included.
* Ranges: the dataset's calibrated ``range`` between tag a on i and tag b on j. The known
  relative height of the two tags h_k (motion capture + lever arms in tags.yaml) gives the
  planar tag-to-tag range rho_k = sqrt(d_k^2 - h_k^2) (clipped at ``RHO_MIN``). The tags
  sit up to 0.45 m apart in the plane, so the tag-to-tag vector is p_ij + l_k with the
  planar lever l_k = (C_i a - C_j b)_xy, known to the drones (own attitude, the
  neighbour's sent with its VIO). The filters estimate the centre-to-centre p_ij: each
  step converts rho_k to a centre range along the filter's own prior direction
  u = (phat_{k-1} + delta_k)/||.||: solving ||r u + l_k|| = rho_k,
  r = -u'l_k + sqrt(rho_k^2 - ||l_k||^2 + (u'l_k)^2) (:func:`center_range`).
* VIO: relative displacements from motion capture plus simulated VIO noise: per drone a
  Brownian motion whose 0.1 s increments have std ``params.noise.vio_sigma`` (0.01 m, the
  library's default per filter period) per axis, sampled at the union of the 10 Hz grid and
  the event times, shared by the drone's pairs; optionally a constant velocity bias
  (``vio_bias``, sensitivity row). S seeds: seed s uses fold_in(PRNGKey(seed), s).
* Metric: the estimate every 0.1 s between events is the last posterior moved by the
  relative VIO since then (what a drone would fly on); RMSE over the 10 Hz grid from the
  pair's first to last range ("whole run") and from 30 s after its first range ("steady",
  the simulation study's burn-in). CIs are over VIO-noise seeds only: there is one real
  flight, so the range errors are one fixed realisation (the three pairs are three).

Variants (:data:`VARIANTS`, same VIO draws, one compiled function) separate the causes:
lever arms ignored / along the true direction; Gaussian ranges of the real robust sigma at
the real times (no outliers); perfect data (model error only); unscaled parameters; VIO
bias; and synthetic ranges every 0.1 s on the real trajectories (no sparsity).

Why the KFs and RLS part ways here (measured, see the report): with steps of seconds the
displacement between ranges is metres, and two approximations of the paper's KFs that are
negligible at 0.1 s dominate: y_ij,k = p_{k-1}'delta_k is used as p_k'delta_k (an offset of
||delta_k||^2; the bias-compensated KF's consistent index removes it) and the
constant-velocity prediction p_k = p_{k-1} + dt v_{k-1} lags a velocity change within the
interval. RLS carries p = theta + sum(delta) and has neither.
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.experiment import metrics
from circumnav_jax.datasets import miluv
from circumnav_jax.estimation.filter_registry import make_filter
from circumnav_jax.estimation.relative_kf import RelInputs
from circumnav_jax.sim.scenario import Params, Scenario, default_params, validate
from circumnav_jax.studies.relative_localization import LABELS, METHODS, PAPER_RMSE, method_filter_params

__all__ = [
    "METHODS", "LABELS", "VARIANTS", "SIM_TABLE_I_FALLBACK", "RHO_MIN", "StudyConfig", "Variant", "PairArrays",
    "prepare", "dense_arrays", "planar_range", "center_range", "event_params", "run_events", "trial",
    "range_error_stats",
    "fixed_period_usable_updates", "takeoff_time", "simulated_table_i", "run", "main_summary",
]

RHO_MIN = 0.1
"""Smallest planar range (m) kept when d^2 - h^2 is tiny or negative (noise at close range)."""
SIM_TABLE_I_FALLBACK = {
    # circumnav study relative-localization --trials 1000 --seed 0 (README.md table, float64)
    "rls": {"rmse": 0.83, "rmse_steady": 0.21},
    "kf": {"rmse": 0.97, "rmse_steady": 0.45},
    "modified_kf": {"rmse": 0.98, "rmse_steady": 0.36},
    "bias_compensated_kf": {"rmse": 0.89, "rmse_steady": 0.31},
}
"""The simulation study's Table I (used when README.md is not next to the package)."""
_README_LABELS = {"RLS": "rls", "KF": "kf", "modified KF": "modified_kf",
                  "bias-compensated KF (ours)": "bias_compensated_kf"}

LEVER_IGNORE, LEVER_ESTIMATE, LEVER_TRUE = 0, 1, 2
VARIANTS = {
    # name: (description, changes). Changes: gauss_ranges (1: gt_range + N(0, sigma^2) instead of the
    # real ranges), gauss_sigma (m; default the real data's robust sigma), lever_mode, vio_sigma,
    # vio_bias (params.noise), dense (a synthetic range at every 0.1 s grid point instead of the events)
    "real": ("real ranges, lever arms along the filter's own direction (headline)", {}),
    "lever_ignored": ("real ranges, lever arms ignored (rho_k used as the centre range)",
                      {"lever_mode": LEVER_IGNORE}),
    "lever_true_direction": ("real ranges, lever arms along the true direction (oracle)",
                             {"lever_mode": LEVER_TRUE}),
    "gaussian_ranges": ("gt_range + Gaussian noise of the real robust sigma at the real event times (no outliers)",
                        {"gauss_ranges": 1.0}),
    "unscaled_params": ("real ranges, the per-0.1 s Q, Sigma*, Sigma_delta used per event unscaled",
                        {"scale_params": 0.0}),
    "vio_bias": ("real ranges, VIO velocity bias N(0, 0.02 m/s) per drone and axis", {"vio_bias": 0.02}),
    "perfect_data": ("gt_range at the real event times, no VIO noise, true lever direction (model error only)",
                     {"gauss_ranges": 1.0, "gauss_sigma": 0.0, "vio_sigma": 0.0, "lever_mode": LEVER_TRUE}),
    "dense_gaussian_ranges": ("synthetic centre ranges every 0.1 s on the real trajectories, Gaussian noise of the "
                              "real robust sigma (the simulation's filter rate; no sparsity, no outliers)",
                              {"gauss_ranges": 1.0, "dense": True}),
}


class StudyConfig(NamedTuple):
    seeds: int = 50
    seed: int = 0
    data_dir: str | None = None  # default: $CIRCUMNAV_MILUV_DIR or the packaged copy (circumnav_jax/data/miluv)
    experiment: str = miluv.DEFAULT_EXPERIMENT
    period: float = 0.1  # VIO / evaluation period, and the period the filter parameters are given for
    burn_in_s: float = 30.0
    outlier_m: float = 0.5  # |range error| above this counts as an outlier
    variants: bool = True
    chunk_size: int = 50


class Variant(NamedTuple):
    """Array switches of one run (one compiled function serves all variants).

    gauss_ranges: 1 to replace the real ranges by gt_range + N(0, gauss_sigma^2).
    lever_mode: 0 ignore the lever arms, 1 along the filter's prior direction, 2 true direction.
    scale_params: 1 to scale the per-0.1 s filter parameters to each step (:func:`event_params`),
      0 to use them per event as they are.
    """

    gauss_ranges: jnp.ndarray
    lever_mode: jnp.ndarray
    gauss_sigma: jnp.ndarray
    scale_params: jnp.ndarray


class PairArrays(NamedTuple):
    """One pair's events (K, padded) and evaluation grid (M, padded); stacked over pairs.

    i, j: agent indices. ev_*: times, index into the global time base, step length, measured
    and motion-capture 3-D tag ranges, tag height difference h, planar lever arm l (2,),
    true p_ij (2,), validity and burn-in masks. grid_*: index into the global time base,
    index of the last event at or before it, true p_ij, validity and burn-in masks.
    """

    i: np.ndarray
    j: np.ndarray
    ev_t: np.ndarray
    ev_tidx: np.ndarray
    ev_dt: np.ndarray
    ev_d: np.ndarray
    ev_gt: np.ndarray
    ev_h: np.ndarray
    ev_lever: np.ndarray
    ev_p_true: np.ndarray
    ev_valid: np.ndarray
    ev_steady: np.ndarray
    grid_tidx: np.ndarray
    grid_k: np.ndarray
    grid_p_true: np.ndarray
    grid_valid: np.ndarray
    grid_steady: np.ndarray


# ---- data preparation (NumPy, once) ------------------------------------------------------------

def prepare(exp: miluv.Experiment, period: float = 0.1, burn_in_s: float = 30.0):
    """Geometry of every pair from the loader's events and motion capture.

    Returns (pair names, PairArrays stacked over pairs, global times (T,), true planar
    drone positions at those times (T, A, 2), per-pair grid times (P, M)).
    """
    keys = sorted(exp.pairs)
    agents = {d: a for a, d in enumerate(exp.drones)}
    t0 = min(exp.pairs[k].t[0] for k in keys)
    t1 = max(exp.pairs[k].t[-1] for k in keys)
    grid = t0 + period * np.arange(int(math.floor((t1 - t0) / period + 1e-9)) + 1)
    times = np.unique(np.concatenate([grid] + [exp.pairs[k].t for k in keys]))
    p_agents = np.stack([miluv.interpolate_pose(exp.mocap[d], times)[0][:, :2] for d in exp.drones], axis=1)

    per = []
    for k in keys:
        pr = exp.pairs[k]
        t = pr.t
        gi, gj = miluv.tag_positions(exp, pr.tag_i, t), miluv.tag_positions(exp, pr.tag_j, t)
        ri = miluv.interpolate_pose(exp.mocap[pr.drone_i], t)[0]
        rj = miluv.interpolate_pose(exp.mocap[pr.drone_j], t)[0]
        g = gi - gj  # tag on i minus tag on j
        tidx = np.searchsorted(times, t)
        dt = np.concatenate([[period], np.maximum(np.diff(t), 1e-3)])
        tg = grid[(grid >= t[0]) & (grid <= t[-1])]
        gidx = np.searchsorted(times, tg)
        ia, ja = agents[pr.drone_i], agents[pr.drone_j]
        per.append(dict(
            i=ia, j=ja, ev_t=t, ev_tidx=tidx, ev_dt=dt, ev_d=pr.range, ev_gt=pr.gt_range, ev_h=g[:, 2],
            ev_lever=(g - (ri - rj))[:, :2], ev_p_true=(ri - rj)[:, :2],
            ev_valid=np.ones(len(t), bool), ev_steady=t >= t[0] + burn_in_s,
            grid_tidx=gidx, grid_k=np.searchsorted(t, tg, side="right") - 1,
            grid_p_true=p_agents[gidx, ia] - p_agents[gidx, ja],
            grid_valid=np.ones(len(tg), bool), grid_steady=tg >= t[0] + burn_in_s, grid_t=tg))
    M = max(len(p["grid_t"]) for p in per)
    K = max(M, max(len(p["ev_t"]) for p in per))  # events padded to the grid length: see dense_arrays
    pad_ev = dict(ev_t=np.nan, ev_dt=period, ev_d=np.nan, ev_gt=np.nan, ev_h=0.0, ev_lever=0.0, ev_p_true=0.0,
                  ev_valid=False, ev_steady=False)
    pad_grid = dict(grid_p_true=0.0, grid_valid=False, grid_steady=False, grid_t=np.nan)

    def pad(a, n, value):
        a = np.asarray(a)
        extra = np.full((n - a.shape[0],) + a.shape[1:], value if value is not None else a[-1], a.dtype)
        return np.concatenate([a, extra])

    stacked = {}
    for f in PairArrays._fields + ("grid_t",):
        vals = []
        for p in per:
            v = p[f]
            if f.startswith("ev_"):
                v = pad(v, K, pad_ev.get(f))  # ev_tidx: repeat the last index (delta = 0)
            elif f.startswith("grid_"):
                v = pad(v, M, pad_grid.get(f))  # grid_tidx, grid_k: repeat the last
            vals.append(v)
        stacked[f] = np.stack(vals)
    arrays = PairArrays(**{f: stacked[f] for f in PairArrays._fields})
    names = [miluv.pair_name(*k) for k in keys]
    return names, arrays, times, p_agents, stacked["grid_t"]


def dense_arrays(arrays: PairArrays, grid_t, period: float = 0.1) -> PairArrays:
    """The same pairs with a (synthetic) range event at every grid point, for the
    dense-range variant: ev_gt = the true planar centre distance ||p_ij||, no height,
    no lever arm (ranges are drawn as gt + Gaussian noise in :func:`trial`). Same shapes
    as ``arrays`` (events are padded to the grid length), so one compilation serves both."""
    K = arrays.ev_t.shape[1]
    P, M = arrays.grid_tidx.shape

    def to_k(a, fill):
        out = np.full((P, K) + a.shape[2:], fill, a.dtype)
        out[:, :M] = a
        return out

    gv = arrays.grid_valid
    n = gv.sum(axis=1)
    dt = np.full((P, M), period)
    r = np.linalg.norm(arrays.grid_p_true, axis=-1)
    tidx = np.where(gv, arrays.grid_tidx, arrays.grid_tidx[np.arange(P), n - 1][:, None])
    return arrays._replace(
        ev_t=to_k(np.asarray(grid_t, np.float64), np.nan), ev_tidx=to_k(tidx, 0),
        ev_dt=to_k(dt, period), ev_d=np.full((P, K), np.nan), ev_gt=to_k(np.where(gv, r, np.nan), np.nan),
        ev_h=np.zeros((P, K)), ev_lever=np.zeros((P, K, 2)), ev_p_true=to_k(arrays.grid_p_true, 0.0),
        ev_valid=to_k(gv, False), ev_steady=to_k(arrays.grid_steady, False),
        grid_k=np.minimum(np.arange(M)[None, :], (n - 1)[:, None]).astype(arrays.grid_k.dtype))


# ---- the per-step geometry (JAX) ------------------------------------------------------------------

def planar_range(d, h, rho_min: float = RHO_MIN):
    """Planar range sqrt(d^2 - h^2) for a 3-D range d with known height difference h, >= rho_min."""
    return jnp.sqrt(jnp.maximum(d * d - h * h, rho_min * rho_min))


def center_range(rho, lever, direction, min_norm: float = 0.05):
    """Centre-to-centre planar range r from the planar tag-to-tag range rho.

    The tag-to-tag vector is p + l with p = r u (u = direction / ||direction||), so
    ||r u + l|| = rho gives r = -u'l + sqrt(rho^2 - ||l||^2 + (u'l)^2). Without a usable
    direction (||direction|| < min_norm) or a real root, rho is returned unchanged.
    """
    nrm = jnp.sqrt(jnp.sum(direction * direction, axis=-1))
    ok = nrm > min_norm
    u = direction / jnp.where(ok, nrm, 1.0)[..., None]
    ul = jnp.sum(u * lever, axis=-1)
    rad = rho * rho - jnp.sum(lever * lever, axis=-1) + ul * ul
    good = ok & (rad > 0)
    r = -ul + jnp.sqrt(jnp.where(good, rad, 1.0))
    return jnp.where(good & (r > 0), r, rho)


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


# ---- statistics of the real ranges (NumPy) ----------------------------------------------------------

def _robust_sigma(e):
    return float(1.4826 * np.median(np.abs(e - np.median(e))))


def range_error_stats(t, rng, gt, rho=None, rho_gt=None, outlier_m: float = 0.5) -> dict:
    """Range error e = range - gt_range of real events: mean, std, robust sigma (1.4826 MAD),
    skewness, outlier shares, rate, gaps; planar error if rho, rho_gt given."""
    from scipy import stats

    e = np.asarray(rng) - np.asarray(gt)
    t = np.sort(np.asarray(t))
    dur = float(t[-1] - t[0]) if len(t) > 1 else float("nan")
    rs = _robust_sigma(e)
    gaps = np.diff(t)
    out = {
        "n": int(e.size), "duration_s": dur, "rate_hz": (e.size - 1) / dur if dur > 0 else float("nan"),
        "median_interval_s": float(np.median(gaps)) if gaps.size else float("nan"),
        "max_interval_s": float(np.max(gaps)) if gaps.size else float("nan"),
        "mean": float(np.mean(e)), "std": float(np.std(e, ddof=1)), "median": float(np.median(e)),
        "robust_sigma": rs, "skewness": float(stats.skew(e)),
        "outlier_share": float(np.mean(np.abs(e) > outlier_m)),
        "outlier_share_positive": float(np.mean(e > outlier_m)),
        "beyond_3_robust_sigma_share": float(np.mean(np.abs(e - np.median(e)) > 3 * rs)),
        "max_abs": float(np.max(np.abs(e))),
    }
    if rho is not None:
        ep = np.asarray(rho) - np.asarray(rho_gt)
        out["planar_mean"] = float(np.mean(ep))
        out["planar_std"] = float(np.std(ep, ddof=1))
        out["planar_robust_sigma"] = _robust_sigma(ep)
    return out


def fixed_period_usable_updates(t, period: float = 0.1) -> dict:
    """With a fixed period and NaN where no range arrived, the steps whose range and
    previous range both exist (the only ones the filters update on)."""
    b = np.unique(np.floor((np.asarray(t) - t[0]) / period + 1e-9).astype(np.int64))
    usable = int(np.sum(np.isin(b - 1, b)))
    return {"steps_with_range": int(b.size), "usable_updates": usable,
            "event_driven_updates": int(len(t) - 1)}


def takeoff_time(mocap: miluv.Mocap, climb_m: float = 0.2) -> float:
    """First time a drone is ``climb_m`` above its initial height (motion capture)."""
    up = np.nonzero(mocap.position[:, 2] > mocap.position[0, 2] + climb_m)[0]
    return float(mocap.t[up[0]]) if up.size else float("nan")


def simulated_table_i(readme: str | None = None) -> dict:
    """The relative-localization study's Table I (seed 0, 1000 trials), read from the README
    table if present, else :data:`SIM_TABLE_I_FALLBACK`. Nothing is run."""
    path = readme or str(miluv.repository_root() / "README.md")
    table, source = {}, "SIM_TABLE_I_FALLBACK (README.md table, seed 0, 1000 trials)"
    try:
        with open(path) as f:
            text = f.read()
        for line in text.splitlines():
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if len(cells) >= 4 and cells[0] in _README_LABELS and re.fullmatch(r"[\d.]+", cells[2] or "x") \
                    and re.fullmatch(r"[\d.]+", cells[3] or "x"):
                table.setdefault(_README_LABELS[cells[0]], {"rmse": float(cells[2]), "rmse_steady": float(cells[3])})
        if set(table) == set(METHODS):
            source = f"{os.path.basename(path)} table (relative-localization, seed 0, 1000 trials)"
        else:
            table = {}
    except OSError:
        table = {}
    return {"values": table or {m: dict(v) for m, v in SIM_TABLE_I_FALLBACK.items()}, "source": source}


# ---- the study -------------------------------------------------------------------------------------

def _variant_inputs(params: Params, name: str, gauss_sigma: float):
    """(params, Variant, dense?) of a variant: its changes applied to the headline run."""
    changes = VARIANTS[name][1]
    dt = np.asarray(params.filt.q).dtype
    v = Variant(gauss_ranges=np.asarray(changes.get("gauss_ranges", 0.0), dt),
                lever_mode=np.asarray(changes.get("lever_mode", LEVER_ESTIMATE), dt),
                gauss_sigma=np.asarray(changes.get("gauss_sigma", gauss_sigma), dt),
                scale_params=np.asarray(changes.get("scale_params", 1.0), dt))
    noise = {k: np.asarray(changes[k], dt) for k in ("vio_sigma", "vio_bias") if k in changes}
    p = params._replace(noise=params.noise._replace(**noise)) if noise else params
    return p, v, bool(changes.get("dense", False))


def _run_seeds(fn, key, seeds: int, chunk: int, args):
    """Seeds in chunks of one compiled size (the last chunk padded); scalars for all seeds,
    per-step arrays (err_t, p_hat) for the first chunk only."""
    scal, first = [], None
    for c0 in range(0, seeds, chunk):
        keys = jax.vmap(lambda s: jax.random.fold_in(key, s))(jnp.arange(c0, c0 + chunk))
        r = jax.device_get(fn(keys, *args))
        n = min(chunk, seeds - c0)
        r = jax.tree_util.tree_map(lambda a: np.asarray(a)[:n], r)
        if first is None:
            first = r
        scal.append({m: {k: v for k, v in d.items() if k not in ("err_t", "p_hat")} for m, d in r.items()})
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *scal), first


def _summ(res: dict, names: list) -> dict:
    """Per pair and pooled (equal pair weights) RMSE with 95 % CIs over seeds."""
    out = {"pairs": {}, "pooled": {}}
    for m in METHODS + ("vio_only",):
        r = res[m]
        for p, nm in enumerate(names):
            d = out["pairs"].setdefault(nm, {})
            v, lo, hi = metrics.rmse_ci(r["mse"][:, p])
            vs, los, his = metrics.rmse_ci(r["mse_steady"][:, p])
            d[m] = {"rmse": float(v), "rmse_ci": [float(lo), float(hi)],
                    "rmse_steady": float(vs), "rmse_steady_ci": [float(los), float(his)]}
            if m != "vio_only":
                d[m].update(radial_bias_steady=float(np.mean(r["radial_steady"][:, p])),
                            anees_steady=float(np.mean(r["nees_steady"][:, p])),
                            updates=float(np.mean(r["updates"][:, p])),
                            centre_range_err_rms=float(np.mean(r["range_err_rms"][:, p])))
        v, lo, hi = metrics.rmse_ci(r["mse"].mean(axis=1))
        vs, los, his = metrics.rmse_ci(r["mse_steady"].mean(axis=1))
        out["pooled"][m] = {"rmse": float(v), "rmse_ci": [float(lo), float(hi)],
                            "rmse_steady": float(vs), "rmse_steady_ci": [float(los), float(his)]}
        if m != "vio_only":
            out["pooled"][m].update(radial_bias_steady=float(np.mean(r["radial_steady"])),
                                    anees_steady=float(np.mean(r["nees_steady"])),
                                    centre_range_err_rms=float(np.mean(r["range_err_rms"])))
    return out


def _ranking(d: dict, key: str) -> list:
    return sorted(METHODS, key=lambda m: d[m][key])


def run(config: StudyConfig = StudyConfig(), out_dir: str | None = None, params: Params | None = None,
        figures: bool = True) -> dict:
    """Run the study; write results.json, report.md and PNG figures to ``out_dir`` if given.

    Returns the JSON summary: ``pairs`` (per pair: per-method RMSE with CIs, ranking, range
    statistics), ``rmse`` / ``rmse_steady`` pooled over pairs, ``variants``, ``range_error``,
    ``simulation_table_i``, ``paper_rmse_real_flights``, ``seconds``.
    """
    t_start = time.perf_counter()
    params = params or default_params()
    validate(Scenario(), params)  # the array parameters (the Scenario is only a carrier here)
    if config.seeds < 1:
        raise ValueError(f"StudyConfig.seeds must be >= 1, got {config.seeds}")
    exp = miluv.load_experiment(config.data_dir, config.experiment)
    names, arrays, times, p_agents, grid_t = prepare(exp, config.period, config.burn_in_s)
    dtype = np.asarray(params.filt.q).dtype

    def to_jax(a):
        return jax.tree_util.tree_map(
            lambda v: jnp.asarray(v, dtype) if np.asarray(v).dtype.kind == "f" else jnp.asarray(v), a)

    jarr = {False: to_jax(arrays), True: to_jax(dense_arrays(arrays, grid_t, config.period))}
    jtimes, jp = jnp.asarray(times, dtype), jnp.asarray(p_agents, dtype)

    # the real ranges' statistics (no seeds involved)
    rng_stats, usable = {}, {}
    rho_all, rho_gt_all, e_all, t_all, disp_all = [], [], [], [], []
    for p, nm in enumerate(names):
        v = arrays.ev_valid[p]
        t, d, gt, h = arrays.ev_t[p][v], arrays.ev_d[p][v], arrays.ev_gt[p][v], arrays.ev_h[p][v]
        rho = np.sqrt(np.maximum(d * d - h * h, RHO_MIN ** 2))
        rho_gt = np.sqrt(np.maximum(gt * gt - h * h, RHO_MIN ** 2))
        rng_stats[nm] = range_error_stats(t, d, gt, rho, rho_gt, config.outlier_m)
        rng_stats[nm]["clipped_planar"] = int(np.sum(d * d - h * h < RHO_MIN ** 2))
        rng_stats[nm]["relative_height_range_m"] = [float(h.min()), float(h.max())]
        key_ = tuple(nm.split("-"))
        pr = exp.pairs[key_]
        rng_stats[nm]["raw_mean"] = float(np.mean(pr.range_raw - pr.gt_range))
        disp = np.linalg.norm(np.diff(arrays.ev_p_true[p][v], axis=0), axis=-1)  # true |delta*| between ranges
        rng_stats[nm]["event_displacement_median_m"] = float(np.median(disp))
        rng_stats[nm]["event_displacement_max_m"] = float(np.max(disp))
        big = np.nonzero(disp > 2.0)[0]
        rng_stats[nm]["first_displacement_over_2m_s"] = float(t[big[0] + 1]) if big.size else float("nan")
        disp_all.append(disp)
        usable[nm] = fixed_period_usable_updates(t, config.period)
        rho_all.append(rho), rho_gt_all.append(rho_gt), e_all.append(d - gt), t_all.append(t)
    all_e = np.concatenate(e_all)
    rng_stats["all"] = range_error_stats(np.concatenate(t_all), all_e, np.zeros_like(all_e),
                                         np.concatenate(rho_all), np.concatenate(rho_gt_all), config.outlier_m)
    gaps = np.concatenate([np.diff(t) for t in t_all])
    rng_stats["all"].update(  # pooled over pairs: per-pair rate and gaps, not the merged series
        rate_hz=float(np.mean([rng_stats[n]["rate_hz"] for n in names])),
        duration_s=float(np.mean([rng_stats[n]["duration_s"] for n in names])),
        median_interval_s=float(np.median(gaps)), max_interval_s=float(np.max(gaps)),
        clipped_planar=int(sum(rng_stats[n]["clipped_planar"] for n in names)),
        event_displacement_median_m=float(np.median(np.concatenate(disp_all))),
        event_displacement_max_m=float(np.max(np.concatenate(disp_all))),
        first_displacement_over_2m_s=float(np.nanmin([rng_stats[n]["first_displacement_over_2m_s"] for n in names])))
    takeoff = {d: takeoff_time(exp.mocap[d]) for d in exp.drones}
    gauss_sigma = rng_stats["all"]["robust_sigma"]

    fn = jax.jit(jax.vmap(lambda k, a, tt, pp, prm, var: trial(k, a, tt, pp, prm, var, config.period),
                          in_axes=(0, None, None, None, None, None)))
    key = jax.random.PRNGKey(config.seed)
    chunk = max(1, min(config.chunk_size, config.seeds))
    variant_names = list(VARIANTS) if config.variants else ["real"]
    results, firsts = {}, {}
    for vn in variant_names:
        prm, var, dense = _variant_inputs(params, vn, gauss_sigma)
        # common random numbers: every variant sees the same VIO noise draws
        results[vn], firsts[vn] = _run_seeds(fn, key, config.seeds, chunk, (jarr[dense], jtimes, jp, prm, var))
    head = _summ(results["real"], names)
    seconds = time.perf_counter() - t_start

    sim = simulated_table_i()
    pairs = {}
    for nm in names:
        d = head["pairs"][nm]
        pairs[nm] = {m: d[m] for m in METHODS}
        pairs[nm]["vio_only"] = d["vio_only"]
        pairs[nm]["rmse"] = {m: d[m]["rmse"] for m in METHODS}
        pairs[nm]["rmse_steady"] = {m: d[m]["rmse_steady"] for m in METHODS}
        pairs[nm]["ranking"] = _ranking(d, "rmse")
        pairs[nm]["ranking_steady"] = _ranking(d, "rmse_steady")
        pairs[nm]["range_error"] = rng_stats[nm]
        pairs[nm]["events"] = rng_stats[nm]["n"]
    pooled = head["pooled"]
    r = results["real"]
    paired = {}
    for m in METHODS:
        if m != "modified_kf":
            paired[f"{m}_minus_modified_kf_rmse"] = metrics.paired_difference(
                np.sqrt(r[m]["mse"].mean(axis=1)), np.sqrt(r["modified_kf"]["mse"].mean(axis=1)))
            paired[f"{m}_minus_modified_kf_rmse_steady"] = metrics.paired_difference(
                np.sqrt(r[m]["mse_steady"].mean(axis=1)), np.sqrt(r["modified_kf"]["mse_steady"].mean(axis=1)))
    variants = {}
    for vn in variant_names:
        s = _summ(results[vn], names)
        variants[vn] = {
            "description": VARIANTS[vn][0],
            "rmse": {m: s["pooled"][m]["rmse"] for m in METHODS},
            "rmse_ci": {m: s["pooled"][m]["rmse_ci"] for m in METHODS},
            "rmse_steady": {m: s["pooled"][m]["rmse_steady"] for m in METHODS},
            "rmse_steady_ci": {m: s["pooled"][m]["rmse_steady_ci"] for m in METHODS},
            "radial_bias_steady": {m: s["pooled"][m]["radial_bias_steady"] for m in METHODS},
            "centre_range_err_rms": {m: s["pooled"][m]["centre_range_err_rms"] for m in METHODS},
            "ranking": _ranking(s["pooled"], "rmse"),
            "ranking_steady": _ranking(s["pooled"], "rmse_steady"),
            "per_pair_rmse": {nm: {m: s["pairs"][nm][m]["rmse"] for m in METHODS} for nm in names},
            "per_pair_rmse_steady": {nm: {m: s["pairs"][nm][m]["rmse_steady"] for m in METHODS + ("vio_only",)}
                                     for nm in names},
        }
    sim_vals = sim["values"]
    summary = {
        "study": "real-uwb",
        "trials": int(config.seeds),
        "seeds": int(config.seeds),
        "seed": int(config.seed),
        "dtype": str(dtype),
        "data_dir": exp.data_dir,
        "experiment": exp.name,
        "burn_in_s": config.burn_in_s,
        "design": {
            "filter_period": "event-driven: one filter step per range event of the pair, dt_k = t_k - t_{k-1}; "
                             "per-0.1 s Q, Sigma*_1,2, Sigma_delta scaled by dt_k / 0.1 s; u = 0; no Algorithm 1",
            "ranges": "calibrated 'range'; planar with the known tag height difference; lever arms: centre range "
                      "along the filter's prior direction",
            "vio": f"mocap + Brownian VIO noise, std {float(params.noise.vio_sigma)} m per 0.1 s per axis per drone",
            "evaluation": f"10 Hz grid: last posterior + relative VIO since; steady = after {config.burn_in_s:g} s",
            "ci": "95 % over VIO-noise seeds only (one real flight: the range errors are fixed)",
        },
        "pairs": pairs,
        "rmse": {m: pooled[m]["rmse"] for m in METHODS},
        "rmse_ci": {m: pooled[m]["rmse_ci"] for m in METHODS},
        "rmse_steady": {m: pooled[m]["rmse_steady"] for m in METHODS},
        "rmse_steady_ci": {m: pooled[m]["rmse_steady_ci"] for m in METHODS},
        "radial_bias_steady": {m: pooled[m]["radial_bias_steady"] for m in METHODS},
        "anees": {m: pooled[m]["anees_steady"] for m in METHODS},
        "ranking": _ranking(pooled, "rmse"),
        "ranking_steady": _ranking(pooled, "rmse_steady"),
        "vio_only_rmse": pooled["vio_only"]["rmse"],
        "vio_only_rmse_steady": pooled["vio_only"]["rmse_steady"],
        "paired": paired,
        "variants": variants,
        "range_error": rng_stats,
        "gaussian_variant_sigma": gauss_sigma,
        "fixed_period_usable_updates": usable,
        "simulation_table_i": {"source": sim["source"], "rmse": {m: sim_vals[m]["rmse"] for m in METHODS},
                               "rmse_steady": {m: sim_vals[m]["rmse_steady"] for m in METHODS},
                               "ranking": sorted(METHODS, key=lambda m: sim_vals[m]["rmse"]),
                               "ranking_steady": sorted(METHODS, key=lambda m: sim_vals[m]["rmse_steady"])},
        "paper_rmse_real_flights": PAPER_RMSE,
        "takeoff_s": max(takeoff.values()),
        "takeoff_s_per_drone": takeoff,
        "seconds": seconds,
    }
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        if figures:
            from circumnav_jax.studies import real_uwb_report as rep

            summary["figures"] = rep.write_figures(out_dir, firsts["real"], names, arrays, grid_t, summary)
        from circumnav_jax.studies import real_uwb_report as rep

        rep.write_report(out_dir, summary)
        summary["seconds_total"] = time.perf_counter() - t_start
        with open(os.path.join(out_dir, "results.json"), "w") as f:
            json.dump(summary, f, indent=2, default=float)
    return summary


def main_summary(summary: dict) -> dict:
    """The keys the CLI prints with --json (the full summary minus figure names)."""
    return {k: v for k, v in summary.items() if k != "figures"}
