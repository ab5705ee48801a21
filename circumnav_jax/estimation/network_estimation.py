"""One estimation step of the whole network: every agent's relative filters and target filter.

Per step k, agent i (paper Fig. 2, Sec. IV):
1. runs its relative filter for each neighbour j on d_ij,k, delta_ij,k = delta_i,k - delta_j,k
   and u_ij,k-1 = u_i,k-1 - u_j,k-1 (eq:relative_displacement; u_j is exchanged);
2. predicts its target estimate (eq:predictDKF) and sends its prior xbar^i_i0, P^-_i0
   and its stereo measurement q_i0, Sigma^i_i0,q (NaN when it does not see the target);
3. updates with what arrived from its neighbours (eq:measrement_model_target, eq:updateDKF).

The message exchange is synchronous within a step. Neighbours are the padded table
``nbr`` of :func:`~circumnav_jax.sim.open_loop.neighbour_table` (all-to-all);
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
    """What every agent broadcasts at step k (leading axis: agents)."""

    x_prior: jnp.ndarray  # (N, 4) xbar^i_i0
    P_prior: jnp.ndarray  # (N, 4, 4) P^-_i0
    q: jnp.ndarray  # (N, 2) q_i0, NaN when not visible
    R_q: jnp.ndarray  # (N, 2, 2)


def relative_inputs(d_links, link_of, nbr, delta, u_prev) -> RelInputs:
    """RelInputs (N, N-1, ...) for every ordered pair (i, nbr[i, m]) from per-link ranges
    (L,), per-agent displacements (N, 2) and controls u_{k-1} (N, 2)."""
    return RelInputs(d=d_links[link_of], delta=delta[:, None, :] - delta[nbr],
                     u_prev=u_prev[:, None, :] - u_prev[nbr])


def relative_step(filt: RelativeFilter, states, inputs: RelInputs, params):
    """Every agent's relative filter to every neighbour: states and inputs are (N, N-1, ...)."""
    step = jax.vmap(jax.vmap(filt.step, in_axes=(0, 0, None)), in_axes=(0, 0, None))
    return step(states, inputs, params)


def target_step(filt: TargetFilter, states, q, R_q, u_prev, rel_x, rel_P, nbr, link_ok, params: DkfParams):
    """Every agent's target filter, one step (predict, exchange, update).

    Args:
      states: DkfState with leading axis N (posteriors of step k-1).
      q, R_q: (N, 2), (N, 2, 2) own stereo measurements of step k.
      u_prev: (N, 2) own u_i,k-1.
      rel_x, rel_P: (N, N-1, 4), (N, N-1, 4, 4) relative estimates xhat_ij, P^+_ij of step k.
      nbr: (N, N-1) static neighbour table; link_ok: (N, N-1) bool, message arrived.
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
