"""One agent's loop logic without sockets (:class:`AgentCore`): sensor ingestion, the two
phases around the exported step functions, the failsafe decision (the :class:`Command` to
fly, mode FORMATION / HOLD / SEARCH), and the neighbour-link schema of the artifacts
(:func:`link_schema`). The real-time loop that owns it is :class:`.runtime.Runtime`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import link as link_mod
from .artifacts import Artifacts
from .runtime_config import FailsafeConfig

__all__ = ["FORMATION", "HOLD", "SEARCH", "MEAS", "Command", "AgentCore", "link_schema"]


FORMATION, HOLD, SEARCH = "formation", "hold", "search"
MEAS = ("delta.x", "delta.y", "psi", "q.x", "q.y", "R_q.0", "R_q.1", "R_q.2")  # scalar inputs of both phases


def link_schema(manifest: dict) -> link_mod.Schema:
    """The neighbour-link schema of the artifacts with this manifest: the tick k, the packed
    message (float64 part with NaN sent as 0 and a finiteness flag per entry, int32 part as
    floats)."""
    ps = manifest["message_packing"]["sizes"]
    return link_mod.Schema([("step", ()), ("msg_f64", (ps["float64"],)), ("finite", (ps["float64"],)),
                            ("msg_i32", (ps["int32"],))])


@dataclass
class Command:
    mode: str  # formation / hold / search
    u: np.ndarray  # (2,) acceleration to fly (zeros in hold)
    psi_sp: float  # yaw setpoint (ENU)
    reason: str = ""


class AgentCore:
    """One agent's loop state and logic between its sensors and the exported functions (no
    sockets; time passed in): raw-range buffer, latest detection, neighbour messages by
    tick, the agent state (packed), the two phases and the failsafe decision."""

    def __init__(self, art: Artifacts, agent_id: int, initial_positions, fs: FailsafeConfig | None = None,
                 log=None):
        self.art = art
        self.N = art.n_agents
        self.i = int(agent_id)
        if not 0 <= self.i < self.N:
            raise ValueError(f"agent_id {agent_id} outside 0..{self.N - 1} for {self.N}-agent artifacts")
        p0 = np.asarray(initial_positions, dtype=np.float64)
        if p0.shape != (self.N, 2) or not np.all(np.isfinite(p0)):
            raise ValueError(f"initial_positions must be {self.N} finite (x, y) pairs, got shape {p0.shape}")
        self.p0 = p0
        self.fs = fs or FailsafeConfig()
        self.log = log
        self.dt = art.dt
        self.nbr = [j for j in range(self.N) if j != self.i]
        self.slot = {j: m for m, j in enumerate(self.nbr)}
        self.M = self.N - 1
        self.R = art.uwb_samples
        self.raw = np.full((self.R, self.M), np.nan)
        self.n_raw = np.zeros(self.M, dtype=int)
        ss = art.manifest["state_sizes"]
        self.Sf, self.Si = ss["float64"], ss["int32"]
        mp = art.manifest["message_packing"]
        self.Ff, self.Fi = mp["sizes"]["float64"], mp["sizes"]["int32"]
        self.state_f = self.state_i = None
        self.det = None  # (t, visible, q (2,), R (3,))
        self.messages: dict[int, dict[int, tuple]] = {}  # tick -> sender -> (f64, i32)
        self.last_pos = None
        self.last_range_t = -math.inf
        self.last_target_t = -math.inf
        self.t_started = None
        self.mode = FORMATION
        self.fault_since = None
        self.active: set[str] = set()
        self.events: list[dict] = []
        self.counts = {"uwb_samples": 0, "uwb_overflow": 0, "uwb_before_start": 0, "uwb_unknown_peer": 0, "detections": 0,
                       "messages": 0, "messages_late": 0, "non_finite": 0, "tick_errors": 0, "received": 0}
        self._pending = None
        self.last_cmd = None
        self.log_queue: list = []
        # offsets into the float64 vectors, looked up once
        self._meas_idx_a = _f64_offsets(art.predict.inputs, MEAS)
        self._meas_idx_b = _f64_offsets(art.update.inputs, MEAS)
        out_b = art.update.outputs  # the state prefix is the same in every function's vectors
        self._u_idx = _f64_offsets(out_b, ("state.u.x", "state.u.y"))
        self._psi_idx = int(_f64_offsets(out_b, ("state.psi",))[0])
        self._check_idx = _f64_offsets(out_b, ["state.theta"] + [f"state.dkf.{k}" for k in range(14)])
        self._q_offsets = tuple(_f64_offsets(art.manifest["message_packing"], ("q.x", "q.y")))

    # -- ingestion ---------------------------------------------------------------------------
    def add_range(self, peer: int, r: float, now: float) -> None:
        m = self.slot.get(int(peer))
        if m is None:
            self.counts["uwb_unknown_peer"] += 1
            return
        if self.state_f is None:  # before t0 nothing consumes them
            self.counts["uwb_before_start"] += 1
            return
        if self.n_raw[m] >= self.R:
            self.counts["uwb_overflow"] += 1
            return
        self.raw[self.n_raw[m], m] = r
        self.n_raw[m] += 1
        self.counts["uwb_samples"] += 1
        if math.isfinite(r):
            self.last_range_t = now

    def clear_ranges(self) -> None:
        self.raw[...] = np.nan
        self.n_raw[...] = 0

    def add_detection(self, visible: bool, q, R_q, t: float) -> None:
        self.det = (float(t), bool(visible), np.asarray(q, np.float64), np.asarray(R_q, np.float64))
        self.counts["detections"] += 1

    def add_message(self, sender: int, fields: dict, current_tick: int | None) -> None:
        if int(sender) not in self.slot:
            return
        k = int(fields["step"])
        if current_tick is not None and k < current_tick:
            self.counts["messages_late"] += 1  # its tick's update phase is done: lost, as in the simulator
            return
        f64 = np.where(fields["finite"] > 0.5, fields["msg_f64"], np.nan)
        i32 = np.round(fields["msg_i32"]).astype(np.int32)
        self.messages.setdefault(k, {})[int(sender)] = (f64, i32)
        self.counts["messages"] += 1

    def have_all(self, k: int, live: list) -> bool:
        got = self.messages.get(k, {})
        return all(j in got for j in live if j in self.slot)

    # -- flight log and events ---------------------------------------------------------------
    def _log(self, kind, arrays, meta):
        """Queue a flight-log record (written by :meth:`flush_log` after the setpoint is out)."""
        if self.log is not None:
            self.log_queue.append((kind, arrays, meta))

    def flush_log(self) -> None:
        q, self.log_queue = self.log_queue, []
        for kind, arrays, meta in q:
            try:
                self.log.write(kind, arrays, meta)
            except Exception as e:  # noqa: BLE001 - a full disk must not stop the flight
                self.counts["log_errors"] = self.counts.get("log_errors", 0) + 1
                self.events.append({"t": meta.get("t"), "agent": self.i, "event": "log_error", "reason": repr(e)})

    def event(self, now: float, name: str, reason: str) -> None:
        e = {"t": float(now), "t_rel": None if self.t_started is None else float(now - self.t_started),
             "agent": self.i, "event": name, "reason": reason}
        self.events.append(e)
        self._log("event", {}, e)

    def _set(self, now, name, on, reason=""):
        if on and name not in self.active:
            self.active.add(name)
            self.event(now, name, reason)
        elif not on and name in self.active:
            self.active.discard(name)
            self.event(now, name + "_cleared", reason or "condition cleared")

    # -- the two phases ----------------------------------------------------------------------
    def _measurements(self, now, pos, psi, fresh_pos):
        if fresh_pos and self.last_pos is not None:
            delta = pos[:2] - self.last_pos[:2]
        else:
            delta = np.full(2, np.nan)
        if fresh_pos:
            self.last_pos = pos.copy()
        d = self.det
        if d is not None and d[1] and now - d[0] <= self.fs.detection_max_age_s and np.all(np.isfinite(d[2])):
            q, R = d[2], d[3]
            self.last_target_t = now
        else:
            q, R = np.full(2, np.nan), np.array([1.0, 0.0, 1.0])
        return {"delta.x": delta[0], "delta.y": delta[1], "psi": psi, "q.x": q[0], "q.y": q[1],
                "R_q.0": R[0], "R_q.1": R[1], "R_q.2": R[2]}

    def initialise(self, now: float, pos, psi: float) -> None:
        """The agent state at t0 (init): relative filters from the surveyed launch layout."""
        f = self.art.init
        meas = self._measurements(now, pos, psi, pos is not None and np.all(np.isfinite(pos)))
        d = {"index": self.i, "p_rel.x": self.p0[self.i, 0] - self.p0[self.nbr, 0],
             "p_rel.y": self.p0[self.i, 1] - self.p0[self.nbr, 1], "psi": psi if math.isfinite(psi) else 0.0,
             "q.x": meas["q.x"], "q.y": meas["q.y"], "R_q.0": meas["R_q.0"], "R_q.1": meas["R_q.1"],
             "R_q.2": meas["R_q.2"]}
        f.set_inputs(d)
        f.run()
        self.state_f = f.out_bufs[0][:self.Sf].copy()
        self.state_i = f.out_bufs[1][:self.Si].copy()
        self.t_started = now
        self.last_range_t = self.last_target_t = now
        self._log("init", _vectors(f), {"t": now, "agent": self.i})

    def phase_a(self, k: int, now: float, pos, psi: float, fresh: bool) -> dict | None:
        """Algorithm 1, the DKF prior and the message of tick k; returns the link fields (NaN
        entries sent as 0 with a finiteness flag)."""
        f = self.art.predict
        meas = self._measurements(now, pos, psi, fresh)
        f.in_bufs[0][:self.Sf] = self.state_f
        f.in_bufs[1][:self.Si] = self.state_i
        inp = f.inp
        inp["index"][...] = self.i
        inp["uwb_raw"][...] = self.raw
        f.in_bufs[0][self._meas_idx_a] = [meas[n] for n in MEAS]
        self.raw[...] = np.nan
        self.n_raw[...] = 0
        out = f.run()
        self._log("predict", _vectors(f), {"k": k, "t": now})
        msg_f = np.array(out["msg.f64"])
        msg_i = np.array(out["msg.i32"])
        self._pending = (k, meas, np.array(out["d"]), msg_f, msg_i, f.out_bufs[0][:self.Sf].copy(),
                         f.out_bufs[1][:self.Si].copy())
        fin = np.isfinite(msg_f)
        return {"step": float(k), "msg_f64": np.where(fin, msg_f, 0.0), "finite": fin.astype(np.float64),
                "msg_i32": msg_i.astype(np.float64)}

    def phase_b(self, k: int, now: float, fresh_pos: bool, fresh_att: bool, flying: bool = True) -> Command:
        """Filters, liveness, oscillator and control of tick k with the messages in; the
        command to fly after the failsafe rules."""
        f = self.art.update
        kk, meas, dist, msg_f, msg_i, sf, si = self._pending
        assert kk == k
        got = self.messages.pop(k, {})
        for old in [t for t in self.messages if t < k]:
            del self.messages[old]
        f.in_bufs[0][:self.Sf] = sf
        f.in_bufs[1][:self.Si] = si
        inp = f.inp
        inp["index"][...] = self.i
        inp["d"][...] = dist
        f.in_bufs[0][self._meas_idx_b] = [meas[n] for n in MEAS]
        inp["own.f64"][...] = msg_f
        inp["own.i32"][...] = msg_i
        rx = inp["received"]
        rx[...] = False
        fin, fi = inp["inbox.f64"], inp["inbox.i32"]
        fin[...] = 0.0
        fi[...] = 0
        qx, qy = self._q_offsets
        for j, (vf, vi) in got.items():
            m = self.slot[j]
            rx[m] = True
            fin[m] = vf
            fi[m] = vi
            if math.isfinite(vf[qx]) and math.isfinite(vf[qy]):
                self.last_target_t = now
        self.counts["received"] += len(got)
        out = f.run()
        self._log("update", _vectors(f), {"k": k, "t": now})
        u = np.array([out["u.x"], out["u.y"]], dtype=np.float64).reshape(2)
        u_psi = float(out["u_psi"])
        new_f = f.out_bufs[0][:self.Sf].copy()
        new_i = f.out_bufs[1][:self.Si].copy()
        ok = bool(np.all(np.isfinite(u)) and math.isfinite(u_psi) and np.all(np.isfinite(new_f[self._check_idx])))
        psi = meas["psi"]
        if not ok:
            self.counts["non_finite"] += 1
            self._set(now, "non_finite", True, f"tick {k}: non-finite step output (u={u.tolist()}, u_psi={u_psi}); "
                                               f"step discarded, hold")
            cmd = Command(HOLD, np.zeros(2), psi if math.isfinite(psi) else self._last_psi(), "non_finite")
            self._keep_zero_u()
            return self._finish(now, cmd)
        self._set(now, "non_finite", False)
        self.state_f, self.state_i = new_f, new_i
        stale = not (fresh_pos and fresh_att)
        self._set(now, "telemetry_stale", stale, "position or attitude older than "
                  f"{self.fs.stale_periods:g} periods: zero-velocity hold")
        uwb_lost = now - self.last_range_t > self.fs.uwb_timeout_s
        self._set(now, "uwb_lost", uwb_lost, f"no UWB range for {self.fs.uwb_timeout_s:g} s: filters predict; hold")
        no_target = now - self.last_target_t > self.fs.target_timeout_s
        self._set(now, "no_target", no_target, f"no target measurement from anyone for {self.fs.target_timeout_s:g} s:"
                  " hold and search")
        if stale or uwb_lost:
            cmd = Command(HOLD, np.zeros(2), psi if math.isfinite(psi) else self._last_psi(),
                          "telemetry_stale" if stale else "uwb_lost")
        elif no_target:
            cmd = Command(SEARCH, np.zeros(2), psi + self.fs.search_yaw_rate * self.dt, "no_target")
        else:
            cmd = Command(FORMATION, u, psi + u_psi)
        if cmd.mode != FORMATION or not flying:
            self._keep_zero_u()
        return self._finish(now, cmd)

    def _finish(self, now, cmd):
        if cmd.mode == FORMATION:
            self.fault_since = None
        elif self.fault_since is None:
            self.fault_since = now
        self.mode = cmd.mode
        self.last_cmd = cmd
        return cmd

    def persistent_fault(self, now) -> bool:
        return self.fault_since is not None and now - self.fault_since >= self.fs.persist_s

    def _keep_zero_u(self):
        """The command being flown is a hold: the state's u (u_i,k-1 of the filters) is zero."""
        self.state_f[self._u_idx] = 0.0

    def _last_psi(self):
        return float(self.state_f[self._psi_idx])


def _f64_offsets(packing: dict, names) -> np.ndarray:
    """Offsets of the named scalar float64 leaves in a packing (manifest ``inputs``/``outputs``)."""
    off = {n: o for n, t, o, s in packing["fields"] if t == "float64" and not s}
    return np.array([off[n] for n in names])


def _vectors(f) -> dict:
    """A function call's packed inputs and outputs for the flight log (copies; exact bits)."""
    return {"in.f64": f.in_bufs[0].copy(), "in.i32": f.in_bufs[1].copy(), "in.bool": f.in_bufs[2].copy(),
            "out.f64": f.out_bufs[0].copy(), "out.i32": f.out_bufs[1].copy(), "out.bool": f.out_bufs[2].copy()}
