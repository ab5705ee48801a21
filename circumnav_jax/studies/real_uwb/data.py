"""The real-uwb study's data preparation: MILUV ranges and ground truth into per-pair arrays, range models and statistics."""

from __future__ import annotations

import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from circumnav_jax.datasets import miluv
from circumnav_jax.studies.real_uwb.setup import RHO_MIN

__all__ = ["PairArrays", "prepare", "dense_arrays", "planar_range", "center_range", "range_error_stats", "range_statistics",
           "fixed_period_usable_updates", "takeoff_time"]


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
    no lever arm (ranges are drawn as gt + Gaussian noise in :func:`~circumnav_jax.studies.real_uwb.per_trial.trial`). Same shapes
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


def range_statistics(exp: miluv.Experiment, names, arrays: PairArrays, period: float, outlier_m: float):
    """The real ranges' statistics per pair and pooled ("all"), and the fixed-period usable
    updates per pair (no seeds involved)."""
    rng_stats, usable = {}, {}
    rho_all, rho_gt_all, e_all, t_all, disp_all = [], [], [], [], []
    for p, nm in enumerate(names):
        v = arrays.ev_valid[p]
        t, d, gt, h = arrays.ev_t[p][v], arrays.ev_d[p][v], arrays.ev_gt[p][v], arrays.ev_h[p][v]
        rho = np.sqrt(np.maximum(d * d - h * h, RHO_MIN ** 2))
        rho_gt = np.sqrt(np.maximum(gt * gt - h * h, RHO_MIN ** 2))
        rng_stats[nm] = range_error_stats(t, d, gt, rho, rho_gt, outlier_m)
        rng_stats[nm]["clipped_planar"] = int(np.sum(d * d - h * h < RHO_MIN ** 2))
        rng_stats[nm]["relative_height_range_m"] = [float(h.min()), float(h.max())]
        pr = exp.pairs[tuple(nm.split("-"))]
        rng_stats[nm]["raw_mean"] = float(np.mean(pr.range_raw - pr.gt_range))
        disp = np.linalg.norm(np.diff(arrays.ev_p_true[p][v], axis=0), axis=-1)  # true |delta*| between ranges
        rng_stats[nm]["event_displacement_median_m"] = float(np.median(disp))
        rng_stats[nm]["event_displacement_max_m"] = float(np.max(disp))
        big = np.nonzero(disp > 2.0)[0]
        rng_stats[nm]["first_displacement_over_2m_s"] = float(t[big[0] + 1]) if big.size else float("nan")
        disp_all.append(disp)
        usable[nm] = fixed_period_usable_updates(t, period)
        rho_all.append(rho), rho_gt_all.append(rho_gt), e_all.append(d - gt), t_all.append(t)
    all_e = np.concatenate(e_all)
    rng_stats["all"] = range_error_stats(np.concatenate(t_all), all_e, np.zeros_like(all_e),
                                         np.concatenate(rho_all), np.concatenate(rho_gt_all), outlier_m)
    gaps = np.concatenate([np.diff(t) for t in t_all])
    rng_stats["all"].update(  # pooled over pairs: per-pair rate and gaps, not the merged series
        rate_hz=float(np.mean([rng_stats[n]["rate_hz"] for n in names])),
        duration_s=float(np.mean([rng_stats[n]["duration_s"] for n in names])),
        median_interval_s=float(np.median(gaps)), max_interval_s=float(np.max(gaps)),
        clipped_planar=int(sum(rng_stats[n]["clipped_planar"] for n in names)),
        event_displacement_median_m=float(np.median(np.concatenate(disp_all))),
        event_displacement_max_m=float(np.max(np.concatenate(disp_all))),
        first_displacement_over_2m_s=_nanmin([rng_stats[n]["first_displacement_over_2m_s"] for n in names]))
    return rng_stats, usable


def _nanmin(values) -> float:
    """The smallest finite value, NaN when there is none (no warning)."""
    v = np.asarray(values, float)
    v = v[np.isfinite(v)]
    return float(v.min()) if v.size else float("nan")
