"""One trial of the dkf-occlusion study: the open-loop run through every target filter and its per-trial sums."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from circumnav_jax.estimation import centralized_kf
from circumnav_jax.estimation.event_triggered_dkf import (
    MODE_CONSENSUS_ONLY,
    MODE_INDIRECT,
    MODE_PREDICT_ONLY,
    DkfParams,
    DkfState,
)
from circumnav_jax.estimation.network_estimation import relative_inputs, relative_step, target_step
from circumnav_jax.estimation.relative_kf import modified_kf
from circumnav_jax.experiment import metrics
from circumnav_jax.sim.open_loop import OpenLoopParams, simulate_open_loop
from circumnav_jax.agent.topology import link_table, neighbour_table
from circumnav_jax.sim.scenario import Params, Scenario
from circumnav_jax.studies.dkf_occlusion.setup import ALL, FACTORIES, GROUPS, SINCE_BIN_S, SINCE_BINS, TRUE_REL_VAR

__all__ = ["trial"]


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
            nees_t=nees[every - 1::every].astype(jnp.float32),  # per-instant consistency (consistency.py)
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
