"""Event-triggered distributed Kalman filter for the target (paper Sec. IV-B).

Agent i estimates x_i0 = x_i - x_0 = [p_i - p_0, v_i - v_0] (eq:relative_dynamic_uav_target)
with u_i0 = u_i. One step, written for one agent (vmap over agents and trials):

1. prediction eq:predictDKF (every agent predicts, then the priors are exchanged);
2. measurement eq:measrement_model_target: the direct stereo measurement q_i0
   (eq:direct_measure) when i sees the target; otherwise the average of the indirect
   measurements z^j = q_j0 + phat_ij (eq:indirect_measure) over the neighbours j that see
   it, with covariance (1/|O|^2) sum_j (Sigma^j_j0,q + C P^+_ij C');
3. update eq:updateDKF in information form, with the epsilon-weighted consensus on the
   indirect priors xbar^j_i0 = xbar^j_j0 + xhat_ij (eq:indirect_estimate),
   P^j_i0 = P^-_j0 + P^+_ij.

``mode`` selects the paper's filter or a baseline with the same interface:
  "event"  -- the paper: direct if visible, else indirect (the trigger), plus consensus;
  "always" -- always-fuse: own direct (if visible) and every visible neighbour's indirect
              measurement fused as independent measurements, plus consensus;
  "local"  -- local KF: own direct measurement only, no neighbours, no consensus;
  "ci"     -- the paper's trigger, fused consistently: the own direct measurement by a Kalman
              update, an indirect measurement (whose relative-filter error is correlated in
              time, so repeated Kalman updates would count it again every step) and the
              neighbours' indirect priors by covariance intersection (fast-CI weights
              proportional to 1 / tr P), which stays consistent whatever the unknown
              correlations between the agents' estimates.
When no usable measurement and no neighbour prior exist the step predicts only and says
so in ``Info.mode`` (DESIGN pitfall 6). A NaN measurement counts as not visible; a
neighbour whose message is missing (mask False or non-finite) is left out of every sum.

The network step (all agents, message exchange) is
:func:`circumnav_jax.cooperative_estimation.target_step`; the centralized oracle is in
:mod:`circumnav_jax.centralized_kf`; the ``dkf-occlusion`` study measures all of them.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp

from .smallmat import inv2_array, inv4_array

__all__ = ["DkfParams", "DkfState", "DkfNeighbours", "DkfInputs", "DkfInfo", "TargetFilter",
           "MODE_DIRECT", "MODE_INDIRECT", "MODE_CONSENSUS_ONLY", "MODE_PREDICT_ONLY",
           "predict", "event_triggered_dkf", "always_fuse_dkf", "ci_dkf", "local_kf"]

MODE_DIRECT = 0
"""The agent's own stereo measurement was used."""
MODE_INDIRECT = 1
"""Not visible to i: the average of visible neighbours' indirect measurements was used."""
MODE_CONSENSUS_ONLY = 2
"""No measurement anywhere; only the consensus on neighbours' priors moved the estimate."""
MODE_PREDICT_ONLY = 3
"""Nothing to fuse (no measurement, no neighbour message): prediction only."""


class DkfParams(NamedTuple):
    """q: diagonal of Q_i0 (4,); epsilon: consensus gain in (0, 1)."""

    q: jnp.ndarray
    epsilon: jnp.ndarray


class DkfState(NamedTuple):
    """x: posterior xhat^i_i0 (4,); P: P^+_i0 (4, 4)."""

    x: jnp.ndarray
    P: jnp.ndarray


class DkfNeighbours(NamedTuple):
    """What agent i has about each other agent j (leading axis: neighbours, padded).

    mask: j is a neighbour whose message arrived this step.
    q: q_j0 (2,) as measured by j, NaN when j does not see the target.
    R_q: Sigma^j_j0,q (2, 2).
    x_prior, P_prior: j's prior xbar^j_j0 (4,) and P^-_j0 (4, 4) of this step.
    x_rel, P_rel: i's relative-filter estimate xhat_ij (4,) and P^+_ij (4, 4).
    """

    mask: jnp.ndarray
    q: jnp.ndarray
    R_q: jnp.ndarray
    x_prior: jnp.ndarray
    P_prior: jnp.ndarray
    x_rel: jnp.ndarray
    P_rel: jnp.ndarray


class DkfInputs(NamedTuple):
    """q: own q_i0 (2,) (NaN when not visible); R_q: Sigma^i_i0,q (2, 2); u_prev: u_i,k-1 (2,)."""

    q: jnp.ndarray
    R_q: jnp.ndarray
    u_prev: jnp.ndarray


class DkfInfo(NamedTuple):
    """mode: MODE_*; n_indirect: visible neighbours used; innovation z - C xbar (2,), S (2, 2), nis."""

    mode: jnp.ndarray
    n_indirect: jnp.ndarray
    innovation: jnp.ndarray
    S: jnp.ndarray
    nis: jnp.ndarray


class TargetFilter(NamedTuple):
    """init(x0, P0) -> DkfState; predict(state, u_prev, params) -> prior DkfState;
    update(prior, inputs, neighbours, params) -> (DkfState, DkfInfo);
    step = update(predict(...)) for callers that already hold the neighbours' priors."""

    init: Callable
    predict: Callable
    update: Callable
    step: Callable
    name: str


def _A(dt, dtype):
    I, Z = jnp.eye(2, dtype=dtype), jnp.zeros((2, 2), dtype)
    return jnp.block([[I, dt * I], [Z, I]])


def predict(state: DkfState, u_prev, params: DkfParams, dt: float) -> DkfState:
    """eq:predictDKF: xbar = A xhat + B u_i0, P^- = A P^+ A' + Q_i0 (u_i0 = u_i); a
    non-finite u is replaced by 0."""
    dtype = state.x.dtype
    A = _A(dt, dtype)
    u = jnp.where(jnp.all(jnp.isfinite(u_prev)), u_prev, 0.0)
    x = A @ state.x + jnp.concatenate([jnp.zeros(2, dtype), dt * u])
    P = A @ state.P @ A.T + jnp.diag(jnp.asarray(params.q, dtype))
    return DkfState(x, 0.5 * (P + P.T))


def _sanitize_neighbours(nb: DkfNeighbours):
    ok = nb.mask & jnp.all(jnp.isfinite(nb.x_prior), -1) & jnp.all(jnp.isfinite(nb.P_prior), (-2, -1)) \
        & jnp.all(jnp.isfinite(nb.x_rel), -1) & jnp.all(jnp.isfinite(nb.P_rel), (-2, -1))
    sees = ok & jnp.all(jnp.isfinite(nb.q), -1)
    return ok, sees


def _make_update(mode: str):
    def update(prior: DkfState, inputs: DkfInputs, nb: DkfNeighbours, params: DkfParams):
        dtype = prior.x.dtype
        C = jnp.concatenate([jnp.eye(2, dtype=dtype), jnp.zeros((2, 2), dtype)], axis=1)
        eye4 = jnp.eye(4, dtype=dtype)
        own = jnp.all(jnp.isfinite(inputs.q))
        q_own = jnp.where(own, inputs.q, 0.0)
        if mode == "local":
            ok = jnp.zeros(nb.mask.shape, bool)
            sees = ok
        else:
            ok, sees = _sanitize_neighbours(nb)
        w_ok = ok.astype(dtype)
        w_sees = sees.astype(dtype)
        n_sees = jnp.sum(w_sees)
        # indirect measurements z^j = q_j0 + phat_ij, covariance Sigma^j_j0,q + C P^+_ij C'
        z_j = jnp.where(sees[:, None], nb.q, 0.0) + jnp.where(sees[:, None], nb.x_rel[:, :2], 0.0)
        R_j = jnp.where(sees[:, None, None], nb.R_q + nb.P_rel[:, :2, :2], jnp.eye(2, dtype=dtype))

        if mode == "always":
            # own direct plus every visible neighbour's indirect, as independent measurements
            Rinv_own = jnp.where(own, inv2_array(jnp.where(own, inputs.R_q, jnp.eye(2, dtype=dtype))), 0.0)
            Rinv_j = inv2_array(R_j) * w_sees[:, None, None]
            info_mat = Rinv_own + jnp.sum(Rinv_j, 0)
            info_vec = Rinv_own @ q_own + jnp.einsum("nab,nb->a", Rinv_j, z_j)
            has_meas = own | (n_sees > 0)
            safe = jnp.where(has_meas, info_mat, jnp.eye(2, dtype=dtype))
            R = inv2_array(safe)
            z = R @ info_vec
            mode_code = jnp.where(own, MODE_DIRECT, MODE_INDIRECT)
            n_ind = n_sees
        else:
            use_ind = (~own) & (n_sees > 0) if mode in ("event", "ci") else jnp.zeros((), bool)
            denom = jnp.maximum(n_sees, 1.0)
            z_ind = jnp.sum(z_j * w_sees[:, None], 0) / denom
            R_ind = jnp.sum(jnp.where(sees[:, None, None], R_j, 0.0), 0) / (denom * denom)
            z = jnp.where(own, q_own, z_ind)
            R = jnp.where(own, inputs.R_q, jnp.where(use_ind, R_ind, jnp.eye(2, dtype=dtype)))
            has_meas = own | use_ind
            mode_code = jnp.where(own, MODE_DIRECT, MODE_INDIRECT)
            n_ind = jnp.where(use_ind, n_sees, 0.0)

        Rinv = inv2_array(R) * has_meas.astype(dtype)
        # consensus on the indirect priors xbar^j_i0 = xbar^j_j0 + xhat_ij, P^j = P^-_j0 + P^+_ij
        Pj = jnp.where(ok[:, None, None], nb.P_prior + nb.P_rel, eye4)
        Pj_inv = inv4_array(Pj) * w_ok[:, None, None]
        xbar_j = nb.x_prior + nb.x_rel
        diff = jnp.where(ok[:, None], xbar_j - prior.x, 0.0)
        if mode == "ci":
            # measurement update (information form), then covariance intersection with the
            # indirect priors: P^-1 = sum_k w_k P_k^-1, x = P sum_k w_k P_k^-1 x_k, w ~ 1 / tr P_k
            # The own (white) measurement is a Kalman update; the indirect one carries the
            # relative filter's slowly varying error, which repeated Kalman updates would treat
            # as white, so it is fused by covariance intersection with the prior too (fast CI:
            # weights ~ 1 / tr of the position blocks).
            Pm_inv = inv4_array(prior.P)
            tr_p = jnp.trace(prior.P[:2, :2])
            w_m = jnp.where(use_ind & ~own, tr_p / (tr_p + jnp.trace(R)), 0.0)
            Pu = inv4_array((1.0 - w_m) * Pm_inv+ C.T @ (Rinv * jnp.where(own, 1.0, w_m)) @ C)
            Pu = 0.5 * (Pu + Pu.T)
            innov = z - C @ prior.x
            xu = prior.x + Pu @ C.T @ (Rinv * jnp.where(own, 1.0, w_m)) @ innov
            w_self = 1.0 / jnp.trace(Pu)
            w_j = w_ok / jnp.trace(Pj, axis1=-2, axis2=-1)
            tot = w_self + jnp.sum(w_j)
            w_self, w_j = w_self / tot, w_j / tot
            Pu_inv = inv4_array(Pu)
            P_inv = w_self * Pu_inv + jnp.sum(w_j[:, None, None] * Pj_inv, 0)
            P = inv4_array(P_inv)
            P = 0.5 * (P + P.T)
            x = P @ (w_self * Pu_inv @ xu + jnp.einsum("n,nab,nb->a", w_j, Pj_inv, jnp.where(ok[:, None], xbar_j, 0.0)))
        else:
            # eq:updateDKF
            Pm_inv = inv4_array(prior.P)
            P_inv = Pm_inv + C.T @ Rinv @ C + jnp.sum(Pj_inv, 0)
            P = inv4_array(P_inv)
            P = 0.5 * (P + P.T)
            innov = z - C @ prior.x
            x = prior.x + P @ C.T @ Rinv @ innov + params.epsilon * P @ jnp.einsum("nab,nb->a", Pj_inv, diff)
        S = C @ prior.P @ C.T + R
        nis = jnp.where(has_meas, innov @ (inv2_array(S) @ innov), 0.0)
        any_nb = jnp.sum(w_ok) > 0
        mode_code = jnp.where(has_meas, mode_code, jnp.where(any_nb, MODE_CONSENSUS_ONLY, MODE_PREDICT_ONLY))
        nothing = ~has_meas & ~any_nb
        x = jnp.where(nothing, prior.x, x)
        P = jnp.where(nothing, prior.P, P)
        info = DkfInfo(mode=mode_code.astype(jnp.int32), n_indirect=n_ind.astype(jnp.int32),
                       innovation=jnp.where(has_meas, innov, 0.0), S=S, nis=nis)
        return DkfState(x, P), info

    return update


def _make(mode: str, dt: float, name: str) -> TargetFilter:
    update = _make_update(mode)

    def init(x0, P0) -> DkfState:
        return DkfState(jnp.asarray(x0), jnp.asarray(P0))

    def pred(state, u_prev, params):
        return predict(state, u_prev, params, dt)

    def step(state, inputs: DkfInputs, nb: DkfNeighbours, params: DkfParams):
        return update(pred(state, inputs.u_prev, params), inputs, nb, params)

    return TargetFilter(init, pred, update, step, name)


def event_triggered_dkf(dt: float = 0.1) -> TargetFilter:
    """The paper's event-triggered DKF (eq:direct_measure ... eq:updateDKF), implemented literally."""
    return _make("event", dt, "event_dkf")


def always_fuse_dkf(dt: float = 0.1) -> TargetFilter:
    """Baseline: neighbours' indirect measurements fused at every step (no trigger), plus consensus."""
    return _make("always", dt, "always_fuse_dkf")


def ci_dkf(dt: float = 0.1) -> TargetFilter:
    """Variant: the paper's event trigger with covariance intersection for the indirect
    measurement and the consensus (consistent under unknown correlations; measured in the
    dkf-occlusion study)."""
    return _make("ci", dt, "ci_dkf")


def local_kf(dt: float = 0.1) -> TargetFilter:
    """Baseline: each agent on its own stereo measurements only (prediction when occluded)."""
    return _make("local", dt, "local_kf")
