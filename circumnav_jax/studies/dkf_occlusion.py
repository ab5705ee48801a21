"""Study ``dkf-occlusion``: target estimation under occlusion (paper Sec. V-B, Fig. 7) in simulation.

Two quadrotors circumnavigate the target (2 m, 30 s a revolution, opposite each other,
yaw pointing the camera at the target). A box (1.4 m x 0.2 m, 0.9 m from the target)
hides the target from one quadrotor at a time, for about 7 s a revolution each. Two
variants share one compiled function:

* ``still``: a stationary target (the paper's indoor experiment);
* ``walking``: the target walks at 0.5 m/s and turns by 90 deg (alternately left and
  right, over 2 s) in the middle of every occlusion, while one quadrotor cannot see it;
  the box is carried with the target so the occlusion geometry is the same.

Every agent runs Algorithm 1 and the paper's modified KF to its neighbour on the simulated
UWB/VIO, and the target filters on its stereo measurement and the neighbour's messages:

* ``event_dkf`` -- the paper's event-triggered DKF, literally (eq:direct_measure ... eq:updateDKF);
* ``always_fuse_dkf`` -- neighbours' indirect measurements fused at every step;
* ``ci_dkf`` -- the paper's trigger with covariance intersection for the indirect measurement and
  the consensus (this project's consistent variant);
* ``local_kf`` -- own measurements only;
* ``centralized_kf`` -- the oracle with every quadrotor's true position (the lower bound);
* diagnostics ``event_dkf_true_rel`` and ``always_fuse_dkf_true_rel``: the same filters fed
  the *true* relative state (covariance 1e-4 I) instead of the relative filter's estimate,
  which isolates what the relative-localization error costs.

All target filters use the same Q_i0, matched to the simulated disturbances (DESIGN.md:
0.2 m/s^2 per quadrotor, 0.05 m/s^2 target jitter, velocity entries dt^2 (0.2^2 + 0.05^2),
position entries 1e-5); epsilon = 0.5 (the paper gives only 0 < epsilon < 1). Neither is
tuned to favour any method. Metrics exclude 30 s of burn-in (the relative filters start at
xhat_0 = 0, as in the paper, and converge in about a revolution).
"""

from __future__ import annotations

import json
import os
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.estimation import centralized_kf
from circumnav_jax.experiment import metrics
from circumnav_jax.estimation.network_estimation import relative_inputs, relative_step, target_step
from circumnav_jax.estimation.event_triggered_dkf import (MODE_CONSENSUS_ONLY, MODE_INDIRECT, MODE_PREDICT_ONLY, DkfParams, DkfState,
                                   always_fuse_dkf, ci_dkf, event_triggered_dkf, local_kf)
from circumnav_jax.experiment.montecarlo import compile_trials, default_chunk_size, run_trials
from circumnav_jax.sim.open_loop import (OpenLoopParams, default_open_loop_params, link_table, neighbour_table,
                                    simulate_open_loop)
from circumnav_jax.estimation.relative_kf import modified_kf
from circumnav_jax.sim.scenario import Params, Scenario, default_params, validate

__all__ = ["METHODS", "DIAGNOSTICS", "StudyConfig", "default_scenario", "variant_params", "dkf_params",
           "occlusion_centres", "trial", "run", "main_summary"]

METHODS = ("event_dkf", "always_fuse_dkf", "ci_dkf", "local_kf", "centralized_kf")
DIAGNOSTICS = ("event_dkf_true_rel", "always_fuse_dkf_true_rel")
ALL = METHODS + DIAGNOSTICS
LABELS = {"event_dkf": "event-triggered DKF (paper)", "always_fuse_dkf": "always-fuse DKF",
          "ci_dkf": "event-triggered DKF + covariance intersection", "local_kf": "local KF",
          "centralized_kf": "centralized oracle KF",
          "event_dkf_true_rel": "event-triggered DKF, true relative state",
          "always_fuse_dkf_true_rel": "always-fuse DKF, true relative state"}
FACTORIES = {"event_dkf": event_triggered_dkf, "always_fuse_dkf": always_fuse_dkf, "ci_dkf": ci_dkf,
             "local_kf": local_kf}
GROUPS = {"event_dkf": ("event_dkf", "event_dkf_true_rel"), "always_fuse_dkf": ("always_fuse_dkf", "always_fuse_dkf_true_rel"),
          "ci_dkf": ("ci_dkf",), "local_kf": ("local_kf",)}
VARIANTS = ("still", "walking")
BOX = (0.9, 0.0, 0.1, 0.7, 0.0)  # centre offset from the target (x, y), half-length, half-width, angle
EPSILON = 0.5
SINCE_BIN_S = 0.5
SINCE_BINS = 24  # 0 .. 12 s after the occlusion began (last bin: 11.5 s and later)
TRUE_REL_VAR = 1e-4


class StudyConfig(NamedTuple):
    trials: int = 500
    seed: int = 0
    chunk_size: int | None = None
    progress: bool | None = None
    sensitivity_trials: int = 100  # walking-target reruns with other epsilon / Q_i0 (0: skip)


def default_scenario() -> Scenario:
    return Scenario(n_agents=2, n_steps=1200, dt=0.1, burn_in_s=30.0, record_every=2)


def occlusion_centres(phase0, period, box_angle, t_end):
    """Times at which each quadrotor is straight behind the box (bearing from the target =
    box direction), sorted: the centres of the occluded intervals for the nominal circle."""
    w = 2.0 * np.pi / period
    out = []
    for ph in np.atleast_1d(phase0):
        t = np.mod(box_angle - ph, 2 * np.pi) / w
        while t < t_end:
            out.append(t)
            t += period
    return np.sort(np.array(out))


def dkf_params(params: Params, dt: float, jitter: float = 0.05) -> DkfParams:
    """Q_i0 matched to the simulated disturbances, epsilon = 0.5 (module docstring)."""
    dtype = np.asarray(params.traj.radius).dtype
    qv = dt * dt * (float(params.noise.accel_sigma) ** 2 + jitter ** 2)
    return DkfParams(q=np.array([1e-5, 1e-5, qv, qv], dtype), epsilon=np.asarray(EPSILON, dtype))


def variant_params(variant: str, scenario: Scenario, params: Params) -> OpenLoopParams:
    """The open-loop parameters of the ``still`` or ``walking`` variant."""
    dtype = np.asarray(params.traj.radius).dtype
    ol = default_open_loop_params(scenario.n_agents, dtype)
    t_end = scenario.n_steps * scenario.dt
    turns = occlusion_centres(ol.phase0, float(params.traj.period), BOX[4], t_end).astype(dtype)
    boxes = np.array([BOX], dtype)
    ol = ol._replace(occluders=ol.occluders._replace(boxes=boxes), occluders_follow=np.asarray(1.0, dtype))
    if variant == "still":
        tgt = ol.target._replace(speed=np.asarray(0.0, dtype), jitter=np.asarray(0.0, dtype), turn_times=turns)
    elif variant == "walking":
        tgt = ol.target._replace(speed=np.asarray(0.5, dtype), jitter=np.asarray(0.05, dtype), turn_times=turns)
    else:
        raise ValueError(f"unknown variant {variant!r}; choose from {VARIANTS}")
    return ol._replace(target=tgt)


def _sensitivity_settings(dkfp: DkfParams) -> dict:
    """Other epsilon and position entries of Q_i0 (the paper gives neither)."""
    dtype = np.asarray(dkfp.q).dtype
    out = {f"epsilon {e}": dkfp._replace(epsilon=np.asarray(e, dtype)) for e in (0.1, 0.9)}
    for qp in (0.0, 1e-3):
        q = np.array(dkfp.q, dtype)
        q[:2] = qp
        out[f"Q position {qp:g}"] = dkfp._replace(q=q)
    return out


def _since_occlusion(visible):
    """Consecutive hidden steps ending at each step (1 at the first hidden step), 0 when visible; (T, N)."""
    def body(c, v):
        c = jnp.where(v, 0, c + 1)
        return c, c
    _, out = jax.lax.scan(body, jnp.zeros(visible.shape[1], jnp.int32), visible)
    return out


def trial(key, params: Params, ol: OpenLoopParams, dkfp: DkfParams, scenario: Scenario):
    """One trial: simulate, run every method in the loop, reduce to per-trial sums and a coarse series."""
    tr = simulate_open_loop(key, scenario, params, ol)
    dt, N = scenario.dt, scenario.n_agents
    dtype = tr.x_quads.dtype
    nbr = neighbour_table(N)
    _, link_of = link_table(N)
    relf = modified_kf(dt)
    rel0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (N, N - 1) + a.shape), relf.init(params.filt))
    link_ok = jnp.ones((N, N - 1), bool)

    # initial target estimates from the first stereo measurement (velocity unknown)
    vis0 = tr.visible0
    s2 = tr.R_q0[:, 0, 0]
    x0 = jnp.where(vis0[:, None], jnp.concatenate([jnp.nan_to_num(tr.q0), jnp.zeros((N, 2), dtype)], -1), 0.0)
    pvar = jnp.where(vis0, s2, 25.0)
    P0 = jax.vmap(lambda a: jnp.diag(jnp.stack([a, a, 0.25, 0.25])))(pvar)
    dkf0 = {m: DkfState(x0, P0) for members in GROUPS.values() for m in members}
    seen0 = jnp.argmax(vis0)
    c_x0 = jnp.concatenate([tr.x0_quads[seen0, :2] - jnp.nan_to_num(tr.q0[seen0]), jnp.zeros(2, dtype)])
    cen0 = centralized_kf.init(c_x0, jnp.diag(jnp.stack([s2[seen0], s2[seen0], 0.25, 0.25])))
    filters = {m: FACTORIES[m](dt) for m in GROUPS}
    eye4 = jnp.eye(4, dtype=dtype)

    def body(carry, xs):
        rel, dk, cen = carry
        d, delta, u_prev, q, Rq, xq, xt = xs
        rel, _ = relative_step(relf, rel, relative_inputs(d, link_of, nbr, delta, u_prev), params.filt)
        x_rel_true = xq[:, None, :] - xq[nbr]
        P_rel_true = jnp.broadcast_to(TRUE_REL_VAR * eye4, (N, N - 1, 4, 4))
        x_i0 = xq - xt[None]
        new_dk, rec, modes = {}, {}, None
        for base, members in GROUPS.items():
            # a filter and its true-relative-state diagnostic: one vmapped call (compiled once)
            rx = jnp.stack([x_rel_true if m.endswith("_true_rel") else rel.x for m in members])
            rP = jnp.stack([P_rel_true if m.endswith("_true_rel") else rel.P for m in members])
            st0 = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[dk[m] for m in members])
            st, info, _ = jax.vmap(
                lambda s_, rx_, rP_, f=filters[base]: target_step(f, s_, q, Rq, u_prev, rx_, rP_, nbr, link_ok, dkfp)
            )(st0, rx, rP)
            for g, m in enumerate(members):
                sm = jax.tree_util.tree_map(lambda a, g=g: a[g], st)
                new_dk[m] = sm
                e = sm.x[:, :2] - x_i0[:, :2]
                rec[m] = (jnp.sum(e * e, -1), metrics.nees_2d(sm.x[:, :2], x_i0[:, :2], sm.P[:, :2, :2]))
                if m == "event_dkf":
                    modes = info.mode[g]
        cen, _ = centralized_kf.step(cen, q, Rq, xq[:, :2], dkfp.q, dt)
        e = cen.x[:2] - xt[:2]
        e2 = jnp.full((N,), jnp.sum(e * e))
        rec["centralized_kf"] = (e2, jnp.full((N,), metrics.nees_2d(cen.x[:2], xt[:2], cen.P[:2, :2])))
        # diagnostics: relative-filter error and the indirect measurement z^j = q_j0 + phat_ij
        rel_err = rel.x[..., :2] - x_rel_true[..., :2]
        z_ind = q[nbr] + rel.x[..., :2]  # (N, N-1, 2), NaN where j does not see
        z_err = jnp.sum((z_ind - x_i0[:, None, :2]) ** 2, -1)
        q_err = jnp.sum((q - x_i0[:, :2]) ** 2, -1)  # NaN when not visible
        diag = (jnp.sum(rel_err ** 2, -1)[:, 0], z_err[:, 0], q_err, modes)
        return (rel, new_dk, cen), (rec, diag)

    xs = (tr.d, tr.delta, tr.u_prev, tr.q, tr.R_q, tr.x_quads, tr.x_target)
    _, (rec, (rel_e2, zind_e2, q_e2, modes)) = jax.lax.scan(body, (rel0, dkf0, cen0), xs)

    T = scenario.n_steps
    after = (jnp.arange(1, T + 1) > scenario.burn_in_steps)[:, None]  # (T, 1)
    vis = tr.visible
    occ = ~vis
    wv = (vis & after).astype(dtype)
    wo = (occ & after).astype(dtype)
    wa = jnp.broadcast_to(after, vis.shape).astype(dtype)
    since = _since_occlusion(vis)
    bins = jnp.clip((since - 1) * dt // SINCE_BIN_S, 0, SINCE_BINS - 1).astype(jnp.int32)
    onehot = jax.nn.one_hot(bins, SINCE_BINS, dtype=dtype) * wo[..., None]  # (T, N, B)
    every = scenario.record_every
    out = {}
    for m in ALL:
        e2, nees = rec[m]
        out[m] = dict(
            sse_vis=jnp.sum(e2 * wv, 0), sse_occ=jnp.sum(e2 * wo, 0),
            nees_sum=jnp.sum(nees * wa, 0), nees_vis=jnp.sum(nees * wv, 0), nees_occ=jnp.sum(nees * wo, 0),
            sse_since=jnp.einsum("tn,tnb->b", e2, onehot),
            err_t=jnp.sqrt(e2[every - 1::every]).astype(jnp.float32),
        )
    j_sees = vis[:, nbr[:, 0]]  # the (first) neighbour sees the target
    w_ind = (occ & j_sees & after).astype(dtype)
    out["diag"] = dict(
        n_vis=jnp.sum(wv, 0), n_occ=jnp.sum(wo, 0), n_after=jnp.sum(wa, 0), n_since=jnp.sum(onehot, (0, 1)),
        n_onsets=jnp.sum((since == 1) & after, 0),
        n_indirect=jnp.sum((modes == MODE_INDIRECT) * wa, 0),
        n_consensus_only=jnp.sum((modes == MODE_CONSENSUS_ONLY) * wa, 0),
        n_predict_only=jnp.sum((modes == MODE_PREDICT_ONLY) * wa, 0),
        rel_sse=jnp.sum(rel_e2 * wa, 0),
        zind_sse=jnp.sum(jnp.where(w_ind > 0, zind_e2, 0.0), 0), n_zind=jnp.sum(w_ind, 0),
        q_sse=jnp.sum(jnp.where(wv > 0, q_e2, 0.0), 0),
        meas_err_t=jnp.sqrt(q_e2[every - 1::every]).astype(jnp.float32),
        visible_t=vis[every - 1::every],
    )
    return out


def _paired(a, b):
    """Paired difference, or None with fewer than two paired trials (e.g. no occlusions)."""
    return metrics.paired_difference(a, b) if np.size(a) >= 2 else None


def _variant_summary(res: dict, trials: int, n_agents: int) -> dict:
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
    s["anees_bounds"] = list(metrics.chi2_mean_bounds(2, trials * n_agents))
    s["since_occlusion_steps"] = [int(x) for x in dg["n_since"].sum(0)]
    s["consistent"] = {m: bool(s["anees_bounds"][0] <= s["anees"][m] <= s["anees_bounds"][1]) for m in ALL}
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
        results[variant] = _variant_summary(res, config.trials, scenario.n_agents)
        raw[variant] = res
    if config.sensitivity_trials > 0:
        ns = min(config.sensitivity_trials, config.trials)
        ol = variant_params("walking", scenario, params)
        sens = {}
        for j, (name, dp) in enumerate(_sensitivity_settings(dkfp).items()):
            r = run_trials(trial_fn, jax.random.fold_in(key, 100 + j), ns, params, ol, dp, compiled=compiled,
                           desc=f"sensitivity/{name}", progress=config.progress)
            v = _variant_summary(r, ns, scenario.n_agents)
            sens[name] = {"trials": ns, "epsilon": float(dp.epsilon), "dkf_q": [float(x) for x in dp.q],
                          **{k: v[k] for k in ("rmse_visible", "rmse_occluded", "anees")}}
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
        "anees_bounds": st["anees_bounds"],
        "indirect_share": st["indirect_share"],
        "walking": {k: wk[k] for k in ("rmse_visible", "rmse_occluded", "anees", "anees_bounds", "indirect_share")},
        "visible_diff_event_minus_always": {"mean": pv["mean"], "ci": pv["ci"], "p_value": pv["p_value"]},
        "local_over_event_occluded_walking": wk["paired"]["occluded_local_over_event_ratio"],
        "variants": results,
        "seconds": seconds,
    }
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
        if figures:
            from circumnav_jax.studies import dkf_occlusion_report as rep

            summary["figures"] = rep.write_figures(out_dir, raw, results, scenario)
            rep.write_report(out_dir, summary, scenario)
        summary["seconds_total"] = time.perf_counter() - t0
        with open(os.path.join(out_dir, "results.json"), "w") as f:
            json.dump(summary, f, indent=2)
    return summary


def main_summary(summary: dict) -> dict:
    """The keys the CLI prints with --json (the per-variant detail minus per-bin curves)."""
    out = {k: v for k, v in summary.items() if k not in {"figures", "variants"}}
    out["variants"] = {v: {k: x for k, x in d.items() if not k.startswith("rmse_since")}
                       for v, d in summary["variants"].items()}
    return out
