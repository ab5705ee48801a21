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
  "ci"     -- the paper's trigger, fused without double counting: the own direct measurement
              by a Kalman update, an indirect measurement (whose relative-filter error is
              correlated in time, so repeated Kalman updates would count it again every step)
              and the neighbours' indirect priors by covariance intersection (fast-CI weights
              proportional to 1 / tr P), which is conservative whatever the unknown
              correlations between the agents' estimates if its inputs are consistent. The
              filter as a whole is not consistent: the dkf-occlusion study measures it
              pessimistic on a still target (ANEES 1.57 [1.56, 1.58]) and optimistic on a
              walking one (2.18 [2.17, 2.20]), its constant-velocity model lagging the turns.
When no usable measurement and no neighbour prior exist the step predicts only and says
so in ``Info.mode`` (DESIGN pitfall 6). A NaN measurement counts as not visible; a
neighbour whose message is missing (mask False or non-finite) is left out of every sum.

The network step (all agents, message exchange) is
:func:`circumnav_jax.estimation.network_estimation.target_step`; the centralized oracle is in
:mod:`circumnav_jax.estimation.centralized_kf`; the ``dkf-occlusion`` study measures all of them.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp

from circumnav_jax.estimation.event_triggered_dkf_equations import (MODE_CONSENSUS_ONLY, MODE_DIRECT, MODE_INDIRECT,
                                                                   MODE_PREDICT_ONLY, FlatDkfInfo, FlatNeighbours,
                                                                   _flat_predict, _make_flat_update)
from circumnav_jax.numerics import smallmat

__all__ = ["DkfParams", "DkfState", "DkfNeighbours", "DkfInputs", "DkfInfo", "TargetFilter", "MODE_DIRECT",
           "MODE_INDIRECT", "MODE_CONSENSUS_ONLY", "MODE_PREDICT_ONLY", "predict", "FlatDkfOps", "FlatNeighbours",
           "FlatDkfInfo", "flatten_state", "unflatten_state", "flatten_inputs", "flatten_neighbours",
           "event_triggered_dkf", "always_fuse_dkf", "ci_dkf", "local_kf"]


class DkfParams(NamedTuple):
    """q: diagonal of Q_i0 (4,); epsilon: consensus gain in (0, 1).

    Broadcast, not vmapped, by every caller (one set for all agents and trials).

    Attributes:
      q: (4,) diagonal of Q_i0 (eq:relative_dynamic_uav_target, eq:predictDKF), process noise of
        x_i0 = [p_i0, v_i0] per step (m^2, m^2, m^2/s^2, m^2/s^2).
      epsilon: () consensus gain epsilon of eq:updateDKF, in (0, 1) (dimensionless; unused by
        the "ci" and "local" modes).
    """

    q: jnp.ndarray
    epsilon: jnp.ndarray


class DkfState(NamedTuple):
    """x: posterior xhat^i_i0 (4,); P: P^+_i0 (4, 4).

    Shapes for one agent; a batch adds the same leading axes (e.g. (N,) in
    :func:`~circumnav_jax.estimation.network_estimation.target_step`). A prior (the output of
    ``predict``) has the same layout: xbar^i_i0, P^-_i0.

    Attributes:
      x: (4,) xhat^i_i0 = [p_i - p_0, v_i - v_0] (m, m, m/s, m/s).
      P: (4, 4) P^+_i0 (symmetric; m^2 / m^2/s / m^2/s^2 blocks).
    """

    x: jnp.ndarray
    P: jnp.ndarray


class DkfNeighbours(NamedTuple):
    """What agent i has about each other agent j (leading axis: neighbours, padded).

    mask: j is a neighbour whose message arrived this step.
    q: q_j0 (2,) as measured by j, NaN when j does not see the target.
    R_q: Sigma^j_j0,q (2, 2).
    x_prior, P_prior: j's prior xbar^j_j0 (4,) and P^-_j0 (4, 4) of this step.
    x_rel, P_rel: i's relative-filter estimate xhat_ij (4,) and P^+_ij (4, 4).

    Attributes (M: neighbour slots of agent i, padded; the shapes below are per agent):
      mask: (M,) bool, j's message arrived this step (False also for padding).
      q: (M, 2) q_j0 (eq:direct_measure as measured by j; m), NaN when j does not see the target.
      R_q: (M, 2, 2) Sigma^j_j0,q (m^2).
      x_prior: (M, 4) j's prior xbar^j_j0 (eq:predictDKF; m, m/s).
      P_prior: (M, 4, 4) j's P^-_j0.
      x_rel: (M, 4) i's relative-filter estimate xhat_ij = [p_ij, v_ij] (m, m/s).
      P_rel: (M, 4, 4) its P^+_ij.
    """

    mask: jnp.ndarray
    q: jnp.ndarray
    R_q: jnp.ndarray
    x_prior: jnp.ndarray
    P_prior: jnp.ndarray
    x_rel: jnp.ndarray
    P_rel: jnp.ndarray


class DkfInputs(NamedTuple):
    """q: own q_i0 (2,) (NaN when not visible); R_q: Sigma^i_i0,q (2, 2); u_prev: u_i,k-1 (2,).

    Attributes (per agent; a batch adds leading axes):
      q: (2,) own stereo measurement q_i0 = p_i - p_0 (eq:direct_measure; m), NaN when not visible.
      R_q: (2, 2) its covariance Sigma^i_i0,q (m^2).
      u_prev: (2,) own control u_i,k-1 = u_i0,k-1 (m/s^2), read by ``step`` only.
    """

    q: jnp.ndarray
    R_q: jnp.ndarray
    u_prev: jnp.ndarray


class DkfInfo(NamedTuple):
    """mode: MODE_*; n_indirect: visible neighbours used; innovation z - C xbar (2,), S (2, 2), nis.

    Attributes (per agent; a batch adds leading axes):
      mode: () int32, one of the MODE_* codes.
      n_indirect: () int32, visible neighbours whose indirect measurements were used.
      innovation: (2,) z_i0 - C xbar^i_i0 (eq:measrement_model_target; m), 0 without a measurement.
      S: (2, 2) C P^-_i0 C' + Sigma_i0,q (m^2).
      nis: () innovation' S^-1 innovation (dimensionless; 0 without a measurement).
    """

    mode: jnp.ndarray
    n_indirect: jnp.ndarray
    innovation: jnp.ndarray
    S: jnp.ndarray
    nis: jnp.ndarray


class TargetFilter(NamedTuple):
    """init(x0, P0) -> DkfState; predict(state, u_prev, params) -> prior DkfState;
    update(prior, inputs, neighbours, params) -> (DkfState, DkfInfo);
    step = update(predict(...)) for callers that already hold the neighbours' priors.

    Attributes:
      init: ``init(x0 (4,), P0 (4, 4)) -> DkfState`` (any leading axes kept).
      predict: ``predict(state: DkfState, u_prev (2,) m/s^2, params: DkfParams) -> DkfState``,
        eq:predictDKF (any leading axes).
      update: ``update(prior: DkfState, inputs: DkfInputs, nb: DkfNeighbours, params) ->
        (DkfState, DkfInfo)`` for one agent (nb with leading neighbour axis M), eq:updateDKF.
      step: ``step(state, inputs, nb, params)`` = update(predict(state, inputs.u_prev)), one agent.
      name: the filter's name (``event_dkf``, ``always_fuse_dkf``, ``ci_dkf``, ``local_kf``).
      flat: :class:`FlatDkfOps`, the same predict/update on flat leaves.
    """

    init: Callable
    predict: Callable
    update: Callable
    step: Callable
    name: str
    flat: "FlatDkfOps | None" = None


class FlatDkfOps(NamedTuple):
    """Structure-of-arrays form of a target filter (the implementation; the array API of
    :class:`TargetFilter` wraps it). A state is 14 leaves (x_0..x_3, the upper triangle of
    P row by row) of any shape S; the own inputs are (q_0, q_1, R_00, R_01, R_11) of shape S;
    neighbour leaves have shape (M,) + S (sums over neighbours are over axis 0). Elementwise arithmetic broadcasts over S, so a
    batch of agents and trials is never stacked into (..., 4, 4) arrays inside a loop.

    predict(flat, u_prev (2 leaves), params) -> flat prior;
    update(prior, flat_inputs, FlatNeighbours, params) -> (flat, FlatDkfInfo).

    Attributes:
      predict: ``predict(flat: 14 leaves S, u_prev: 2 leaves S (m/s^2), params: DkfParams)
        -> 14 leaves S``, eq:predictDKF.
      update: ``update(prior: 14 leaves S, inputs: 5 leaves S, nb: FlatNeighbours ((M,) + S),
        params: DkfParams) -> (14 leaves S, FlatDkfInfo)``, eq:measrement_model_target and
        eq:updateDKF (or the mode's variant).
    """

    predict: Callable
    update: Callable


def flatten_state(state: DkfState) -> tuple:
    """A DKF state (or prior) as 14 flat leaves.

    Args:
      state: :class:`DkfState` with any leading shape S (x S + (4,), P S + (4, 4)).
    Returns:
      14 leaves of shape S: x_0..x_3 (m, m, m/s, m/s), then the upper triangle of P row by
      row (P_00, P_01, P_02, P_03, P_11, ..., P_33).
    """
    return tuple(state.x[..., i] for i in range(4)) + smallmat.upper(smallmat.to_lists(state.P))


def unflatten_state(flat) -> DkfState:
    """Inverse of :func:`flatten_state`.

    Args:
      flat: 14 leaves of one shape S.
    Returns:
      :class:`DkfState` with x S + (4,), P S + (4, 4) (symmetric).
    """
    return DkfState(jnp.stack(flat[:4], axis=-1), smallmat.to_array(smallmat.sym_from_upper(flat[4:], 4), flat[0]))


def flatten_inputs(inputs: DkfInputs) -> tuple:
    """The own measurement as the 5 flat leaves the flat ``update`` reads (``u_prev`` is not
    included: it goes to ``predict``).

    Args:
      inputs: :class:`DkfInputs` with any leading shape S (q S + (2,), R_q S + (2, 2)).
    Returns:
      (q_0, q_1 (m), R_00, R_01, R_11 (m^2)), each of shape S.
    """
    return (inputs.q[..., 0], inputs.q[..., 1]) + smallmat.upper(smallmat.to_lists(inputs.R_q))


def flatten_neighbours(nb: DkfNeighbours) -> FlatNeighbours:
    """Flat leaves (M,) from one agent's neighbour arrays (M, 2), (M, 4, 4) etc.

    Args:
      nb: :class:`DkfNeighbours` of one agent (mask (M,), q (M, 2), R_q (M, 2, 2),
        x_prior and x_rel (M, 4), P_prior and P_rel (M, 4, 4)); extra axes between M and the
        matrix axes are kept (leaves (M,) + S).
    Returns:
      :class:`FlatNeighbours` with leaves of shape (M,) (or (M,) + S).
    """
    return FlatNeighbours(mask=nb.mask, q=(nb.q[..., 0], nb.q[..., 1]), R_q=smallmat.upper(smallmat.to_lists(nb.R_q)),
                          x_prior=tuple(nb.x_prior[..., i] for i in range(4)),
                          P_prior=smallmat.upper(smallmat.to_lists(nb.P_prior)),
                          x_rel=tuple(nb.x_rel[..., i] for i in range(4)), P_rel=smallmat.upper(smallmat.to_lists(nb.P_rel)))


def predict(state: DkfState, u_prev, params: DkfParams, dt: float) -> DkfState:
    """eq:predictDKF: xbar = A xhat + B u_i0, P^- = A P^+ A' + Q_i0 (u_i0 = u_i); a
    non-finite u is replaced by 0.

    Args:
      state: :class:`DkfState` of step k-1, x S + (4,), P S + (4, 4) for any leading shape S
        (S = () for one agent).
      u_prev: S + (2,) own control u_i,k-1 (m/s^2).
      params: :class:`DkfParams` (q (4,) read).
      dt: filter period (s), a Python float (static).
    Returns:
      The prior :class:`DkfState` (xbar^i_i0 S + (4,), P^-_i0 S + (4, 4)).
    """
    return unflatten_state(_flat_predict(flatten_state(state), (u_prev[..., 0], u_prev[..., 1]), params, dt))


def _make(mode: str, dt: float, name: str) -> TargetFilter:
    flat_update = _make_flat_update(mode)

    def flat_predict(flat, u_prev, params):
        """:func:`_flat_predict` with this filter's dt: 14 leaves S, u_prev 2 leaves S (m/s^2),
        :class:`DkfParams` -> 14 prior leaves S (eq:predictDKF)."""
        return _flat_predict(flat, u_prev, params, dt)

    def init(x0, P0) -> DkfState:
        """The initial state.

        Args:
          x0: (4,) xhat^i_i0,0 = [p_i0, v_i0] (m, m/s); any leading axes are kept.
          P0: (4, 4) P^+_i0,0, same leading axes.
        Returns:
          :class:`DkfState` (x0, P0) as JAX arrays.
        """
        return DkfState(jnp.asarray(x0), jnp.asarray(P0))

    def pred(state, u_prev, params):
        """:func:`predict` with this filter's dt (``TargetFilter.predict``): state (x S + (4,),
        P S + (4, 4)), u_prev S + (2,) (m/s^2), :class:`DkfParams` -> prior :class:`DkfState`."""
        return predict(state, u_prev, params, dt)

    def update(prior: DkfState, inputs: DkfInputs, nb: DkfNeighbours, params: DkfParams):
        """The array form of the flat update (``TargetFilter.update``), for one agent.

        Args:
          prior: :class:`DkfState` of step k: xbar^i_i0 (4,), P^-_i0 (4, 4).
          inputs: :class:`DkfInputs`: q (2,) m, R_q (2, 2) m^2 (u_prev is not read).
          nb: :class:`DkfNeighbours` with leading neighbour axis M.
          params: :class:`DkfParams`.
        Returns:
          (:class:`DkfState` posterior x (4,), P (4, 4); :class:`DkfInfo` mode (), n_indirect (),
          innovation (2,), S (2, 2), nis ()).
        """
        flat, fi = flat_update(flatten_state(prior), flatten_inputs(inputs), flatten_neighbours(nb), params)
        info = DkfInfo(mode=fi.mode, n_indirect=fi.n_indirect, innovation=jnp.stack(fi.innovation, -1),
                       S=smallmat.to_array(smallmat.sym_from_upper(fi.S, 2), fi.nis), nis=fi.nis)
        return unflatten_state(flat), info

    def step(state, inputs: DkfInputs, nb: DkfNeighbours, params: DkfParams):
        """predict then update, for one agent (``TargetFilter.step``).

        Args:
          state: :class:`DkfState` of step k-1 (x (4,), P (4, 4)).
          inputs: :class:`DkfInputs` of step k (q (2,), R_q (2, 2), u_prev (2,)).
          nb: :class:`DkfNeighbours` (leading axis M) with the neighbours' priors of step k.
          params: :class:`DkfParams`.
        Returns:
          (:class:`DkfState`, :class:`DkfInfo`) as ``update``.
        """
        return update(pred(state, inputs.u_prev, params), inputs, nb, params)

    return TargetFilter(init, pred, update, step, name, FlatDkfOps(flat_predict, flat_update))


def event_triggered_dkf(dt: float = 0.1) -> TargetFilter:
    """The paper's event-triggered DKF (eq:direct_measure ... eq:updateDKF), implemented literally.

    Args:
      dt: filter period (s), a Python float (static; baked into A and B of eq:predictDKF).
    Returns:
      :class:`TargetFilter` (init/predict/update/step on :class:`DkfState` x (4,), P (4, 4)
      per agent, and its :class:`FlatDkfOps`).
    """
    return _make("event", dt, "event_dkf")


def always_fuse_dkf(dt: float = 0.1) -> TargetFilter:
    """Baseline: neighbours' indirect measurements fused at every step (no trigger), plus consensus.

    Args:
      dt: filter period (s), a Python float (static; baked into A and B of eq:predictDKF).
    Returns:
      :class:`TargetFilter` (init/predict/update/step on :class:`DkfState` x (4,), P (4, 4)
      per agent, and its :class:`FlatDkfOps`).
    """
    return _make("always", dt, "always_fuse_dkf")


def ci_dkf(dt: float = 0.1) -> TargetFilter:
    """Variant: the paper's event trigger with covariance intersection for the indirect
    measurement and the consensus (conservative under unknown correlations when its inputs are
    consistent; its measured consistency is in the dkf-occlusion study, docs/results.md).

    Args:
      dt: filter period (s), a Python float (static).
    Returns:
      :class:`TargetFilter` named ``ci_dkf`` (shapes as :func:`event_triggered_dkf`).
    """
    return _make("ci", dt, "ci_dkf")


def local_kf(dt: float = 0.1) -> TargetFilter:
    """Baseline: each agent on its own stereo measurements only (prediction when occluded).

    Args:
      dt: filter period (s), a Python float (static; baked into A and B of eq:predictDKF).
    Returns:
      :class:`TargetFilter` (init/predict/update/step on :class:`DkfState` x (4,), P (4, 4)
      per agent, and its :class:`FlatDkfOps`).
    """
    return _make("local", dt, "local_kf")
