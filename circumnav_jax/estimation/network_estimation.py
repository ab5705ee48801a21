"""One estimation step of the whole network: every agent's relative filters and target filter.

Per step k, agent i (paper Fig. 2, Sec. IV):
1. runs its relative filter for each neighbour j on d_ij,k, delta_ij,k = delta_i,k - delta_j,k
   and u_ij,k-1 = u_i,k-1 - u_j,k-1 (eq:relative_displacement; u_j is exchanged);
2. predicts its target estimate (eq:predictDKF) and sends its prior xbar^i_i0, P^-_i0
   and its stereo measurement q_i0, Sigma^i_i0,q (NaN when it does not see the target);
3. updates with what arrived from its neighbours (eq:measrement_model_target, eq:updateDKF).

The message exchange is synchronous within a step. Neighbours are the padded table
``nbr`` of :func:`~circumnav_jax.agent.topology.neighbour_table` (all-to-all);
``link_ok`` (N, N-1) says whose message arrived (a lost packet is a False entry, and
the DKF leaves that neighbour out of every sum). Agents only receive their own
measurements and the messages: truth is not an argument of these functions.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from circumnav_jax.estimation.event_triggered_dkf import DkfInputs, DkfNeighbours, DkfParams, TargetFilter
from circumnav_jax.estimation.relative_kf import RelativeFilter, RelInputs

__all__ = ["Messages", "relative_inputs", "relative_step", "target_step"]


class Messages(NamedTuple):
    """What every agent broadcasts at step k (leading axis: agents).

    Attributes:
      x_prior: (N, 4) xbar^i_i0 (m, m/s).
      P_prior: (N, 4, 4) P^-_i0.
      q: (N, 2) q_i0 (m), NaN when not visible.
      R_q: (N, 2, 2) Sigma^i_i0,q (m^2).
    """

    x_prior: jnp.ndarray  # (N, 4) xbar^i_i0
    P_prior: jnp.ndarray  # (N, 4, 4) P^-_i0
    q: jnp.ndarray  # (N, 2) q_i0, NaN when not visible
    R_q: jnp.ndarray  # (N, 2, 2)


def relative_inputs(d_links, link_of, nbr, delta, u_prev) -> RelInputs:
    """RelInputs (N, N-1, ...) for every ordered pair (i, nbr[i, m]) from per-link ranges
    (L,), per-agent displacements (N, 2) and controls u_{k-1} (N, 2).

    eq:relative_displacement: delta_ij = delta_i - delta_j, u_ij = u_i - u_j.

    Args:
      d_links: (L,) ranges of the L undirected links after Algorithm 1 (m).
      link_of: (N, N-1) int, the link index of each ordered pair (i, nbr[i, m]).
      nbr: (N, N-1) int, the neighbour table.
      delta: (N, 2) VIO displacements delta_i,k (m).
      u_prev: (N, 2) controls u_i,k-1 (m/s^2).
    Returns:
      :class:`RelInputs` with d (N, N-1), delta (N, N-1, 2), u_prev (N, N-1, 2).
    """
    return RelInputs(d=d_links[link_of], delta=delta[:, None, :] - delta[nbr],
                     u_prev=u_prev[:, None, :] - u_prev[nbr])


def relative_step(filt: RelativeFilter, states, inputs: RelInputs, params):
    """Every agent's relative filter to every neighbour: states and inputs are (N, N-1, ...).

    Args:
      filt: :class:`RelativeFilter` (its array ``step``, vmapped twice).
      states: its state (e.g. :class:`~circumnav_jax.estimation.relative_kf.RelState`) with leading axes (N, N-1).
      inputs: :class:`RelInputs` with leading axes (N, N-1) (:func:`relative_inputs`).
      params: :class:`~circumnav_jax.estimation.relative_kf.RelFilterParams`, shared (not vmapped).
    Returns:
      (states, :class:`~circumnav_jax.estimation.relative_kf.RelInfo`) with leading axes (N, N-1).
    """
    step = jax.vmap(jax.vmap(filt.step, in_axes=(0, 0, None)), in_axes=(0, 0, None))
    return step(states, inputs, params)


def target_step(filt: TargetFilter, states, q, R_q, u_prev, rel_x, rel_P, nbr, link_ok, params: DkfParams):
    """Every agent's target filter, one step (predict, exchange, update).

    eq:predictDKF, then eq:measrement_model_target and eq:updateDKF (or the filter's variant).

    Args:
      filt: :class:`TargetFilter` (its array predict/update, vmapped over agents).
      states: DkfState with leading axis N (posteriors of step k-1).
      q, R_q: (N, 2), (N, 2, 2) own stereo measurements of step k (m, m^2; q NaN when not visible).
      u_prev: (N, 2) own u_i,k-1 (m/s^2).
      rel_x, rel_P: (N, N-1, 4), (N, N-1, 4, 4) relative estimates xhat_ij, P^+_ij of step k
        (m, m/s).
      nbr: (N, N-1) static neighbour table; link_ok: (N, N-1) bool, message arrived.
      params: :class:`DkfParams`, shared.
    Returns:
      (DkfState (N,), DkfInfo (N,), Messages sent this step).
    """
    priors = jax.vmap(filt.predict, in_axes=(0, 0, None))(states, u_prev, params)
    msg = Messages(priors.x, priors.P, q, R_q)
    nb = DkfNeighbours(mask=link_ok, q=msg.q[nbr], R_q=msg.R_q[nbr], x_prior=msg.x_prior[nbr],
                       P_prior=msg.P_prior[nbr], x_rel=rel_x, P_rel=rel_P)
    update = jax.vmap(filt.update, in_axes=(0, 0, 0, None))
    post, info = update(priors, DkfInputs(q=q, R_q=R_q, u_prev=u_prev), nb, params)
    return post, info, msg
