"""Study ``circumnavigation``: the closed loop with a walking target and a failure (paper Sec. V-C, Fig. 8).

Three quadrotors circumnavigate a target that walks at 0.5 m/s from right to left along a
piecewise-linear path past occluders (circles: trees, posts); radius 3 m (DESIGN.md,
outdoors), 30 s a revolution. At t2 = 60 s one quadrotor fails (stops sending and leaves
the formation's plane); the other two detect it by a 1 s message timeout, re-derive N and G
and must end on opposite sides. Every agent runs the loop of
:mod:`circumnav_jax.sim.closed_loop` on its own sensors and its neighbours' messages.

Two compiled functions: 3 agent slots for the main scenario and the same without a failure,
8 slots for N = 2..8 without a failure (absent slots have fail_time <= 0).

Metrics (truth side, live quadrotors, 95 % CIs over trials):
* radius error RMS: ||p_i - p_0|| - rho over steps after 30 s of formation;
* spacing error: per step, the largest |gap - 360/N| between angularly adjacent live
  quadrotors about the target (deg); reported as its mean over the steady steps (after 30 s,
  excluding the 30 s after the failure);
* re-formation time: seconds after the failure until the spacing error stays below 10 deg
  for at least 10 s;
* target-estimate RMSE: ||phat_i0 - p_i0|| after 30 s;
* minimum inter-agent distance (all steps, live pairs); control effort: mean ||u||^2;
* success: formed (spacing error below 10 deg for 10 s) within 30 s of the failure (without a
  failure: of the start), minimum separation above 0.5 m, radius RMS below 0.35 m and
  target RMSE below 0.5 m in that trial.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.experiment import metrics
from circumnav_jax.sim import visibility
from circumnav_jax.sim.closed_loop import ClosedLoopParams, TargetPath, default_closed_loop_params, simulate_closed_loop
from circumnav_jax.estimation.event_triggered_dkf import ci_dkf, event_triggered_dkf
from circumnav_jax.experiment.montecarlo import compile_trials, run_trials
from circumnav_jax.sim.scenario import Params, Scenario, default_params, validate

__all__ = ["StudyConfig", "default_scenario", "scenario_params", "trial", "run", "main_summary"]

N_SLOTS = 8
T_FAIL = 60.0
STEADY_S = 30.0
REFORM_TOL_DEG = 10.0
HOLD_S = 10.0
WAYPOINTS = np.array([[25.0, 0.0], [8.0, 4.0], [-8.0, -4.0], [-25.0, 0.0]])
OCCLUDERS = np.array([[15.0, 3.5, 0.6], [3.0, 1.0, 0.5], [-4.0, -4.5, 0.7], [-14.0, -1.0, 0.5]])
DKF = {"event_dkf": event_triggered_dkf, "ci_dkf": ci_dkf}


class StudyConfig(NamedTuple):
    trials: int = 200
    seed: int = 0
    per_n_trials: int = 24
    dkf: str = "ci_dkf"
    chunk_size: int | None = None
    progress: bool | None = None


def default_scenario(n_slots: int = N_SLOTS) -> Scenario:
    return Scenario(n_agents=n_slots, n_steps=1200, dt=0.1, burn_in_s=STEADY_S, record_every=5)


def scenario_params(n_present: int, fail_slot: int | None, params: Params, dtype=np.float64,
                    n_slots: int = N_SLOTS) -> ClosedLoopParams:
    """n_present quadrotors spread over half a circle, the walking target, the occluders,
    slot ``fail_slot`` failing at T_FAIL (None: no failure)."""
    cl = default_closed_loop_params(n_slots, 0.1, dtype, accel_sigma=float(params.noise.accel_sigma))
    fail = np.full(n_slots, -1.0)
    fail[:n_present] = np.inf
    if fail_slot is not None:
        fail[fail_slot] = T_FAIL
    ang = np.full(n_slots, 0.0)
    ang[:n_present] = np.linspace(-np.pi / 2, np.pi / 2, n_present) if n_present > 1 else 0.0
    return cl._replace(
        path=TargetPath(waypoints=WAYPOINTS.astype(dtype), speed=np.asarray(0.5, dtype),
                        jitter=np.asarray(0.05, dtype), kp=np.asarray(1.0, dtype), kv=np.asarray(2.0, dtype)),
        occluders=visibility.Occluders(circles=OCCLUDERS.astype(dtype), boxes=np.zeros((0, 5), dtype)),
        fail_time=fail.astype(dtype), init_angle=(ang + np.pi).astype(dtype))


def _spacing_error_deg(rel, live):
    """Largest |gap - 360/N| (deg) between angularly adjacent live agents (rel: (N, 2))."""
    ang = jnp.where(live, jnp.mod(jnp.arctan2(rel[:, 1], rel[:, 0]), 2 * jnp.pi), jnp.inf)
    a = jnp.sort(ang)
    n = jnp.sum(live)
    idx = jnp.arange(a.shape[0])
    nxt = jnp.where(idx + 1 < n, jnp.roll(a, -1), a[0] + 2 * jnp.pi)
    gaps = jnp.where(idx < n, nxt - a, 2 * jnp.pi / jnp.maximum(n, 1))
    return jnp.degrees(jnp.max(jnp.abs(gaps - 2 * jnp.pi / jnp.maximum(n, 1))))


def trial(key, params: Params, cl: ClosedLoopParams, scenario: Scenario, dkf_name: str):
    """The study's metrics of one trial (``key``) or of a batch of trials (keys (B,): run with
    the trials as the fast axis; every output then has a leading B), reduced inside the loop
    (streaming: memory does not grow with the horizon) plus coarse series every
    ``scenario.record_every`` steps for the figures."""
    dt, T = scenario.dt, scenario.n_steps
    dtype = jnp.asarray(params.traj.radius).dtype
    every = scenario.record_every
    fail = jnp.asarray(cl.fail_time)
    t_fail = jnp.min(jnp.where(fail > 0, fail, jnp.inf))
    has_fail = jnp.isfinite(t_fail)
    t0 = jnp.where(has_fail, t_fail, 0.0)
    hold = int(round(HOLD_S / dt))
    rho = cl.control.rho
    big = jnp.asarray(jnp.inf, dtype)

    def per_step(v):
        live = v.alive
        rel = v.x_quads[:, :2] - v.x_target[None, :2]
        r_err = jnp.sqrt(jnp.sum(rel * rel, -1)) - rho
        est = jnp.sum((v.p_i0_hat - rel) ** 2, -1)
        return live, rel, r_err, est, _spacing_error_deg(rel, live)

    def update(acc, v, k):
        live, rel, r_err, est, spacing = per_step(v)
        t = (k + 1) * dt
        after = t >= STEADY_S
        steady = after & ~(has_fail & (t >= t_fail) & (t < t_fail + STEADY_S))
        w = (live & after).astype(dtype)
        dp = v.x_quads[:, None, :2] - v.x_quads[None, :, :2]
        dist = jnp.sqrt(jnp.sum(dp * dp, -1))
        pair_live = live[:, None] & live[None, :] & ~jnp.eye(live.shape[0], dtype=bool)
        ok = spacing < REFORM_TOL_DEG
        run = jnp.where(ok, acc["run"] + 1, 0)
        t_start = (k - hold + 2) * dt  # time of the step that began the last `hold` ok steps
        found = jnp.isinf(acc["reform"]) & (run >= hold) & (t_start > t0)
        return dict(
            sum_w=acc["sum_w"] + jnp.sum(w), sum_r2=acc["sum_r2"] + jnp.sum(r_err ** 2 * w),
            sum_est=acc["sum_est"] + jnp.sum(est * w),
            sum_nees=acc["sum_nees"] + jnp.sum(metrics.nees_2d(v.p_i0_hat, rel, v.P_i0) * w),
            sum_u2=acc["sum_u2"] + jnp.sum(jnp.sum(v.u * v.u, -1) * w),
            n_steady=acc["n_steady"] + steady.astype(dtype), sum_spacing=acc["sum_spacing"] + spacing * steady,
            tail_max=jnp.maximum(acc["tail_max"], jnp.where(t > T * dt - HOLD_S, spacing, 0.0)),
            min_sep=jnp.minimum(acc["min_sep"], jnp.min(jnp.where(pair_live, dist, jnp.inf))),
            u1_max=jnp.maximum(acc["u1_max"], jnp.max(jnp.where(live, jnp.sqrt(jnp.sum(v.u1 ** 2, -1)), 0.0))),
            finite=acc["finite"] & jnp.all(jnp.isfinite(jnp.where(live[:, None], v.p_i0_hat, 0.0))),
            run=run, reform=jnp.where(found, t_start - t0, acc["reform"]))

    zero = jnp.zeros((), dtype)
    acc0 = dict(sum_w=zero, sum_r2=zero, sum_est=zero, sum_nees=zero, sum_u2=zero, n_steady=zero, sum_spacing=zero,
                tail_max=zero, min_sep=big, u1_max=zero, finite=jnp.ones((), bool), run=jnp.zeros((), jnp.int32),
                reform=big)

    def record(v):
        live, rel, r_err, est, spacing = per_step(v)
        n = jnp.maximum(jnp.sum(live), 1)
        return dict(spacing_t=spacing.astype(jnp.float32),
                    radius_t=jnp.sqrt(jnp.sum(jnp.where(live, r_err ** 2, 0.0)) / n).astype(jnp.float32),
                    est_t=jnp.sqrt(jnp.sum(jnp.where(live, est, 0.0)) / n).astype(jnp.float32),
                    xy_t=v.x_quads[:, :2].astype(jnp.float32), target_t=v.x_target[:2].astype(jnp.float32),
                    alive_t=live)

    acc, rec = simulate_closed_loop(key, scenario, params, cl, dkf_filter=DKF[dkf_name](dt), reduce=(acc0, update),
                                    record=record, record_every=every)
    nw = jnp.maximum(acc["sum_w"], 1.0)
    return dict(radius_rms=jnp.sqrt(acc["sum_r2"] / nw),
                spacing_mean=acc["sum_spacing"] / jnp.maximum(acc["n_steady"], 1.0),
                spacing_tail_max=acc["tail_max"], reform=acc["reform"], target_mse=acc["sum_est"] / nw,
                target_nees=acc["sum_nees"] / nw, min_sep=acc["min_sep"], effort=acc["sum_u2"] / nw,
                u1_max=acc["u1_max"], finite=acc["finite"], **rec)


def _summary(res: dict, has_failure: bool) -> dict:
    radius = metrics.rmse_ci(res["radius_rms"] ** 2)
    target = metrics.rmse_ci(res["target_mse"])
    spacing = metrics.mean_ci(res["spacing_mean"])
    reform = res["reform"]
    fin = np.isfinite(reform)
    success = (reform <= STEADY_S) & (res["min_sep"] > 0.5) & (res["radius_rms"] < 0.35) & (np.sqrt(res["target_mse"]) < 0.5) & res["finite"]
    n = len(reform)
    p = success.mean()
    se = np.sqrt(max(p * (1 - p), 1e-12) / n)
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
        "success_rate": float(p), "success_rate_ci": [float(max(0.0, p - 1.96 * se)), float(min(1.0, p + 1.96 * se))],
    }


def run(config: StudyConfig = StudyConfig(), out_dir: str | None = None, scenario: Scenario | None = None,
        params: Params | None = None, figures: bool = True, adjust=None) -> dict:
    """Run the study; ``adjust(params, cl) -> (params, cl)`` changes every run's arguments
    (e.g. :func:`circumnav_jax.experiment.tuning.apply_tuned` with a tuned-parameter file)."""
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
            from circumnav_jax.studies import circumnavigation_report as rep

            summary["figures"] = rep.write_figures(out_dir, raw, sc3)
            rep.write_report(out_dir, summary)
        summary["seconds_total"] = time.perf_counter() - t0
        with open(os.path.join(out_dir, "results.json"), "w") as fh:
            json.dump(summary, fh, indent=2)
    return summary


def main_summary(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k != "figures"}
