"""The two phases of one agent's step, from its own data only (what flies).

* :func:`agent_predict` -- the DKF prior (eq:predictDKF) and the message the agent broadcasts;
* :func:`agent_update` -- with its own measurements and its inbox: the relative filters, the
  DKF update, liveness, the oscillator, the formation controller and the yaw controller.

The simulator (:mod:`circumnav_jax.sim.closed_loop`) calls them for every agent at once; the
export (:mod:`circumnav_jax.agent.export`) compiles them for one agent.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from circumnav_jax.agent.messages import AgentCommand, AgentState, Inbox, Message, OwnMeasurements
from circumnav_jax.control import formation, oscillator, yaw
from circumnav_jax.control.params import ControlParams
from circumnav_jax.estimation.event_triggered_dkf import DkfParams, FlatNeighbours, TargetFilter
from circumnav_jax.estimation.relative_kf import RelativeFilter
from circumnav_jax.numerics import adjoint

__all__ = ["agent_predict", "agent_update"]


def _slot(table, index):
    """A bool mask over the table's first axis (all agents): True at each agent's own slot.

    Args:
      table: (N,) + ... array (only its first axis length is read).
      index: int, () or an array of shape I (each agent's own slot).
    Returns:
      (N,) + I bool.
    """
    n = table.shape[0]
    idx = jnp.arange(n).reshape((n,) + (1,) * jnp.ndim(index))
    return idx == index


def _pick(table, idx):
    """table[idx] along the first axis for an index array idx ((M,) + A): one-hot sums (elementwise).

    Args:
      table: (N,) + A array (bool tables are or-ed instead of summed).
      idx: (M,) + A int slots in [0, N).
    Returns:
      (M,) + A, table[idx[m], ...] elementwise.
    """
    out = None
    for t in range(table.shape[0]):
        term = jnp.where(idx == t, table[t], jnp.zeros((), table.dtype))
        out = term if out is None else (out | term if table.dtype == bool else out + term)
    return out


def _stored_tables(phase_table, phase_age, one):
    """The relayed phase table and its ages, unchanged in value, computed once and stored
    (:func:`~circumnav_jax.numerics.adjoint.keep`): the neighbours' predicted phases, their
    liveness and the next state all read them, and XLA's CPU fusion otherwise recomputes the
    relay (M candidates per entry) inside each of those kernels. The ages are integers: they
    are stored as float64, exactly, when float64 is on; otherwise only the table is stored.
    Measured (closed loop, one core, both in one process): N = 3 1.03x, N = 4 1.07x, N = 5
    1.05x, N = 6 1.16x; the table alone 1.02x at N = 6. Values unchanged but for FMA
    contraction at the kernel boundaries (bit for bit in the benchmark's loop)."""
    phase_table = adjoint.keep(phase_table, one)
    if jax.config.jax_enable_x64:
        (age,) = adjoint.keep((phase_age.astype(jnp.float64),), one)
        phase_age = age.astype(phase_age.dtype)
    return phase_table, phase_age


def agent_predict(state: AgentState, meas: OwnMeasurements, index, dkf_filter: TargetFilter, dkfp: DkfParams):
    """Step 3 for agent i: the DKF prior (eq:predictDKF) and the message it broadcasts.

    Shapes as in :mod:`circumnav_jax.agent.messages` (A: () onboard, (N,) + S in the simulator).

    Args:
      state: :class:`AgentState` of step k-1 (``dkf``: 14 leaves A, ``u``: pair A in m/s^2,
        ``theta`` A rad, ``phase_table`` / ``phase_age`` (N,) + A).
      meas: :class:`OwnMeasurements` of step k; ``delta``, ``q`` and ``R_q`` are put in the message.
      index: the agent's own slot in the (N,) tables, an int (or int array) broadcast with A.
      dkf_filter: :class:`TargetFilter` with its ``flat`` form.
      dkfp: :class:`DkfParams`.
    Returns:
      (prior: 14 leaves of shape A, xbar^i_i0 and P^-_i0 (m, m/s; upper triangle);
      :class:`Message` to broadcast, with the own slot of the phase table set to theta_i
      (age 0) and the others aged one step).
    """
    prior = dkf_filter.flat.predict(state.dkf, state.u, dkfp)
    own = _slot(state.phase_table, index)
    msg = Message(theta=state.theta, u_prev=state.u, delta=meas.delta, prior=prior, q=meas.q, R_q=meas.R_q,
                  phase_table=jnp.where(own, state.theta, state.phase_table),
                  phase_age=jnp.where(own, 0, state.phase_age + 1))
    return prior, msg


def agent_update(state: AgentState, prior, meas: OwnMeasurements, inbox: Inbox, index, nbr_row,
                 rel_filter: RelativeFilter, dkf_filter: TargetFilter, filt_params, dkfp: DkfParams,
                 cp: ControlParams, timeout_steps, dt: float, sharpness=None, running=None):
    """Step 4 for agent i (``index``; ``nbr_row``: the slots of its M neighbours), from its own
    data only: relative filters, DKF update, liveness, oscillator, formation and yaw control.

    Liveness: a neighbour whose *direct* messages stopped for ``timeout_steps`` leaves the
    control sum u1 (its relative filter is no longer updated); the oscillator and the live
    count N use the freshest phase known through any path (phases are relayed), so a lost
    link alone does not make two agents claim the same slot. ``sharpness``: None (the exact
    saturation, what flies) or the smooth surrogate's p used by the tuning
    (:func:`~circumnav_jax.control.formation.saturate_xy`). ``running`` (simulation only; None onboard):
    the simulator's failure flag, False once the agent's quadrotor has failed and its
    computer stopped; nothing a stopped agent computes is flown or sent, so no truth
    reaches a running agent. A stopped agent's relative filters keep their state, and what
    it computes from them (recorded, never flown) uses the kept state; the caller freezes
    the rest. Freezing the filters here, before the DKF and the controller read them, also
    lets XLA compute the filter update once instead of once per kernel that reads it.
    Reverse mode: :func:`adjoint.barrier` at the relative filters' and the DKF's outputs,
    the DKF prior, the neighbours' phases and the command (a no-op for the values; folded
    away when the control parameters are constants).

    Shapes as in :mod:`circumnav_jax.agent.messages`: A is () onboard, (N,) + S in the
    simulator; M = N - 1 neighbour slots.

    Args:
      state: :class:`AgentState` of step k-1 (``rel`` 16 leaves (M,) + A, ``u`` pair A m/s^2, ...).
      prior: 14 leaves of shape A, the own DKF prior from :func:`agent_predict`.
      meas: :class:`OwnMeasurements` of step k (``d`` (M,) + A m, ``delta`` pair A m,
        ``psi`` A rad, ``q`` pair A m, ``R_q`` 3 leaves A m^2).
      inbox: :class:`Inbox`: ``received`` (M,) + A bool, ``msg`` leaves (M,) + their shape.
      index: the agent's own slot in the (N,) tables, an int (or int array) broadcast with A.
      nbr_row: (M,) + A int, the table slots of its M neighbours.
      rel_filter: :class:`RelativeFilter` with its ``flat`` form (eq:predictKFM, eq:correctKFM).
      dkf_filter: :class:`TargetFilter` with its ``flat`` form (eq:updateDKF).
      filt_params: :class:`~circumnav_jax.estimation.relative_kf.RelFilterParams` of the relative filters.
      dkfp: :class:`DkfParams`.
      cp: :class:`ControlParams` (eq:oscillator, eq:formationtrackingcontrol, eq:yawcontrol).
      timeout_steps: int (or int array broadcast with A), liveness timeout in steps.
      dt: filter period (s).
      sharpness: None or the smooth saturation's p (a scalar).
      running: None, or A bool (simulation only).
    Returns:
      (the new :class:`AgentState`; :class:`AgentCommand` with u, u1, u2 pairs of shape A
      (m/s^2), u_psi A (rad per step), n_live A int, dkf_mode A int32).
    """
    one = adjoint.runtime_one(cp.rho)
    rx = inbox.received
    msg = inbox.msg
    u_rx = tuple(jnp.where(rx, a, b) for a, b in zip(msg.u_prev, state.u_rx))
    dx = jnp.where(rx, meas.delta[0] - msg.delta[0], jnp.nan)
    dy = jnp.where(rx, meas.delta[1] - msg.delta[1], jnp.nan)
    rel_in = (meas.d, dx, dy, state.u[0] - u_rx[0], state.u[1] - u_rx[1])
    rel, _ = rel_filter.flat.step(state.rel, rel_in, filt_params)
    if running is not None:
        rel = tuple(jnp.where(running, a, b) for a, b in zip(rel, state.rel))
    rel = adjoint.barrier(rel, one)
    prior = adjoint.barrier(prior, one)
    nb = FlatNeighbours(mask=rx, q=msg.q, R_q=msg.R_q, x_prior=msg.prior[:4], P_prior=msg.prior[4:],
                        x_rel=rel[:4], P_rel=rel[4:14])
    dkf, dinfo = dkf_filter.flat.update(prior, meas.q + meas.R_q, nb, dkfp)
    dkf = adjoint.barrier(dkf, one)
    age = jnp.where(rx, 0, state.age + 1)
    direct = age < timeout_steps
    # freshest phase of every agent: own table aged one step, or what a neighbour relays
    # (the first of equally fresh candidates: own, then neighbours in slot order)
    big = jnp.iinfo(jnp.int32).max // 2
    best_age, best_th = state.phase_age + 1, state.phase_table
    for m in range(rx.shape[0]):
        cand = jnp.where(rx[m], msg.phase_age[m], big)
        better = cand < best_age
        best_age = jnp.where(better, cand, best_age)
        best_th = jnp.where(better, msg.phase_table[m], best_th)
    own = _slot(best_age, index)
    phase_age = jnp.where(own, 0, jnp.minimum(best_age, big))
    phase_table = jnp.where(own, state.theta, best_th)
    phase_table, phase_age = _stored_tables(phase_table, phase_age, one)
    known = phase_age < timeout_steps
    n_live = jnp.sum(known, axis=0)
    dtheta = 2.0 * jnp.pi * dt / cp.period
    theta_j = _pick(phase_table, nbr_row) + dtheta * _pick(phase_age, nbr_row)  # predicted to now
    theta_j = adjoint.barrier(theta_j, one)
    alive_j = _pick(known, nbr_row)
    u, u1, u2 = formation.formation_control_xy(state.theta, theta_j, direct & alive_j, dkf[0:2], dkf[2:4], rel[0:2],
                                        rel[2:4], cp, dt, sharpness)
    theta = oscillator.oscillator_step(state.theta, theta_j, alive_j, n_live, cp, dt)
    u_psi, _ = yaw.yaw_control(meas.psi, dkf[0:2], cp)
    u = adjoint.barrier(u, one)
    new = AgentState(rel=rel, dkf=dkf, theta=theta, psi=meas.psi, u=u, age=age, phase_table=phase_table,
                     phase_age=phase_age, u_rx=u_rx)
    return new, AgentCommand(u=u, u_psi=u_psi, u1=u1, u2=u2, n_live=n_live, dkf_mode=dinfo.mode)
