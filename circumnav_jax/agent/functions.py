"""One agent's step functions, as the onboard runtime calls them (and as ``circumnav export`` serialises them).

The simulator (:mod:`circumnav_jax.sim.closed_loop`) runs every agent at once; a companion
computer runs one. This module cuts one agent out of the closed loop with the *same*
functions: :func:`~circumnav_jax.agent.phases.agent_predict`, :func:`~circumnav_jax.agent.phases.agent_update` and Algorithm 1's
:func:`uwb_preprocessing.sample_step`; only the glue (named flat leaves, the initial state,
the raw-sample buffer) is here. Each control period Delta t has two phases, because the
update needs the neighbours' messages of the same period (as in the simulator, where every
message of step k is delivered within step k):

* ``predict`` (at the period's deadline): Algorithm 1 on the raw UWB samples that
  arrived during the period (a buffer of ``R`` rows, NaN where no sample; a NaN sample is a
  no-op of Algorithm 1), the range d_ij,k to each neighbour (NaN when no sample arrived
  from it this period: the relative filter then predicts only), the DKF prior
  (eq:predictDKF) and the message to broadcast;
* ``update`` (once the neighbours' messages of this period are in, or a collection
  window has passed): relative filters (eq:relative_measurement_cov ... eq:correctKFM), the
  DKF update (eq:updateDKF), liveness by timeout, the oscillator, the formation controller
  u = s(U1, u1) + s(U2, u2) and the yaw controller.

Every quantity is a named float64/int32/bool array (``state``: a dict), listed with its
shape by :func:`layout`; the exported functions take and return them positionally in that
order. Agent-level leaves have shape (), neighbour-level (M,) = (N - 1,) in the order of
the neighbour table (agent i's neighbours j != i ascending), table-level (N,).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from circumnav_jax.agent.messages import AgentState, Inbox
from circumnav_jax.agent.packing import (
    NEVER,
    Layout,
    _meas,
    _msg_from,
    _msg_to,
    _state_from,
    _state_to,
    layout,
    pack,
    packing,
    unpack,
)
from circumnav_jax.agent.phases import agent_predict, agent_update
from circumnav_jax.agent.topology import neighbour_table
from circumnav_jax.estimation import stereo, uwb_preprocessing
from circumnav_jax.estimation.event_triggered_dkf import TargetFilter, ci_dkf
from circumnav_jax.estimation.relative_kf import RelativeFilter, modified_kf
from circumnav_jax.estimation.stereo import CameraParams

__all__ = ["AgentFunctions", "agent_functions"]


class AgentFunctions(NamedTuple):
    """init, predict, update, detect: dict -> dict functions on the named leaves of :func:`layout`."""

    layout: Layout
    init: object
    predict: object
    update: object
    detect: object


def agent_functions(n_agents: int, params, cl, *, dt: float = 0.1, uwb_samples: int = 40,
                    uwb_reset_after: int = 20, rel_filter: RelativeFilter | None = None,
                    dkf_filter: TargetFilter | None = None, camera: CameraParams | None = None) -> AgentFunctions:
    """The three per-agent functions of an ``n_agents`` swarm with the given parameters
    (the closed loop's defaults: the modified KF and the covariance-intersection DKF).

    params: the array parameters, as :class:`circumnav_jax.sim.scenario.Params`; read are
      ``params.uwb`` (:class:`~circumnav_jax.estimation.uwb_preprocessing.UwbParams`) and
      ``params.filt`` (:class:`~circumnav_jax.estimation.relative_kf.RelFilterParams`).
    cl: the closed-loop parameters, as :class:`circumnav_jax.sim.closed_loop.ClosedLoopParams`;
      read are ``cl.control`` (:class:`~circumnav_jax.control.params.ControlParams`),
      ``cl.dkf`` (:class:`~circumnav_jax.estimation.event_triggered_dkf.DkfParams`),
      ``cl.comm.timeout_s``, ``cl.rel_init_sigma`` and ``cl.stereo`` (sigma0, k_range).
      (What flies does not import the simulator: any object with these fields will do.)

    init(index, p_rel (M, 2 leaves): initial guesses of p_i - p_j, psi, q, R_q): the state as
      the simulator starts it (relative filters at the guess with P0 = rel_init_sigma^2, the
      DKF at the first stereo measurement or at the agent with 25 m^2 when the target is not
      seen, theta from the own bearing), except that the other agents' phases are unknown
      (age NEVER) until their first message.
    predict, update: the two phases of a period (module docstring).
    detect(u_px, v_px, depth_m, psi): a detection (pixel, depth) to q_i0 with the camera model
      (:func:`stereo.pixel_to_relative_position`, eq:target_relative_pos; ``camera``: default
      :func:`stereo.default_camera`) and its covariance, the closed loop's stereo model
      (sigma0 + k_range |q|^2)^2 I.
    """
    N, M = n_agents, n_agents - 1
    lay = layout(N, uwb_samples)
    msg_pk = packing(lay.message)
    rel_filter = rel_filter or modified_kf(dt)
    dkf_filter = dkf_filter or ci_dkf(dt)
    nbr = jnp.asarray(neighbour_table(N))
    timeout_steps = jnp.ceil(jnp.asarray(cl.comm.timeout_s) / dt)
    sig = jnp.asarray(cl.rel_init_sigma, jnp.float64)

    def init(d):
        z = jnp.zeros((M,), jnp.float64)
        s2 = sig ** 2
        rel = (d["p_rel.x"], d["p_rel.y"], z, z, z + s2, z, z, z, z + s2, z, z, z + 1.0, z, z + 1.0, z + jnp.nan,
               jnp.zeros((M,), jnp.int32))
        qx, qy = d["q.x"], d["q.y"]
        vis = jnp.isfinite(qx) & jnp.isfinite(qy)
        pvar = jnp.where(vis, d["R_q.0"], 25.0)
        zero = jnp.zeros((), jnp.float64)
        dkf = (jnp.where(vis, qx, 0.0), jnp.where(vis, qy, 0.0), zero, zero, pvar, zero, zero, zero, pvar, zero, zero,
               zero + 1.0, zero, zero + 1.0)
        theta = jnp.arctan2(dkf[1], dkf[0])
        own = jnp.arange(N) == d["index"]
        ag = AgentState(rel=rel, dkf=dkf, theta=theta, psi=d["psi"], u=(zero, zero), age=jnp.zeros((M,), jnp.int32),
                        phase_table=jnp.full((N,), theta), phase_age=jnp.where(own, 0, NEVER).astype(jnp.int32),
                        u_rx=(z, z))
        uwb = uwb_preprocessing.UwbState(jnp.full((M,), jnp.nan), jnp.zeros((M,), jnp.int32))
        return _state_to(ag, uwb, "state.")

    def predict(d):
        ag, uwb = _state_from(d, "state.")
        raw = d["uwb_raw"]

        def body(u, r):
            return uwb_preprocessing.sample_step(u, r, params.uwb, uwb_reset_after)[0], None

        uwb, _ = jax.lax.scan(body, uwb, raw, unroll=True)  # one straight-line kernel: ~3x faster here
        dist = jnp.where(jnp.any(jnp.isfinite(raw), axis=0), uwb.d, jnp.nan)
        prior, msg = agent_predict(ag, _meas(d, dist), d["index"], dkf_filter, cl.dkf)
        out = _state_to(ag, uwb, "state.")
        out["d"] = dist
        out["msg.f64"], out["msg.i32"], _ = pack(_msg_to(msg), msg_pk)
        return out

    def update(d):
        ag, uwb = _state_from(d, "state.")
        own = _msg_from(unpack((d["own.f64"], d["own.i32"], None), msg_pk))
        inbox = Inbox(d["received"], _msg_from(unpack((d["inbox.f64"], d["inbox.i32"], None), msg_pk, (M,))))
        index = d["index"]
        new, cmd = agent_update(ag, own.prior, _meas(d, d["d"]), inbox, index, nbr[index], rel_filter, dkf_filter,
                                params.filt, cl.dkf, cl.control, timeout_steps, dt)
        out = _state_to(new, uwb, "state.")
        out.update({"u.x": cmd.u[0], "u.y": cmd.u[1], "u_psi": cmd.u_psi, "u1.x": cmd.u1[0], "u1.y": cmd.u1[1],
                    "u2.x": cmd.u2[0], "u2.y": cmd.u2[1], "n_live": cmd.n_live.astype(jnp.int32),
                    "dkf_mode": jnp.asarray(cmd.dkf_mode).astype(jnp.int32)})
        return out

    camera = camera or stereo.default_camera()

    def detect(d):
        q = stereo.pixel_to_relative_position(d["u_px"], d["v_px"], d["depth_m"], d["psi"], camera)
        sp = cl.stereo
        s2 = (sp.sigma0 + sp.k_range * (q[0] * q[0] + q[1] * q[1])) ** 2
        return {"q.x": q[0], "q.y": q[1], "R_q.0": s2, "R_q.1": jnp.zeros_like(s2), "R_q.2": s2}

    def typed(fn, ins, outs):
        def f(d):
            d = {n: jnp.asarray(d[n], dt_) for n, _, dt_ in ins}
            r = fn(d)
            return {n: jnp.asarray(r[n], dt_).reshape(s) for n, s, dt_ in outs}
        return f

    return AgentFunctions(lay, typed(init, lay.init_in, [("state." + n, s, t) for n, s, t in lay.state]),
                          typed(predict, lay.predict_in, lay.predict_out), typed(update, lay.update_in, lay.update_out),
                          typed(detect, lay.detect_in, lay.detect_out))
