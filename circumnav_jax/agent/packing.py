"""The named flat leaves of one agent's exported functions, and their packing into one vector per dtype.

Every quantity the onboard runtime exchanges with the exported functions is a named
float64/int32/bool array; :func:`layout` lists them with their shapes for an N-agent swarm,
:func:`packing` lays a list of them out in one vector per dtype (:data:`DTYPES`), and
:func:`pack`/:func:`unpack` convert between the named dict and those vectors. The
conversions between the named leaves and the agent's types (:mod:`circumnav_jax.agent.messages`)
are here too.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from circumnav_jax.agent.messages import AgentState, Message, OwnMeasurements
from circumnav_jax.estimation import uwb_preprocessing

__all__ = ["NEVER", "DTYPES", "Layout", "packing", "unpack", "pack", "layout", "default_inputs"]


NEVER = 10 ** 6  # phase age of an agent never heard of (as the simulator's absent agents)

DTYPES = ("float64", "int32", "bool")


class Layout(NamedTuple):
    """Ordered (name, shape, dtype) lists of every function's inputs and outputs."""

    state: list
    init_in: list
    predict_in: list
    predict_out: list
    update_in: list
    update_out: list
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
    predict_in = st + idx + [("uwb_raw", (R, M), f)] + meas
    predict_out = st + [("d", (M,), f)] + msg
    update_in = st + idx + [("d", (M,), f)] + meas + [("own.f64", (msz[f],), f), ("own.i32", (msz[i],), i)]
    update_in += [("received", (M,), "bool"), ("inbox.f64", (M, msz[f]), f), ("inbox.i32", (M, msz[i]), i)]
    update_out = st + [("u.x", (), f), ("u.y", (), f), ("u_psi", (), f), ("u1.x", (), f), ("u1.y", (), f),
                  ("u2.x", (), f), ("u2.y", (), f), ("n_live", (), i), ("dkf_mode", (), i)]
    detect_in = [("u_px", (), f), ("v_px", (), f), ("depth_m", (), f), ("psi", (), f)]
    detect_out = [("q.x", (), f), ("q.y", (), f), ("R_q.0", (), f), ("R_q.1", (), f), ("R_q.2", (), f)]
    return Layout(state, init_in, predict_in, predict_out, update_in, update_out, message, detect_in, detect_out)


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


def default_inputs(lay_items, fill=None) -> dict:
    """Zeros (or ``fill``) of every (name, shape, dtype) in a layout list: for warm-up and tests."""
    return {n: np.full(s, 0 if fill is None else fill, dtype=t) for n, s, t in lay_items}
