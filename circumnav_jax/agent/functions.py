"""One agent's step functions, as the onboard runtime calls them (and as ``circumnav export`` serialises them).

The simulator (:mod:`circumnav_jax.sim.closed_loop`) runs every agent at once; a companion
computer runs one. This module cuts one agent out of the closed loop with the *same*
functions: :func:`closed_loop.agent_predict`, :func:`closed_loop.agent_update` and Algorithm 1's
:func:`uwb_preprocessing.sample_step`; only the glue (named flat leaves, the initial state,
the raw-sample buffer) is here. Each control period Delta t has two phases, because the
update needs the neighbours' messages of the same period (as in the simulator, where every
message of step k is delivered within step k):

* :func:`step_a` (at the period's deadline): Algorithm 1 on the raw UWB samples that
  arrived during the period (a buffer of ``R`` rows, NaN where no sample; a NaN sample is a
  no-op of Algorithm 1), the range d_ij,k to each neighbour (NaN when no sample arrived
  from it this period: the relative filter then predicts only), the DKF prior
  (eq:predictDKF) and the message to broadcast;
* :func:`step_b` (once the neighbours' messages of this period are in, or a collection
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
import numpy as np

from circumnav_jax.estimation import stereo, uwb_preprocessing
from circumnav_jax.sim.closed_loop import AgentState, ClosedLoopParams, Inbox, Message, OwnMeasurements, agent_predict, agent_update
from circumnav_jax.estimation.event_triggered_dkf import TargetFilter, ci_dkf
from circumnav_jax.sim.open_loop import neighbour_table
from circumnav_jax.estimation.relative_kf import RelativeFilter, modified_kf
from circumnav_jax.sim.scenario import Params
from circumnav_jax.estimation.stereo import CameraParams

__all__ = ["Layout", "layout", "packing", "pack", "unpack", "AgentFunctions", "agent_functions", "default_inputs",
           "DTYPES", "NEVER"]

NEVER = 10 ** 6  # phase age of an agent never heard of (as the simulator's absent agents)
DTYPES = ("float64", "int32", "bool")


class Layout(NamedTuple):
    """Ordered (name, shape, dtype) lists of every function's inputs and outputs."""

    state: list
    init_in: list
    a_in: list
    a_out: list
    b_in: list
    b_out: list
    message: list
    detect_in: list
    detect_out: list


def _msg_leaves(N: int, lead=()):
    f, i = "float64", "int32"
    out = [("theta", lead, f), ("u_prev.x", lead, f), ("u_prev.y", lead, f), ("delta.x", lead, f),
           ("delta.y", lead, f)]
    out += [(f"prior.{k}", lead, f) for k in range(14)]
    out += [("q.x", lead, f), ("q.y", lead, f)] + [(f"R_q.{k}", lead, f) for k in range(3)]
    out += [("phase_table", lead + (N,), f), ("phase_age", lead + (N,), i)]
    return out


def packing(items) -> dict:
    """The packed layout of (name, shape, dtype) items: one vector per dtype of :data:`DTYPES`,
    ``sizes`` per dtype and ``fields`` [name, dtype, offset, shape] (C order) in item order."""
    size = {t: 0 for t in DTYPES}
    fields = []
    for name, shape, dtype in items:
        if dtype not in size:
            raise ValueError(f"leaf {name!r}: dtype {dtype} is not one of {DTYPES}")
        fields.append([name, dtype, size[dtype], list(shape)])
        size[dtype] += int(np.prod(shape, dtype=np.int64))
    return {"sizes": size, "fields": fields}


def unpack(vecs, pk: dict, lead=()) -> dict:
    """The named leaves of packed vectors ``vecs`` (one per dtype; jnp or numpy), each with
    leading axes ``lead`` (a table of packed records, e.g. the inbox (M, size))."""
    by = dict(zip(DTYPES, vecs))
    out = {}
    for name, dtype, off, shape in pk["fields"]:
        n = int(np.prod(shape, dtype=np.int64))
        a = by[dtype][..., off:off + n]
        out[name] = a.reshape(tuple(lead) + tuple(shape))
    return out


def pack(d: dict, pk: dict, lead=()):
    """Packed vectors (one per dtype) of the named leaves ``d`` (jnp), leading axes ``lead``."""
    parts = {t: [] for t in DTYPES}
    for name, dtype, _, shape in pk["fields"]:
        parts[dtype].append(jnp.asarray(d[name], dtype).reshape(tuple(lead) + (-1,)))
    return tuple(jnp.concatenate(parts[t], -1) if parts[t] else jnp.zeros(tuple(lead) + (0,), t) for t in DTYPES)


def layout(n_agents: int, uwb_samples: int) -> Layout:
    """The named leaves of one agent of an ``n_agents`` swarm; ``uwb_samples``: rows of the
    raw-sample buffer per period (at least the UWB rate x Delta t, with room for jitter).

    Every input and output list starts with the state, so that packed (:func:`packing`) the
    state is the same prefix of every function's float64 and int32 vectors; the message is a
    packed record (``msg.f64``, ``msg.i32``; the inbox (M, size) tables of them) in the
    order of ``layout.message``, so the runtime moves it as two slices.
    """
    N, M, R = n_agents, n_agents - 1, uwb_samples
    f, i = "float64", "int32"
    state = [(f"rel.{k}", (M,), f) for k in range(15)] + [("rel.15", (M,), i)]
    state += [(f"dkf.{k}", (), f) for k in range(14)]
    state += [("theta", (), f), ("psi", (), f), ("u.x", (), f), ("u.y", (), f), ("age", (M,), i),
              ("phase_table", (N,), f), ("phase_age", (N,), i), ("u_rx.x", (M,), f), ("u_rx.y", (M,), f),
              ("uwb.d", (M,), f), ("uwb.n_rejected", (M,), i)]
    st = [("state." + n, s, d) for n, s, d in state]
    message = _msg_leaves(N)
    msz = packing(message)["sizes"]
    msg = [("msg.f64", (msz[f],), f), ("msg.i32", (msz[i],), i)]
    meas = [("delta.x", (), f), ("delta.y", (), f), ("psi", (), f), ("q.x", (), f), ("q.y", (), f),
            ("R_q.0", (), f), ("R_q.1", (), f), ("R_q.2", (), f)]
    idx = [("index", (), i)]
    init_in = idx + [("p_rel.x", (M,), f), ("p_rel.y", (M,), f), ("psi", (), f), ("q.x", (), f), ("q.y", (), f),
                     ("R_q.0", (), f), ("R_q.1", (), f), ("R_q.2", (), f)]
    a_in = st + idx + [("uwb_raw", (R, M), f)] + meas
    a_out = st + [("d", (M,), f)] + msg
    b_in = st + idx + [("d", (M,), f)] + meas + [("own.f64", (msz[f],), f), ("own.i32", (msz[i],), i)]
    b_in += [("received", (M,), "bool"), ("inbox.f64", (M, msz[f]), f), ("inbox.i32", (M, msz[i]), i)]
    b_out = st + [("u.x", (), f), ("u.y", (), f), ("u_psi", (), f), ("u1.x", (), f), ("u1.y", (), f),
                  ("u2.x", (), f), ("u2.y", (), f), ("n_live", (), i), ("dkf_mode", (), i)]
    detect_in = [("u_px", (), f), ("v_px", (), f), ("depth_m", (), f), ("psi", (), f)]
    detect_out = [("q.x", (), f), ("q.y", (), f), ("R_q.0", (), f), ("R_q.1", (), f), ("R_q.2", (), f)]
    return Layout(state, init_in, a_in, a_out, b_in, b_out, message, detect_in, detect_out)


def _state_from(d, prefix=""):
    g = lambda n: d[prefix + n]  # noqa: E731
    ag = AgentState(rel=tuple(g(f"rel.{k}") for k in range(16)), dkf=tuple(g(f"dkf.{k}") for k in range(14)),
                    theta=g("theta"), psi=g("psi"), u=(g("u.x"), g("u.y")), age=g("age"),
                    phase_table=g("phase_table"), phase_age=g("phase_age"), u_rx=(g("u_rx.x"), g("u_rx.y")))
    return ag, uwb_preprocessing.UwbState(g("uwb.d"), g("uwb.n_rejected"))


def _state_to(ag: AgentState, uwb, prefix=""):
    out = {f"{prefix}rel.{k}": v for k, v in enumerate(ag.rel)}
    out.update({f"{prefix}dkf.{k}": v for k, v in enumerate(ag.dkf)})
    out.update({prefix + "theta": ag.theta, prefix + "psi": ag.psi, prefix + "u.x": ag.u[0], prefix + "u.y": ag.u[1],
                prefix + "age": ag.age, prefix + "phase_table": ag.phase_table, prefix + "phase_age": ag.phase_age,
                prefix + "u_rx.x": ag.u_rx[0], prefix + "u_rx.y": ag.u_rx[1], prefix + "uwb.d": uwb.d,
                prefix + "uwb.n_rejected": uwb.n_rejected})
    return out


def _msg_to(msg: Message, prefix=""):
    out = {prefix + "theta": msg.theta, prefix + "u_prev.x": msg.u_prev[0], prefix + "u_prev.y": msg.u_prev[1],
           prefix + "delta.x": msg.delta[0], prefix + "delta.y": msg.delta[1]}
    out.update({f"{prefix}prior.{k}": v for k, v in enumerate(msg.prior)})
    out.update({prefix + "q.x": msg.q[0], prefix + "q.y": msg.q[1]})
    out.update({f"{prefix}R_q.{k}": v for k, v in enumerate(msg.R_q)})
    out.update({prefix + "phase_table": msg.phase_table, prefix + "phase_age": msg.phase_age})
    return out


def _msg_from(d, prefix=""):
    g = lambda n: d[prefix + n]  # noqa: E731
    return Message(theta=g("theta"), u_prev=(g("u_prev.x"), g("u_prev.y")), delta=(g("delta.x"), g("delta.y")),
                   prior=tuple(g(f"prior.{k}") for k in range(14)), q=(g("q.x"), g("q.y")),
                   R_q=tuple(g(f"R_q.{k}") for k in range(3)), phase_table=g("phase_table"), phase_age=g("phase_age"))


def _meas(d, dist):
    return OwnMeasurements(d=dist, delta=(d["delta.x"], d["delta.y"]), psi=d["psi"], q=(d["q.x"], d["q.y"]),
                           R_q=(d["R_q.0"], d["R_q.1"], d["R_q.2"]))


class AgentFunctions(NamedTuple):
    """init, step_a, step_b, detect: dict -> dict functions on the named leaves of :func:`layout`."""

    layout: Layout
    init: object
    step_a: object
    step_b: object
    detect: object


def agent_functions(n_agents: int, params: Params, cl: ClosedLoopParams, *, dt: float = 0.1, uwb_samples: int = 40,
                    uwb_reset_after: int = 20, rel_filter: RelativeFilter | None = None,
                    dkf_filter: TargetFilter | None = None, camera: CameraParams | None = None) -> AgentFunctions:
    """The three per-agent functions of an ``n_agents`` swarm with the given parameters
    (the closed loop's defaults: the modified KF and the covariance-intersection DKF).

    init(index, p_rel (M, 2 leaves): initial guesses of p_i - p_j, psi, q, R_q): the state as
      the simulator starts it (relative filters at the guess with P0 = rel_init_sigma^2, the
      DKF at the first stereo measurement or at the agent with 25 m^2 when the target is not
      seen, theta from the own bearing), except that the other agents' phases are unknown
      (age NEVER) until their first message.
    step_a, step_b: the two phases of a period (module docstring).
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

    def step_a(d):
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

    def step_b(d):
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
                          typed(step_a, lay.a_in, lay.a_out), typed(step_b, lay.b_in, lay.b_out),
                          typed(detect, lay.detect_in, lay.detect_out))


def default_inputs(lay_items, fill=None) -> dict:
    """Zeros (or ``fill``) of every (name, shape, dtype) in a layout list: for warm-up and tests."""
    return {n: np.full(s, 0 if fill is None else fill, dtype=t) for n, s, t in lay_items}
