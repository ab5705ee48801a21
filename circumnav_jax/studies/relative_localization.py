"""Study ``relative-localization``: the paper's Table I and Fig. 5 in simulation (Sec. V-A).

Two quadrotors on a 2 m circle about the origin, symmetric, 30 s a revolution, 90 s;
filters with Q = 0.0002 I, Sigma* = diag(0.025, 0.002, 0.002), Sigma_delta = diag(0.002,
0.002), xhat_0 = 0, P_0 = I, a = 0.05 (DESIGN.md). All methods run on the same simulated
measurements of each trial (common random numbers) and are compared with paired
statistics. "Steady" metrics exclude one revolution (30 s) of burn-in.

The bias-compensated KF subtracts the displacement noise explicitly, so it is run with
Sigma_delta calibrated to the simulated VIO noise (2 vio_sigma^2 per axis for the
difference of two quadrotors); its run with the paper's Sigma_delta, and the modified KF
with the calibrated one, are reported as sensitivity rows.

Two hypotheses for why RLS can beat the KFs in simulation but not in the paper's real
flights are tested by re-running the study with (H1) time-correlated UWB errors and (H2)
VIO velocity bias.
"""

from __future__ import annotations

import json
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.experiment import metrics
from circumnav_jax.experiment.montecarlo import compile_trials, default_chunk_size, run_trials
from circumnav_jax.estimation.filter_registry import make_filter, run_filter
from circumnav_jax.sim.scenario import Params, Scenario, default_params, validate
from circumnav_jax.sim.two_quadrotor import simulate_circle_pair

__all__ = ["METHODS", "PAPER_RMSE", "StudyConfig", "trial", "run", "main_summary"]

METHODS = ("rls", "kf", "modified_kf", "bias_compensated_kf")
SENSITIVITY = {
    # extra rows: (filter, which Sigma_delta)
    "bias_compensated_kf_paper_sigma": ("bias_compensated_kf", "paper"),
    "modified_kf_calibrated_sigma": ("modified_kf", "calibrated"),
}
LABELS = {
    "rls": "RLS", "kf": "KF", "modified_kf": "modified KF (paper)",
    "bias_compensated_kf": "bias-compensated KF",
    "bias_compensated_kf_paper_sigma": "bias-compensated KF, paper Sigma_delta",
    "modified_kf_calibrated_sigma": "modified KF, calibrated Sigma_delta",
}
PAPER_RMSE = {"rls": 0.63, "kf": 0.43, "modified_kf": 0.22}
HYPOTHESES = {
    "h1_correlated_uwb": dict(uwb_bias_sigma=0.10, uwb_bias_tau=2.0),
    "h2_vio_bias": dict(vio_bias=0.02),
    "h3_vio_bias_strong": dict(vio_bias=0.05),
}
HYPOTHESIS_TEXT = {
    "h1_correlated_uwb": "time-correlated UWB error (Ornstein-Uhlenbeck, sigma 0.10 m, tau 2 s, per link)",
    "h2_vio_bias": "VIO velocity bias (N(0, 0.02 m/s) per axis, per quadrotor and trial)",
    "h3_vio_bias_strong": "stronger VIO velocity bias (N(0, 0.05 m/s) per axis, per quadrotor and trial)",
}
HYPOTHESIS_SHORT = {"h1_correlated_uwb": "H1: correlated UWB", "h2_vio_bias": "H2: VIO bias 0.02 m/s",
                    "h3_vio_bias_strong": "H3: VIO bias 0.05 m/s"}


class StudyConfig(NamedTuple):
    trials: int = 1000
    seed: int = 0
    hypothesis_trials: int = 200
    chunk_size: int | None = None
    progress: bool | None = None  # tqdm over chunks; default: only when stderr is a terminal


def _all_methods():
    return METHODS + tuple(SENSITIVITY)


def method_filter_params(params: Params) -> dict:
    """Per-method RelFilterParams: the paper's, except Sigma_delta where stated."""
    calibrated = jnp.full(2, 2.0 * params.noise.vio_sigma ** 2, jnp.asarray(params.filt.q).dtype)
    out = {}
    for name in METHODS:
        out[name] = params.filt._replace(sigma_delta=calibrated) if name == "bias_compensated_kf" else params.filt
    for name, (_, which) in SENSITIVITY.items():
        out[name] = params.filt._replace(sigma_delta=calibrated) if which == "calibrated" else params.filt
    return out


def trial(key, params: Params, scenario: Scenario):
    """One trial: simulate, run every method, reduce to per-trial summaries and a coarse time grid."""
    tr = simulate_circle_pair(key, scenario, params)
    burn = scenario.burn_in_steps
    every = scenario.record_every
    fparams = method_filter_params(params)
    truth = (tr.p_ij,)
    out = {}
    for name in _all_methods():
        base = SENSITIVITY[name][0] if name in SENSITIVITY else name
        filt = make_filter(base, scenario.dt)

        def record(state, info, ex):
            (p,) = ex
            ph = state.x[:2]
            return (metrics.squared_error(ph, p), metrics.radial_error(ph, p),
                    metrics.error_components(ph, p), metrics.nees_2d(ph, p, state.P[:2, :2]),
                    info.nis, info.updated, ph)

        _, (e2, rad, comp, nees, nis, upd, ph) = run_filter(filt, fparams[name], tr.inputs, record, truth)
        steady = slice(burn, None)
        updf = upd.astype(e2.dtype)
        out[name] = dict(
            mse=jnp.mean(e2), mse_steady=jnp.mean(e2[steady]),
            radial=jnp.mean(rad), radial_steady=jnp.mean(rad[steady]),
            comp_steady=jnp.mean(comp[steady], axis=0),
            nees_steady=jnp.mean(nees[steady]),
            nis_steady=jnp.sum(nis[steady] * updf[steady]) / jnp.maximum(jnp.sum(updf[steady]), 1.0),
            err_t=jnp.sqrt(e2[every - 1::every]), rad_t=rad[every - 1::every], nees_t=nees[every - 1::every],
            p_hat_t=ph[every - 1::every],
        )
    out["uwb"] = dict(rejected=jnp.sum(tr.uwb.rejected), resets=jnp.sum(tr.uwb.resets),
                      d_err=jnp.sqrt(jnp.mean((tr.inputs.d[1:] - tr.d_true[1:]) ** 2)))
    out["truth"] = dict(p_t=tr.p_ij[every - 1::every])
    return out


def _summaries(res: dict) -> dict:
    """Monte-Carlo summaries with CIs for every method."""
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
            "anis_steady": float(np.mean(r["nis_steady"])),
        }
    return s


def run(config: StudyConfig = StudyConfig(), out_dir: str | None = None, scenario: Scenario | None = None,
        params: Params | None = None, figures: bool = True) -> dict:
    """Run the study; write results.json, report.md and PNG figures to ``out_dir`` if given.

    Returns the JSON summary (see the CLI for its keys).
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
    summ = _summaries(res)
    anees_bounds = metrics.chi2_mean_bounds(2, config.trials)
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
        hs = _summaries(r)
        ranking = sorted(METHODS, key=lambda m: hs[m]["rmse_steady"])
        hyp[hname] = {
            "description": HYPOTHESIS_TEXT[hname], "trials": nh,
            "rmse_steady": {m: hs[m]["rmse_steady"] for m in METHODS},
            "rmse_steady_ci": {m: hs[m]["rmse_steady_ci"] for m in METHODS},
            "radial_bias_steady": {m: hs[m]["radial_bias_steady"] for m in METHODS},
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
        "anees_bounds": list(anees_bounds),
        "anis": {m: summ[m]["anis_steady"] for m in METHODS},
        "ranking_steady": sorted(METHODS, key=lambda m: summ[m]["rmse_steady"]),
        "paired": paired,
        "radial_bias_cut_modified_vs_kf": radial_cut,
        "sensitivity": {k: {kk: summ[k][kk] for kk in ("rmse_steady", "rmse_steady_ci", "radial_bias_steady")}
                        for k in SENSITIVITY},
        "methods_detail": summ,
        "hypotheses": hyp,
        "paper_rmse_real_flights": PAPER_RMSE,
        "uwb": {"rejected_per_trial": float(np.mean(res["uwb"]["rejected"])),
                "resets_per_trial": float(np.mean(res["uwb"]["resets"])),
                "range_rmse_after_alg1": float(np.sqrt(np.mean(res["uwb"]["d_err"] ** 2)))},
        "seconds": seconds,
    }
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        if figures:
            from circumnav_jax.studies import relative_localization_report as rep

            example = {"truth": res["truth"]["p_t"][0], **{m: res[m]["p_hat_t"][0] for m in METHODS}}
            summary["figures"] = rep.write_figures(out_dir, res, example, scenario, anees_bounds, hyp)
            rep.write_report(out_dir, summary, scenario)
        summary["seconds_total"] = time.perf_counter() - t0
        with open(os.path.join(out_dir, "results.json"), "w") as f:
            json.dump(summary, f, indent=2)
    return summary


def main_summary(summary: dict) -> dict:
    """The keys the CLI prints with --json (the full summary minus bulky detail)."""
    drop = {"methods_detail", "figures"}
    return {k: v for k, v in summary.items() if k not in drop}
