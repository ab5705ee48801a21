"""The relative-localization study: Table I, the hypotheses and the sensitivity runs, summarised.

Consistency keys: ``anees`` (steady, time-pooled: the mean over trials of each trial's
time-mean NEES), ``anees_ci`` (its 95 % t interval over trials), ``anees_verdict``
("consistent" / "optimistic" / "pessimistic": the interval contains / lies above / lies
below 2), ``instant_coverage`` (share of the recorded steady instants whose per-instant
ANEES lies inside ``anees_bounds``) and ``anees_bounds`` -- chi2(2 M)/M, the bounds of the
per-instant ANEES over the M trials, valid per instant only (see :func:`_consistency`).
"""

from __future__ import annotations

import os
import time

import jax
import numpy as np

from circumnav_jax.experiment import metrics
from circumnav_jax.experiment.montecarlo import compile_trials, default_chunk_size, run_trials
from circumnav_jax.sim.scenario import Params, Scenario, default_params, validate
from circumnav_jax.studies.output import write_results
from circumnav_jax.studies.relative_localization.per_trial import trial
from circumnav_jax.studies.relative_localization.setup import (
    HYPOTHESES,
    HYPOTHESIS_TEXT,
    METHODS,
    PAPER_RMSE,
    SENSITIVITY,
    StudyConfig,
    _all_methods,
)

__all__ = ["run", "main_summary"]


def _consistency(r: dict, first_instant: int) -> dict:
    """Position-NEES consistency of one method (2 dof), after the burn-in.

    Time-pooled: each trial's steady time-mean NEES (``nees_steady``) is one independent
    sample; :func:`metrics.pooled_anees` gives their mean (the steady ANEES) with a t
    interval over trials and the verdict (2 inside / CI above 2: optimistic / below:
    pessimistic). The steps of one trial are correlated, so chi-square bounds for trials x
    steps independent values would be far too narrow (metrics module docstring). Per
    instant: at each recorded instant after the burn-in the M trials' NEES are i.i.d., so
    chi2(2 M)/M bounds hold there; ``instant_coverage`` is the share inside them with its
    binomial tolerance (:func:`metrics.instant_coverage`).
    """
    p = metrics.pooled_anees(r["nees_steady"], 1, 2)
    return {"anees_steady_ci": p["ci"], "anees_verdict": p["verdict"],
            "instant_coverage": metrics.instant_coverage(np.asarray(r["nees_t"])[:, first_instant:], 2)}


def _summaries(res: dict, first_instant: int) -> dict:
    """Monte-Carlo summaries with CIs for every method (``first_instant``: the first recorded
    instant after the burn-in)."""
    s = {}
    for name in _all_methods():
        r = res[name]
        rm, rlo, rhi = metrics.rmse_ci(r["mse"])
        sm_, slo, shi = metrics.rmse_ci(r["mse_steady"])
        rb, rblo, rbhi = metrics.mean_ci(r["radial"])
        rbs, rbslo, rbshi = metrics.mean_ci(r["radial_steady"])
        cm, clo, chi = metrics.mean_ci(r["comp_steady"])
        s[name] = {
            "rmse": float(rm), "rmse_ci": [float(rlo), float(rhi)],
            "rmse_steady": float(sm_), "rmse_steady_ci": [float(slo), float(shi)],
            "radial_bias": float(rb), "radial_bias_ci": [float(rblo), float(rbhi)],
            "radial_bias_steady": float(rbs), "radial_bias_steady_ci": [float(rbslo), float(rbshi)],
            "radial_component_bias_steady": [float(cm[0]), float(clo[0]), float(chi[0])],
            "tangential_component_bias_steady": [float(cm[1]), float(clo[1]), float(chi[1])],
            "anees_steady": float(np.mean(r["nees_steady"])),
            **_consistency(r, first_instant),
            "anis_steady": float(np.mean(r["nis_steady"])),
        }
    return s


def run(config: StudyConfig = StudyConfig(), out_dir: str | None = None, scenario: Scenario | None = None,
        params: Params | None = None, figures: bool = True, figure_data: dict | None = None) -> dict:
    """Run the study; write results.json, report.md and PNG figures to ``out_dir`` if given.

    Returns the JSON summary (see the CLI for its keys). A ``figure_data`` dict is filled with the
    arguments of :func:`report.figures` (the per-trial arrays), so ``report.figures(**figure_data)``
    draws the study's figures without reading its PNGs.
    """
    t0 = time.perf_counter()
    scenario = scenario or Scenario(n_agents=2, n_steps=900, dt=0.1)
    params = params or default_params()
    validate(scenario, params)
    key = jax.random.PRNGKey(config.seed)

    def trial_fn(k, p):  # one function object: every run below reuses its compilation
        return trial(k, p, scenario)

    nh = min(config.hypothesis_trials, config.trials)
    chunk = config.chunk_size or default_chunk_size(nh)
    compiled = compile_trials(trial_fn, 1, chunk)
    res = run_trials(trial_fn, key, config.trials, params, compiled=compiled, desc="relative-localization",
                     progress=config.progress)
    # recorded instant j is step (j + 1) record_every; "steady" steps are those after burn_in_steps
    first_instant = scenario.burn_in_steps // scenario.record_every
    summ = _summaries(res, first_instant)
    anees_bounds = metrics.chi2_mean_bounds(2, config.trials)  # per instant (the ANEES-vs-time figure)
    paired = {
        "modified_kf_minus_kf_rmse_steady": metrics.paired_difference(
            np.sqrt(res["modified_kf"]["mse_steady"]), np.sqrt(res["kf"]["mse_steady"])),
        "bias_compensated_kf_minus_modified_kf_rmse_steady": metrics.paired_difference(
            np.sqrt(res["bias_compensated_kf"]["mse_steady"]), np.sqrt(res["modified_kf"]["mse_steady"])),
        "rls_minus_modified_kf_rmse_steady": metrics.paired_difference(
            np.sqrt(res["rls"]["mse_steady"]), np.sqrt(res["modified_kf"]["mse_steady"])),
        "abs_radial_modified_kf_minus_kf_steady": metrics.paired_difference(
            np.abs(res["modified_kf"]["radial_steady"]), np.abs(res["kf"]["radial_steady"])),
    }
    rb_kf = summ["kf"]["radial_bias_steady"]
    rb_mod = summ["modified_kf"]["radial_bias_steady"]
    radial_cut = 1.0 - abs(rb_mod) / abs(rb_kf) if rb_kf != 0 else float("nan")

    # hypotheses: same scenario, same compiled function (only array parameters change)
    hyp = {}
    for hname, changes in HYPOTHESES.items():
        hp = params._replace(noise=params.noise._replace(
            **{k: np.asarray(v, np.asarray(params.noise.vio_sigma).dtype) for k, v in changes.items()}))
        r = run_trials(trial_fn, jax.random.fold_in(key, 10_000 + len(hyp)), nh, hp, compiled=compiled, desc=hname,
                       progress=config.progress)
        hs = _summaries(r, first_instant)
        ranking = sorted(METHODS, key=lambda m: hs[m]["rmse_steady"])
        hyp[hname] = {
            "description": HYPOTHESIS_TEXT[hname], "trials": nh,
            "rmse_steady": {m: hs[m]["rmse_steady"] for m in METHODS},
            "rmse_steady_ci": {m: hs[m]["rmse_steady_ci"] for m in METHODS},
            "radial_bias_steady": {m: hs[m]["radial_bias_steady"] for m in METHODS},
            "anees": {m: hs[m]["anees_steady"] for m in METHODS},
            "anees_ci": {m: hs[m]["anees_steady_ci"] for m in METHODS},
            "anees_verdict": {m: hs[m]["anees_verdict"] for m in METHODS},
            "ranking_steady": ranking,
            "rls_minus_modified_kf_rmse_steady": metrics.paired_difference(
                np.sqrt(r["rls"]["mse_steady"]), np.sqrt(r["modified_kf"]["mse_steady"])),
        }
    seconds = time.perf_counter() - t0

    summary = {
        "study": "relative-localization",
        "trials": int(config.trials),
        "seed": int(config.seed),
        "dtype": str(np.asarray(params.filt.q).dtype),
        "burn_in_s": scenario.burn_in_s,
        "rmse": {m: summ[m]["rmse"] for m in METHODS},
        "rmse_ci": {m: summ[m]["rmse_ci"] for m in METHODS},
        "rmse_steady": {m: summ[m]["rmse_steady"] for m in METHODS},
        "rmse_steady_ci": {m: summ[m]["rmse_steady_ci"] for m in METHODS},
        "radial_bias": {m: summ[m]["radial_bias"] for m in METHODS},
        "radial_bias_steady": {m: summ[m]["radial_bias_steady"] for m in METHODS},
        "radial_bias_steady_ci": {m: summ[m]["radial_bias_steady_ci"] for m in METHODS},
        "anees": {m: summ[m]["anees_steady"] for m in METHODS},
        "anees_ci": {m: summ[m]["anees_steady_ci"] for m in METHODS},
        "anees_verdict": {m: summ[m]["anees_verdict"] for m in METHODS},
        "instant_coverage": {m: summ[m]["instant_coverage"] for m in METHODS},
        "anees_bounds": list(anees_bounds),
        "anis": {m: summ[m]["anis_steady"] for m in METHODS},
        "ranking_steady": sorted(METHODS, key=lambda m: summ[m]["rmse_steady"]),
        "paired": paired,
        "radial_bias_cut_modified_vs_kf": radial_cut,
        "sensitivity": {k: {kk: summ[k][kk] for kk in ("rmse_steady", "rmse_steady_ci", "radial_bias_steady",
                                                        "anees_steady", "anees_steady_ci", "anees_verdict")}
                        for k in SENSITIVITY},
        "methods_detail": summ,
        "hypotheses": hyp,
        "paper_rmse_real_flights": PAPER_RMSE,
        "uwb": {"rejected_per_trial": float(np.mean(res["uwb"]["rejected"])),
                "resets_per_trial": float(np.mean(res["uwb"]["resets"])),
                "range_rmse_after_alg1": float(np.sqrt(np.mean(res["uwb"]["d_err"] ** 2)))},
        "seconds": seconds,
    }
    example = {"truth": res["truth"]["p_t"][0], **{m: res[m]["p_hat_t"][0] for m in METHODS}}
    data = dict(res=res, example=example, scenario=scenario, anees_bounds=anees_bounds, hyp=hyp)
    if figure_data is not None:
        figure_data.update(data)
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        if figures:
            import circumnav_jax.studies.relative_localization.report as rep

            summary["figures"] = rep.write_figures(out_dir, **data)
            rep.write_report(out_dir, summary, scenario)
        summary["seconds_total"] = time.perf_counter() - t0
        write_results(out_dir, summary)
    return summary


def main_summary(summary: dict) -> dict:
    """The keys the CLI prints with --json (the full summary minus bulky detail)."""
    drop = {"methods_detail", "figures"}
    return {k: v for k, v in summary.items() if k not in drop}
