"""What one agent carries, measures, sends and receives (the closed loop's and the onboard runtime's types).

Shapes. Every agent-level quantity has a shape A: () for one agent (onboard), (N,) + S in
the simulator (all agents at once, then the batch of trials S = (B,) last, so that XLA's
loops run over trials and vectorise). A neighbour-level quantity has shape (M,) + A, a
table over all N agents (N,) + A. 2-vectors are pairs of leaves (x, y); the filter states
are flat leaves (structure of arrays, :class:`~circumnav_jax.estimation.relative_kf.FlatOps`,
:class:`~circumnav_jax.estimation.event_triggered_dkf.FlatDkfOps`). The same functions serve one
agent and the whole batched network, with elementwise arithmetic only.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

__all__ = ["Message", "AgentState", "OwnMeasurements", "Inbox", "AgentCommand"]


class Message(NamedTuple):
    """What agent j broadcasts at step k.

    Attributes (A: the agent shape of the module docstring; in an :class:`Inbox` every leaf
    has a leading neighbour axis M in front):
      theta: A, its oscillator phase theta_j,k (rad).
      u_prev: pair (x, y) of shape A, u_j,k-1 (m/s^2).
      delta: pair of shape A, its VIO displacement delta_j,k (eq:vio; m).
      prior: 14 leaves of shape A, its DKF prior xbar^j_j0, P^-_j0 (eq:predictDKF;
        :func:`~circumnav_jax.estimation.event_triggered_dkf.flatten_state` layout).
      q: pair of shape A, stereo q_j0 (m), NaN when not visible.
      R_q: 3 leaves of shape A, the upper triangle (00, 01, 11) of Sigma^j_j0,q (m^2).
      phase_table: (N,) + A, the phases it knows of every agent (rad).
      phase_age: (N,) + A int, their ages in steps.
    """

    theta: jnp.ndarray  # its oscillator phase
    u_prev: tuple  # (x, y) u_j,k-1
    delta: tuple  # (x, y) its VIO displacement delta_j,k
    prior: tuple  # its DKF prior xbar^j_j0, P^-_j0 as 14 flat leaves (event_triggered_dkf.flatten_state)
    q: tuple  # (x, y) stereo q_j0, NaN when not visible
    R_q: tuple  # (3 leaves) the upper triangle of Sigma^j_j0,q
    phase_table: jnp.ndarray  # (N,) + A: the phases it knows of every agent (relayed: multi-hop)
    phase_age: jnp.ndarray  # (N,) + A: their ages in steps (its own: 0)


class AgentState(NamedTuple):
    """Everything agent i carries between steps (M = N - 1 neighbour slots).

    Attributes:
      rel: 16 flat leaves of shape (M,) + A, the relative filters' states to each neighbour
        (:func:`~circumnav_jax.estimation.relative_kf.flatten_state` layout).
      dkf: 14 flat leaves of shape A, the target filter's posterior xhat^i_i0, P^+_i0.
      theta: A, own oscillator phase theta_i,k (rad).
      psi: A, its yaw as it knows it (VIO attitude; rad).
      u: pair (x, y) of shape A, u_i,k-1, the command being flown (m/s^2).
      age: (M,) + A int, steps since the last direct message from each neighbour.
      phase_table: (N,) + A, freshest known phase of every agent (rad).
      phase_age: (N,) + A int, its age in steps.
      u_rx: pair of shape (M,) + A, the last received u_j (m/s^2).
    """

    rel: tuple  # relative filters to each neighbour: 16 flat leaves of shape (M,) + A
    dkf: tuple  # target filter: 14 flat leaves (x_0..x_3, upper triangle of P)
    theta: jnp.ndarray
    psi: jnp.ndarray  # its yaw as it knows it (VIO attitude)
    u: tuple  # (x, y) u_i,k-1: the command being flown
    age: jnp.ndarray  # (M,) + A steps since the last direct message from each neighbour
    phase_table: jnp.ndarray  # (N,) + A freshest known phase of every agent (direct or relayed)
    phase_age: jnp.ndarray  # (N,) + A its age in steps
    u_rx: tuple  # (x, y) of shape (M,) + A: last received u_j


class OwnMeasurements(NamedTuple):
    """Agent i's sensors at step k: UWB ranges to each neighbour ((M,) + A), VIO delta (x, y),
    yaw, stereo q_i0 (x, y; NaN when not visible) with R_q (3 leaves: the upper triangle).

    Attributes:
      d: (M,) + A, UWB ranges d_ij,k after Algorithm 1 (m; NaN: no range).
      delta: pair (x, y) of shape A, own VIO displacement delta_i,k (eq:vio; m).
      psi: A, yaw psi_i,k (rad).
      q: pair of shape A, stereo q_i0 (m), NaN when not visible.
      R_q: 3 leaves of shape A, the upper triangle (00, 01, 11) of Sigma^i_i0,q (m^2).
    """

    d: jnp.ndarray
    delta: tuple
    psi: jnp.ndarray
    q: tuple
    R_q: tuple


class Inbox(NamedTuple):
    """Neighbours' messages (each leaf with a leading neighbour axis M) and whether each
    arrived this step.

    Attributes:
      received: (M,) + A bool, the message from neighbour slot m arrived this step.
      msg: :class:`Message` with every leaf of shape (M,) + its shape (e.g. theta (M,) + A,
        phase_table (M, N) + A); meaningless where ``received`` is False.
    """

    received: jnp.ndarray
    msg: Message


class AgentCommand(NamedTuple):
    """Agent outputs of a step: acceleration u (x, y), yaw increment u_psi, and diagnostics.

    Attributes:
      u: pair (x, y) of shape A, the commanded acceleration u_i,k (eq:formationtrackingcontrol; m/s^2).
      u_psi: A, the yaw increment u^psi_i,k (eq:yawcontrol; rad per step).
      u1: pair of shape A, the PD term before saturation (m/s^2).
      u2: pair of shape A, the radius term before saturation (m/s^2).
      n_live: A int, live agents counted (including i).
      dkf_mode: A int32, the DKF's MODE_* code this step.
    """

    u: tuple
    u_psi: jnp.ndarray
    u1: tuple
    u2: tuple
    n_live: jnp.ndarray
    dkf_mode: jnp.ndarray
