"""The real-uwb study: runs the variants over VIO-noise seeds and summarises them."""

from __future__ import annotations

import os
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.datasets import miluv
from circumnav_jax.experiment import metrics
from circumnav_jax.sim.scenario import Params, Scenario, default_params, validate
from circumnav_jax.studies.output import write_results
from circumnav_jax.studies.real_uwb.data import (
    dense_arrays,
    fixed_period_usable_updates,
    prepare,
    range_error_stats,
    takeoff_time,
)
from circumnav_jax.studies.real_uwb.per_trial import trial
from circumnav_jax.studies.real_uwb.setup import (
    _TABLE_LABELS,
    LEVER_ESTIMATE,
    RHO_MIN,
    SIM_TABLE_I_FALLBACK,
    VARIANTS,
    StudyConfig,
    Variant,
)
from circumnav_jax.studies.relative_localization.setup import METHODS, PAPER_RMSE

__all__ = ["simulated_table_i", "run", "main_summary"]


def simulated_table_i(readme: str | None = None) -> dict:
    """The relative-localization study's Table I (seed 0, 1000 trials), read from the table of
    ``docs/results.md`` (or the Markdown file ``readme``) if present, else
    :data:`SIM_TABLE_I_FALLBACK`. Nothing is run."""
    path = readme or str(miluv.repository_root() / "docs" / "results.md")
    table, source = {}, "SIM_TABLE_I_FALLBACK (docs/results.md table, seed 0, 1000 trials)"
    try:
        with open(path) as f:
            text = f.read()
        for line in text.splitlines():
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if len(cells) >= 4 and cells[0] in _TABLE_LABELS and re.fullmatch(r"[\d.]+", cells[2] or "x") \
                    and re.fullmatch(r"[\d.]+", cells[3] or "x"):
                table.setdefault(_TABLE_LABELS[cells[0]], {"rmse": float(cells[2]), "rmse_steady": float(cells[3])})
        if set(table) == set(METHODS):
            source = f"{os.path.basename(path)} table (relative-localization, seed 0, 1000 trials)"
        else:
            table = {}
    except OSError:
        table = {}
    return {"values": table or {m: dict(v) for m, v in SIM_TABLE_I_FALLBACK.items()}, "source": source}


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
            import circumnav_jax.studies.real_uwb.report as rep

            summary["figures"] = rep.write_figures(out_dir, firsts["real"], names, arrays, grid_t, summary)
        import circumnav_jax.studies.real_uwb.report as rep

        rep.write_report(out_dir, summary)
        summary["seconds_total"] = time.perf_counter() - t_start
        write_results(out_dir, summary, default=float)
    return summary


def main_summary(summary: dict) -> dict:
    """The keys the CLI prints with --json (the full summary minus figure names)."""
    return {k: v for k, v in summary.items() if k != "figures"}
