"""The circumnavigation study: runs the trials (3 slots with and without a failure, N = 2..8) and summarises them."""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import numpy as np

from circumnav_jax.experiment import metrics
from circumnav_jax.experiment.montecarlo import compile_trials, run_trials
from circumnav_jax.sim.scenario import Params, Scenario, default_params, validate
from circumnav_jax.studies.circumnavigation.per_trial import trial
from circumnav_jax.studies.circumnavigation.setup import (
    DKF,
    N_SLOTS,
    STEADY_S,
    StudyConfig,
    default_scenario,
    scenario_params,
)
from circumnav_jax.studies.output import write_results

__all__ = ["run", "main_summary"]


def _summary(res: dict, has_failure: bool) -> dict:
    radius = metrics.rmse_ci(res["radius_rms"] ** 2)
    target = metrics.rmse_ci(res["target_mse"])
    spacing = metrics.mean_ci(res["spacing_mean"])
    reform = res["reform"]
    fin = np.isfinite(reform)
    success = (reform <= STEADY_S) & (res["min_sep"] > 0.5) & (res["radius_rms"] < 0.35) & (np.sqrt(res["target_mse"]) < 0.5) & res["finite"]
    n = len(reform)
    p = success.mean()
    p_ci = metrics.proportion_ci(int(success.sum()), n)  # exact: the Wald interval collapses at n of n
    return {
        "trials": int(n),
        "radius_rms": float(radius[0]), "radius_rms_ci": [float(radius[1]), float(radius[2])],
        "spacing_err_deg": float(spacing[0]), "spacing_err_deg_ci": [float(spacing[1]), float(spacing[2])],
        "spacing_tail_max_deg_median": float(np.median(res["spacing_tail_max"])),
        "reform_seconds": float(np.median(reform[fin])) if fin.any() else float("inf"),
        "reform_seconds_p95": float(np.percentile(reform[fin], 95)) if fin.any() else float("inf"),
        "reform_within_30s_share": float(np.mean(reform <= STEADY_S)),
        "target_rmse": float(target[0]), "target_rmse_ci": [float(target[1]), float(target[2])],
        "target_anees": float(np.mean(res["target_nees"])),
        "min_separation": float(np.min(res["min_sep"])),
        "min_separation_median": float(np.median(res["min_sep"])),
        "control_effort": float(np.mean(res["effort"])),
        "u1_max": float(np.max(res["u1_max"])),
        "success_rate": float(p), "success_rate_ci": list(p_ci),
    }


def run(config: StudyConfig = StudyConfig(), out_dir: str | None = None, scenario: Scenario | None = None,
        params: Params | None = None, figures: bool = True, adjust=None) -> dict:
    """Run the study; ``adjust(params, cl) -> (params, cl)`` changes every run's arguments
    (e.g. :func:`circumnav_jax.agent.tuned_file.apply_tuned` with a tuned-parameter file)."""
    t0 = time.perf_counter()
    adjust = adjust or (lambda p, c: (p, c))
    params = params or default_params()
    sc3 = scenario or default_scenario(3)
    if sc3.n_agents != 3:
        raise ValueError(f"the circumnavigation study's scenario has 3 agent slots, got n_agents={sc3.n_agents}")
    sc8 = dataclasses.replace(sc3, n_agents=N_SLOTS)  # the N = 2..8 runs
    validate(sc3, params)
    if config.dkf not in DKF:
        raise ValueError(f"unknown target filter {config.dkf!r}; choose from {list(DKF)}")
    key = jax.random.PRNGKey(config.seed)
    dtype = np.asarray(params.traj.radius).dtype

    chunk = config.chunk_size or max(2, -(-min(config.per_n_trials, config.trials) // 2) * 2)

    def trial3(k, p, c):
        return trial(k, p, c, sc3, config.dkf)

    def trial8(k, p, c):
        return trial(k, p, c, sc8, config.dkf)

    runs, raw = {}, {}
    compiled = compile_trials(trial3, 2, chunk, batched=True)
    for i, (name, fail_slot) in enumerate((("failure", 1), ("no_failure", None))):
        p_run, cl = adjust(params, scenario_params(3, fail_slot, params, dtype, n_slots=3))
        res = run_trials(trial3, jax.random.fold_in(key, i), config.trials, p_run, cl, compiled=compiled,
                         desc=f"circumnavigation/{name}", progress=config.progress)
        runs[name] = _summary(res, fail_slot is not None)
        raw[name] = res
    per_n = {}
    if config.per_n_trials > 0:
        compiled8 = compile_trials(trial8, 2, chunk, batched=True)
        for n_present in range(2, N_SLOTS + 1):
            p_run, cl = adjust(params, scenario_params(n_present, None, params, dtype))
            res = run_trials(trial8, jax.random.fold_in(key, 100 + n_present), config.per_n_trials, p_run, cl,
                             compiled=compiled8, desc=f"circumnavigation/N={n_present}", progress=config.progress)
            per_n[str(n_present)] = _summary(res, False)
            raw[f"n{n_present}"] = res
    seconds = time.perf_counter() - t0
    f = runs["failure"]
    main_params, main_cl = adjust(params, scenario_params(3, 1, params, dtype, 3))
    summary = {
        "study": "circumnavigation", "trials": int(config.trials), "seed": int(config.seed),
        "dtype": str(dtype), "target_filter": config.dkf,
        "control": {k: float(v) for k, v in main_cl.control._asdict().items()},
        "filter_a": float(main_params.filt.a),
        **{k: f[k] for k in ("radius_rms", "spacing_err_deg", "reform_seconds", "target_rmse", "min_separation",
                             "success_rate", "control_effort")},
        "failure": f, "no_failure": runs["no_failure"], "per_n": per_n,
        "seconds": seconds,
    }
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        if figures:
            import circumnav_jax.studies.circumnavigation.report as rep

            summary["figures"] = rep.write_figures(out_dir, raw, sc3)
            rep.write_report(out_dir, summary)
        summary["seconds_total"] = time.perf_counter() - t0
        write_results(out_dir, summary)
    return summary


def main_summary(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k != "figures"}
