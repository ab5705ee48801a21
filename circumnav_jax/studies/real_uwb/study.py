"""The real-uwb study: the noise fit, the variants over VIO-noise seeds, the summary."""

from __future__ import annotations

import os
import re
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.datasets import miluv
from circumnav_jax.experiment import metrics
from circumnav_jax.sim.scenario import Params, Scenario, default_params, validate
from circumnav_jax.studies.output import write_results
from circumnav_jax.studies.real_uwb import noise_fit
from circumnav_jax.studies.real_uwb.data import dense_arrays, prepare, range_statistics, takeoff_time
from circumnav_jax.studies.real_uwb.per_trial import trial
from circumnav_jax.studies.real_uwb.setup import (
    _TABLE_LABELS,
    INIT_PARAMS,
    METHODS,
    PAPER_METHODS,
    SIM_TABLE_I_FALLBACK,
    VARIANTS,
    StudyConfig,
    Variant,
    prior_event_params,
)
from circumnav_jax.studies.relative_localization.setup import PAPER_RMSE

__all__ = ["simulated_table_i", "fitted_event_params", "run", "main_summary"]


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
        if set(table) == set(PAPER_METHODS):
            source = f"{os.path.basename(path)} table (relative-localization, seed 0, 1000 trials)"
        else:
            table = {}
    except OSError:
        table = {}
    return {"values": table or {m: dict(v) for m, v in SIM_TABLE_I_FALLBACK.items()}, "source": source}


def _stack_pairs(per_pair: list):
    """[pair] of {method: EventParams} -> {method: EventParams with a leading pair axis}."""
    return {m: jax.tree_util.tree_map(lambda *a: jnp.stack([jnp.asarray(x) for x in a]), *[d[m] for d in per_pair])
            for m in per_pair[0]}


def fitted_event_params(config: StudyConfig, prior: dict, arrays, times, p_agents, vio_sigma, dtype, names,
                        log=None, k_init: int | None = None):
    """Each pair's noise fitted on the other pairs (leave-one-pair-out; a single pair: on itself),
    every method. Returns ({method: EventParams (P,)}, {"per_pair": {pair: {method: {field: value}}},
    "final_loss": ...})."""
    P = len(names)
    masks = ~np.eye(P, dtype=bool) if P > 1 else np.ones((1, 1), bool)
    key = jax.random.fold_in(jax.random.PRNGKey(config.seed), 1_000_003)  # draws apart from the study's seeds
    keys = jax.vmap(lambda s: jax.random.fold_in(key, s))(jnp.arange(config.fit_seeds))
    noise = (jnp.asarray(vio_sigma, dtype), jnp.asarray(0.0, dtype))
    per_pair = [dict(prior) for _ in range(P)]
    report = {"per_pair": {nm: {} for nm in names}, "final_loss": {}, "initial_loss": {},
              "held_out": "each pair's noise fitted on the other pairs' ranges"}
    for m in METHODS:
        t0 = time.perf_counter()
        fitted, hist, _ = noise_fit.fit_noise(m, prior[m], arrays, times, p_agents, keys, INIT_PARAMS, noise, masks,
                                              steps=config.fit_steps, period=config.period, k_init=k_init)
        for q, nm in enumerate(names):
            per_pair[q][m] = noise_fit.apply_logs(prior[m], {f: jnp.log(jnp.asarray(v[q], dtype))
                                                             for f, v in fitted.items()})
            report["per_pair"][nm][m] = {f: float(v[q]) for f, v in fitted.items()}
        report["initial_loss"][m] = [float(v) for v in hist[0]]
        report["final_loss"][m] = [float(v) for v in hist[-1]]
        if log is not None:
            log(f"real-uwb: noise fit {m}: {config.fit_steps} steps in {time.perf_counter() - t0:.0f} s, "
                f"loss {np.mean(hist[0]):.3f} -> {np.mean(hist[-1]):.3f}")
    return _stack_pairs(per_pair), report


def _variant_inputs(name: str, gauss_sigma: float, vio_sigma: float, dtype, eparams: dict):
    """(Variant, noise (vio_sigma, vio_bias), eparams, dense?) of a variant: its changes to the headline run."""
    ch = VARIANTS[name][1]
    v = Variant(gauss_ranges=np.asarray(ch.get("gauss_ranges", 0.0), dtype),
                lever_on=np.asarray(ch.get("lever_on", 1.0), dtype),
                gauss_sigma=np.asarray(ch.get("gauss_sigma", gauss_sigma), dtype),
                grid_start=np.asarray(ch.get("grid_start", 1.0), dtype))
    noise = (np.asarray(ch.get("vio_sigma", vio_sigma), dtype), np.asarray(ch.get("vio_bias", 0.0), dtype))
    ep = eparams[ch.get("noise", "headline")]
    if ch.get("robust", 1.0) < 0.5:
        ep = {m: e._replace(huber=jnp.full_like(jnp.asarray(e.huber), jnp.inf)) for m, e in ep.items()}
    return v, noise, ep, bool(ch.get("dense", False))


def _run_seeds(fn, key, seeds: int, chunk: int, args, desc: str, log=None):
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
        scal.append({m: ({k: v for k, v in d.items() if k not in ("err_t", "p_hat")} if isinstance(d, dict) else d)
                     for m, d in r.items()})
        if log is not None:
            log(f"real-uwb/{desc}: seeds {min(c0 + chunk, seeds)}/{seeds}")
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *scal), first


def _ci_pair(v):
    return [float(v[1]), float(v[2])]


def _summ(res: dict, names: list) -> dict:
    """Per pair and pooled (equal pair weights) RMSE with 95 % CIs over seeds."""
    out = {"pairs": {}, "pooled": {}}
    for m in METHODS + ("posterior", "vio_only"):
        r = res[m]
        for p, nm in enumerate(names):
            d = out["pairs"].setdefault(nm, {})
            w, ws = metrics.rmse_ci(r["mse"][:, p]), metrics.rmse_ci(r["mse_steady"][:, p])
            d[m] = {"rmse": float(w[0]), "rmse_ci": _ci_pair(w), "rmse_steady": float(ws[0]),
                    "rmse_steady_ci": _ci_pair(ws)}
            if m in METHODS:
                d[m].update(radial_bias_steady=float(np.mean(r["radial_steady"][:, p])),
                            anees_steady=float(np.mean(r["nees_steady"][:, p])),
                            updates=float(np.mean(r["updates"][:, p])), gated=float(np.mean(r["gated"][:, p])))
        w, ws = metrics.rmse_ci(r["mse"].mean(axis=1)), metrics.rmse_ci(r["mse_steady"].mean(axis=1))
        out["pooled"][m] = {"rmse": float(w[0]), "rmse_ci": _ci_pair(w), "rmse_steady": float(ws[0]),
                            "rmse_steady_ci": _ci_pair(ws)}
        if m in METHODS:
            out["pooled"][m].update(radial_bias_steady=float(np.mean(r["radial_steady"])),
                                    anees_steady=float(np.mean(r["nees_steady"])))
    return out


def _ranking(d: dict, key: str) -> list:
    return sorted(METHODS, key=lambda m: d[m][key])


def _log(msg):
    print(msg, file=sys.stderr, flush=True)


def run(config: StudyConfig = StudyConfig(), out_dir: str | None = None, params: Params | None = None,
        figures: bool = True, progress: bool = True) -> dict:
    """Run the study; write results.json, report.md and PNG figures to ``out_dir`` if given.

    Returns the JSON summary: ``rmse`` / ``rmse_steady`` {method: m} pooled over pairs with
    ``rmse_ci`` / ``rmse_steady_ci``, ``dead_reckoning`` {"whole", "steady"}, ``anees``,
    ``pairs`` (per pair), ``variants``, ``noise`` (the fit), ``range_error``,
    ``simulation_table_i``, ``paper_rmse_real_flights``, ``seconds``.
    """
    t_start = time.perf_counter()
    log = _log if progress else None
    params = params or default_params()
    validate(Scenario(), params)  # the array parameters (the Scenario is only a carrier here)
    if config.seeds < 1:
        raise ValueError(f"StudyConfig.seeds must be >= 1, got {config.seeds}")
    exp = miluv.load_experiment(config.data_dir, config.experiment)
    names, arrays, times, p_agents, grid_t = prepare(exp, config.period, config.burn_in_s)
    dtype = np.asarray(params.filt.q).dtype
    vio_sigma = float(params.noise.vio_sigma)

    def to_jax(a):
        return jax.tree_util.tree_map(
            lambda v: jnp.asarray(v, dtype) if np.asarray(v).dtype.kind == "f" else jnp.asarray(v), a)

    dense = dense_arrays(arrays, grid_t, config.period)
    jarr = {False: to_jax(arrays), True: to_jax(dense)}
    # the grid posterior runs over the events any pair has (the rest is padding)
    k_init = {False: int(arrays.ev_valid.sum(axis=1).max()), True: int(dense.ev_valid.sum(axis=1).max())}
    jtimes, jp = jnp.asarray(times, dtype), jnp.asarray(p_agents, dtype)
    rng_stats, usable = range_statistics(exp, names, arrays, config.period, config.outlier_m)
    takeoff = {d: takeoff_time(exp.mocap[d]) for d in exp.drones}
    gauss_sigma = rng_stats["all"]["robust_sigma"]

    prior = prior_event_params(vio_sigma, dtype)
    prior_pp = _stack_pairs([prior] * len(names))
    if config.noise == "prior":
        headline, fit_report = prior_pp, {"source": "prior"}
    elif config.noise == "fitted":
        headline, fit_report = fitted_event_params(config, prior, jarr[False], jtimes, jp, vio_sigma, dtype, names,
                                                   log, k_init[False])
        fit_report["source"] = "fitted (leave-one-pair-out)"
    else:
        headline = _stack_pairs([noise_fit.params_from_json(config.noise, prior)] * len(names))
        fit_report = {"source": f"file {config.noise}"}
    fit_report["prior"] = noise_fit.params_to_json(
        {m: {f: noise_fit._get(prior[m], f) for f in noise_fit.METHOD_FIELDS[m]} for m in METHODS})
    eparams = {"headline": headline, "prior": prior_pp}

    def compiled(k_init):
        return jax.jit(jax.vmap(lambda k, a, tt, pp, ep, nz, var: trial(k, a, tt, pp, ep, INIT_PARAMS, nz, var,
                                                                        config.period, k_init),
                                in_axes=(0, None, None, None, None, None, None)))

    fns = {dense: compiled(k_init[dense]) for dense in (False, True)}
    key = jax.random.PRNGKey(config.seed)
    chunk = max(1, min(config.chunk_size, config.seeds))
    variant_names = list(VARIANTS) if config.variants else ["real"]
    results, firsts = {}, {}
    for vn in variant_names:
        var, nz, ep, dense = _variant_inputs(vn, gauss_sigma, vio_sigma, dtype, eparams)
        # common random numbers: every variant sees the same VIO noise draws
        results[vn], firsts[vn] = _run_seeds(fns[dense], key, config.seeds, chunk, (jarr[dense], jtimes, jp, ep, nz, var),
                                             vn, log)
    head = _summ(results["real"], names)
    seconds = time.perf_counter() - t_start

    sim = simulated_table_i()
    r = results["real"]
    pairs = {}
    for q, nm in enumerate(names):
        d = head["pairs"][nm]
        pairs[nm] = {m: d[m] for m in METHODS + ("posterior", "vio_only")}
        pairs[nm]["rmse"] = {m: d[m]["rmse"] for m in METHODS}
        pairs[nm]["rmse_steady"] = {m: d[m]["rmse_steady"] for m in METHODS}
        pairs[nm]["ranking"] = _ranking(d, "rmse")
        pairs[nm]["ranking_steady"] = _ranking(d, "rmse_steady")
        pairs[nm]["range_error"] = rng_stats[nm]
        pairs[nm]["events"] = rng_stats[nm]["n"]
        st = r["start"][:, q]
        pairs[nm]["start_s"] = float(np.nanmedian(st)) if np.any(np.isfinite(st)) else float("nan")
        pairs[nm]["started_share"] = float(np.mean(np.isfinite(st)))
    pooled = head["pooled"]
    paired = {}
    for a_, b_ in (("kf", "modified_kf"), ("rls", "modified_kf"), ("bias_compensated_kf", "modified_kf"),
                   ("range_ekf", "modified_kf"), ("kf", "range_ekf")):
        for k in ("mse", "mse_steady"):
            paired[f"{a_}_minus_{b_}_{'rmse' if k == 'mse' else 'rmse_steady'}"] = metrics.paired_difference(
                np.sqrt(r[a_][k].mean(axis=1)), np.sqrt(r[b_][k].mean(axis=1)))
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
            "anees": {m: s["pooled"][m]["anees_steady"] for m in METHODS},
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
        "methods": list(METHODS),
        "design": {
            "filter_clock": "VIO clock: one step per sample of the time base (10 Hz grid and the range instants); "
                            "each range taken when it arrives, y and H from the displacement accumulated since "
                            "the pair's previous range; Q, Sigma*_1,2, Sigma_delta scaled by dt / 0.1 s; u = 0",
            "ranges": "calibrated 'range'; planar with the known tag height difference; lever arms in the "
                      "measurement model; Huber weight 2 sigma on range updates; no Algorithm 1",
            "initialisation": "grid posterior over the ranges so far until its major-axis std < "
                              f"{float(INIT_PARAMS.start_std)} m (after >= {int(INIT_PARAMS.min_ranges)} ranges)",
            "noise": fit_report["source"],
            "vio": f"mocap + Brownian VIO noise, std {vio_sigma} m per 0.1 s per axis per drone",
            "evaluation": f"10 Hz grid from the pair's first range; steady = after {config.burn_in_s:g} s",
            "ci": "95 % over VIO-noise seeds only (one real flight: the range errors are fixed)",
        },
        "pairs": pairs,
        "rmse": {m: pooled[m]["rmse"] for m in METHODS},
        "rmse_ci": {m: pooled[m]["rmse_ci"] for m in METHODS},
        "rmse_steady": {m: pooled[m]["rmse_steady"] for m in METHODS},
        "rmse_steady_ci": {m: pooled[m]["rmse_steady_ci"] for m in METHODS},
        "dead_reckoning": {"whole": pooled["vio_only"]["rmse"], "steady": pooled["vio_only"]["rmse_steady"]},
        "dead_reckoning_ci": {"whole": pooled["vio_only"]["rmse_ci"], "steady": pooled["vio_only"]["rmse_steady_ci"]},
        "posterior_only": {"whole": pooled["posterior"]["rmse"], "steady": pooled["posterior"]["rmse_steady"]},
        "radial_bias_steady": {m: pooled[m]["radial_bias_steady"] for m in METHODS},
        "anees": {m: pooled[m]["anees_steady"] for m in METHODS},
        "ranking": _ranking(pooled, "rmse"),
        "ranking_steady": _ranking(pooled, "rmse_steady"),
        "vio_only_rmse": pooled["vio_only"]["rmse"],
        "vio_only_rmse_steady": pooled["vio_only"]["rmse_steady"],
        "paired": paired,
        "variants": variants,
        "noise": fit_report,
        "range_error": rng_stats,
        "gaussian_variant_sigma": gauss_sigma,
        "fixed_period_usable_updates": usable,
        "simulation_table_i": {"source": sim["source"], "rmse": {m: sim_vals[m]["rmse"] for m in PAPER_METHODS},
                               "rmse_steady": {m: sim_vals[m]["rmse_steady"] for m in PAPER_METHODS},
                               "ranking": sorted(PAPER_METHODS, key=lambda m: sim_vals[m]["rmse"]),
                               "ranking_steady": sorted(PAPER_METHODS, key=lambda m: sim_vals[m]["rmse_steady"])},
        "paper_rmse_real_flights": PAPER_RMSE,
        "takeoff_s": max(takeoff.values()),
        "takeoff_s_per_drone": takeoff,
        "seconds": seconds,
    }
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        import circumnav_jax.studies.real_uwb.report as rep

        if figures:
            summary["figures"] = rep.write_figures(out_dir, firsts["real"], names, arrays, grid_t, summary)
        rep.write_report(out_dir, summary)
        summary["seconds_total"] = time.perf_counter() - t_start
        write_results(out_dir, summary, default=float)
    return summary


def main_summary(summary: dict) -> dict:
    """The keys the CLI prints with --json (the full summary minus figure names)."""
    return {k: v for k, v in summary.items() if k != "figures"}
