"""The dkf-occlusion study: runs both variants and the sensitivity runs and summarises them with paired statistics.

Consistency keys (per variant, and for all steps at the top level): ``anees`` (time-pooled
ratio estimate; also ``anees_visible`` / ``anees_occluded``), ``anees_ci`` (its 95 % t
interval over trials), ``anees_verdict`` ("consistent" / "optimistic" / "pessimistic": the
interval contains / lies above / lies below 2), ``consistent`` (verdict == "consistent"),
``consistency`` (all three phases), ``instant_coverage`` (per-instant ANEES coverage per
quadrotor and phase) and ``anees_bounds`` -- the chi2(2 M)/M bounds of ONE quadrotor's
per-instant ANEES over the M trials, valid per instant only, never for the pooled
``anees`` (see consistency.py).
"""

from __future__ import annotations

import os
import time

import jax
import numpy as np

from circumnav_jax.experiment import metrics
from circumnav_jax.experiment.montecarlo import compile_trials, default_chunk_size, run_trials
from circumnav_jax.sim.scenario import Params, Scenario, default_params, validate
from circumnav_jax.studies.dkf_occlusion import consistency
from circumnav_jax.studies.dkf_occlusion.per_trial import trial
from circumnav_jax.studies.dkf_occlusion.setup import (
    ALL,
    DIAGNOSTICS,
    METHODS,
    SINCE_BINS,
    VARIANTS,
    StudyConfig,
    _sensitivity_settings,
    default_scenario,
    dkf_params,
    variant_params,
)
from circumnav_jax.studies.output import write_results

__all__ = ["run", "main_summary"]


def _paired(a, b):
    """Paired difference, or None with fewer than two paired trials (e.g. no occlusions)."""
    return metrics.paired_difference(a, b) if np.size(a) >= 2 else None


def _variant_summary(res: dict, trials: int, n_agents: int, scenario: Scenario) -> dict:
    """Per-variant summary: RMSE with CIs, ANEES and their consistency (consistency.py),
    the filters' modes and the measurement diagnostics, and paired differences."""
    dg = res["diag"]
    s = {"rmse_visible": {}, "rmse_visible_ci": {}, "rmse_occluded": {}, "rmse_occluded_ci": {},
         "rmse_visible_per_quad": {}, "rmse_occluded_per_quad": {},
         "anees": {}, "anees_visible": {}, "anees_occluded": {}, "rmse_since_occlusion": {},
         "rmse_since_occlusion_ci": {}}
    n_vis, n_occ, n_after = dg["n_vis"].sum(1), dg["n_occ"].sum(1), dg["n_after"].sum(1)
    has_occ = n_occ > 0
    for m in ALL:
        r = res[m]
        mv = r["sse_vis"].sum(1) / np.maximum(n_vis, 1)
        mo = r["sse_occ"].sum(1)[has_occ] / n_occ[has_occ]  # trials without an occlusion have no occluded RMSE
        v, vlo, vhi = metrics.rmse_ci(mv)
        o, olo, ohi = metrics.rmse_ci(mo) if mo.size else (np.nan, np.nan, np.nan)
        s["rmse_visible"][m], s["rmse_visible_ci"][m] = float(v), [float(vlo), float(vhi)]
        s["rmse_occluded"][m], s["rmse_occluded_ci"][m] = float(o), [float(olo), float(ohi)]
        s["rmse_visible_per_quad"][m] = [float(x) for x in np.sqrt(r["sse_vis"].sum(0) / np.maximum(dg["n_vis"].sum(0), 1))]
        s["rmse_occluded_per_quad"][m] = [float(x) for x in np.sqrt(r["sse_occ"].sum(0) / np.maximum(dg["n_occ"].sum(0), 1))]
        s["anees"][m] = float(r["nees_sum"].sum() / n_after.sum())
        s["anees_visible"][m] = float(r["nees_vis"].sum() / n_vis.sum())
        s["anees_occluded"][m] = float(r["nees_occ"].sum() / n_occ.sum()) if n_occ.sum() else float("nan")
        # error vs time since the occlusion began: pooled RMSE per bin and a CI over trials
        tot = dg["n_since"].sum(0)
        s["rmse_since_occlusion"][m] = [float(x) for x in np.where(
            tot > 0, np.sqrt(r["sse_since"].sum(0) / np.maximum(tot, 1)), np.nan)]
        ci = []
        for b in range(SINCE_BINS):
            have = dg["n_since"][:, b] > 0
            if have.sum() >= 2:
                _, lo, hi = metrics.rmse_ci(r["sse_since"][have, b] / dg["n_since"][have, b])
                ci.append([float(lo), float(hi)])
            else:
                ci.append([float("nan"), float("nan")])
        s["rmse_since_occlusion_ci"][m] = ci
    # consistency: CIs over trials for the time-pooled ANEES, per-instant bounds and coverage
    s.update(consistency.summary(res, scenario.burn_in_steps, scenario.record_every))
    s["since_occlusion_steps"] = [int(x) for x in dg["n_since"].sum(0)]
    s["indirect_share"] = float(dg["n_indirect"].sum() / n_after.sum())
    s["indirect_share_of_occluded"] = float(dg["n_indirect"].sum() / max(n_occ.sum(), 1))
    s["consensus_only_share"] = float(dg["n_consensus_only"].sum() / n_after.sum())
    s["predict_only_share"] = float(dg["n_predict_only"].sum() / n_after.sum())
    s["occluded_share"] = float(n_occ.sum() / n_after.sum())
    s["occlusions_per_quad_per_trial"] = float(dg["n_onsets"].sum() / (trials * n_agents))
    s["mean_occlusion_s"] = float(n_occ.sum() * 0.1 / max(dg["n_onsets"].sum(), 1))
    s["relative_filter_rmse"] = float(np.sqrt(dg["rel_sse"].sum() / n_after.sum()))
    s["direct_measurement_rmse"] = float(np.sqrt(dg["q_sse"].sum() / n_vis.sum()))
    s["indirect_measurement_rmse"] = float(np.sqrt(dg["zind_sse"].sum() / max(dg["n_zind"].sum(), 1)))
    rv = {m: np.sqrt(res[m]["sse_vis"].sum(1) / np.maximum(n_vis, 1)) for m in ALL}
    ro = {m: np.sqrt(res[m]["sse_occ"].sum(1)[has_occ] / n_occ[has_occ]) for m in ALL}
    s["paired"] = {
        "visible_event_minus_always": metrics.paired_difference(rv["event_dkf"], rv["always_fuse_dkf"]),
        "visible_event_minus_always_true_rel": metrics.paired_difference(
            rv["event_dkf_true_rel"], rv["always_fuse_dkf_true_rel"]),
        "occluded_event_minus_always": _paired(ro["event_dkf"], ro["always_fuse_dkf"]),
        "occluded_local_over_event_ratio": float(np.float64(s["rmse_occluded"]["local_kf"])
                                                 / np.float64(s["rmse_occluded"]["event_dkf"])),
        "occluded_event_minus_ci": _paired(ro["event_dkf"], ro["ci_dkf"]),
        "occluded_event_minus_centralized": _paired(ro["event_dkf"], ro["centralized_kf"]),
        "visible_event_minus_centralized": metrics.paired_difference(rv["event_dkf"], rv["centralized_kf"]),
    }
    return s


def run(config: StudyConfig = StudyConfig(), out_dir: str | None = None, scenario: Scenario | None = None,
        params: Params | None = None, figures: bool = True) -> dict:
    """Run both variants; write results.json, report.md and PNG figures to ``out_dir`` if given."""
    t0 = time.perf_counter()
    scenario = scenario or default_scenario()
    params = params or default_params()
    validate(scenario, params)
    dkfp = dkf_params(params, scenario.dt)
    key = jax.random.PRNGKey(config.seed)

    def trial_fn(k, p, ol, dp):
        return trial(k, p, ol, dp, scenario)

    # chunks of 100: the sensitivity reruns (100 trials) then waste nothing, and larger
    # chunks run no faster on CPU
    chunk = config.chunk_size or default_chunk_size(min(config.trials, 100))
    compiled = compile_trials(trial_fn, 3, chunk)
    results, raw = {}, {}
    for i, variant in enumerate(VARIANTS):
        ol = variant_params(variant, scenario, params)
        res = run_trials(trial_fn, jax.random.fold_in(key, i), config.trials, params, ol, dkfp, compiled=compiled,
                         desc=f"dkf-occlusion/{variant}", progress=config.progress)
        results[variant] = _variant_summary(res, config.trials, scenario.n_agents, scenario)
        raw[variant] = res
    if config.sensitivity_trials > 0:
        ns = min(config.sensitivity_trials, config.trials)
        ol = variant_params("walking", scenario, params)
        sens = {}
        for j, (name, dp) in enumerate(_sensitivity_settings(dkfp).items()):
            r = run_trials(trial_fn, jax.random.fold_in(key, 100 + j), ns, params, ol, dp, compiled=compiled,
                           desc=f"sensitivity/{name}", progress=config.progress)
            v = _variant_summary(r, ns, scenario.n_agents, scenario)
            sens[name] = {"trials": ns, "epsilon": float(dp.epsilon), "dkf_q": [float(x) for x in dp.q],
                          **{k: v[k] for k in ("rmse_visible", "rmse_occluded", "anees", "anees_ci", "anees_verdict")}}
        results["walking"]["sensitivity"] = sens
    seconds = time.perf_counter() - t0
    st, wk = results["still"], results["walking"]
    pv = st["paired"]["visible_event_minus_always"]
    summary = {
        "study": "dkf-occlusion",
        "trials": int(config.trials),
        "seed": int(config.seed),
        "dtype": str(np.asarray(params.filt.q).dtype),
        "burn_in_s": scenario.burn_in_s,
        "duration_s": scenario.n_steps * scenario.dt,
        "methods": list(METHODS),
        "diagnostics": list(DIAGNOSTICS),
        "dkf_q": [float(x) for x in dkfp.q], "epsilon": float(dkfp.epsilon),
        "rmse_visible": {m: st["rmse_visible"][m] for m in ALL},
        "rmse_occluded": {m: st["rmse_occluded"][m] for m in ALL},
        "anees": {m: st["anees"][m] for m in ALL},
        "anees_ci": st["anees_ci"],
        "anees_verdict": st["anees_verdict"],
        "anees_bounds": st["anees_bounds"],
        "indirect_share": st["indirect_share"],
        "walking": {k: wk[k] for k in ("rmse_visible", "rmse_occluded", "anees", "anees_ci", "anees_verdict",
                                       "anees_bounds", "indirect_share")},
        "visible_diff_event_minus_always": {"mean": pv["mean"], "ci": pv["ci"], "p_value": pv["p_value"]},
        "local_over_event_occluded_walking": wk["paired"]["occluded_local_over_event_ratio"],
        "variants": results,
        "seconds": seconds,
    }
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        if figures:
            import circumnav_jax.studies.dkf_occlusion.report as rep

            summary["figures"] = rep.write_figures(out_dir, raw, results, scenario)
            rep.write_report(out_dir, summary, scenario)
        summary["seconds_total"] = time.perf_counter() - t0
        write_results(out_dir, summary)
    return summary


def main_summary(summary: dict) -> dict:
    """The keys the CLI prints with --json (the per-variant detail minus per-bin curves)."""
    out = {k: v for k, v in summary.items() if k not in {"figures", "variants"}}
    out["variants"] = {v: {k: x for k, x in d.items() if not k.startswith("rmse_since")}
                       for v, d in summary["variants"].items()}
    return out
