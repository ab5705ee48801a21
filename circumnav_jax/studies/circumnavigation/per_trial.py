"""One trial of the circumnavigation study: the closed loop and its per-trial metrics, reduced inside the loop."""

from __future__ import annotations

import jax.numpy as jnp

from circumnav_jax.experiment import metrics
from circumnav_jax.sim.closed_loop import ClosedLoopParams, simulate_closed_loop
from circumnav_jax.sim.scenario import Params, Scenario
from circumnav_jax.studies.circumnavigation.setup import DKF, HOLD_S, REFORM_TOL_DEG, STEADY_S

__all__ = ["trial"]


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
