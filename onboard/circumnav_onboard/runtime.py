"""The onboard runtime: one quadrotor's real-time loop around the exported step functions.

``python -m circumnav_onboard.runtime CONFIG.json`` (or :func:`main`). Never imports
``circumnav_jax``: it flies the artifacts of ``circumnav export`` (:mod:`.artifacts`).

Start-up, in order: load the artifacts (sha256 and x64 checks), compile them ahead of time
and warm them up; only then open the links, print ``READY`` and take the start time t0
(config ``t0``, else a ``START <t0>`` line on stdin: every agent of the swarm gets the same
t0, so the tick numbers k = (t - t0) / dt agree; clocks must be synchronised). From
t0 - ``preflight_s`` it streams hold setpoints and runs PX4's offboard handshake
(:class:`.px4.OffboardHandshake`: >= 1 s of setpoints, DO_SET_MODE OFFBOARD, the mode
confirmed from HEARTBEAT, ARM with its COMMAND_ACK); at t0 the agent state is initialised
(surveyed launch positions give the relative filters' first guesses) and the formation runs.

One period (dt = 0.1 s) on absolute deadlines t_k = t0 + k dt:

1. wake at t_k (the wake-up jitter is measured against t_k); drain the sockets: PX4
   telemetry, the sensor feed (UWB ranges go into the period's raw buffer as they come,
   detections keep the latest), neighbour messages;
2. phase A (:func:`step_a`): Algorithm 1 on the buffered ranges, the DKF prior, the message;
   the message goes out on the neighbour link with its tick number k;
3. collect the neighbours' messages of tick k until all live neighbours have spoken or
   ``collect_s`` has passed (a later one counts as lost, as a lost packet in the simulator);
4. phase B (:func:`step_b`): filters, liveness, oscillator, formation and yaw control; the
   acceleration u becomes the setpoint v_sp = v + u dt with feed-forward a = u and the yaw
   psi + u_psi (:meth:`.px4.Px4Link.send_setpoint`, ENU -> NED at that edge only);
5. sleep (in select on the sockets) until t_{k+1}; a period whose work ends after its
   successor's deadline is an overrun and the missed deadlines are skipped.

Per-step latency is the time of the two phases (packing, the compiled calls, unpacking and
the checks); the loop's state lives in :class:`AgentCore`, owned by the loop. The loop runs
at SCHED_FIFO priority when the system allows it, and Python's garbage collector runs only
between steps.

Failsafes (each logged to the flight log and ``events`` with a reason, on entry and exit):

* ``telemetry_stale``: position or attitude older than 3 periods -> zero-velocity hold
  setpoints (and the state's u, the command being flown, is zero);
* ``uwb_lost``: no range sample from any neighbour for ``uwb_timeout_s`` -> the filters
  predict (a period without samples gives d = NaN: prediction only), then hold;
* ``no_target``: no target measurement from this agent or any neighbour for
  ``target_timeout_s`` -> hold position and turn at ``search_yaw_rate`` to search;
* ``non_finite``: a step output (command, phase, DKF) not finite -> nothing derived from it is
  sent, the step is discarded (the previous state kept) and a hold setpoint goes out;
* ``persistent_fault``: any of these for ``persist_s`` without a break -> request Hold
  (AUTO.LOITER) from PX4 and stop streaming setpoints;
* ``offboard_lost``: PX4 left OFFBOARD (e.g. its offboard-loss failsafe, or the pilot) ->
  logged; the runtime never re-engages by itself;
* ``neighbour_lost`` / ``neighbour_back``: the link's timeout (the step's own liveness
  re-derives N and G from the same silence);
* SIGINT/SIGTERM -> request Hold, write the statistics, close the log: a clean stop.

No exception escapes a step: a failure inside a tick is logged as ``tick_error`` and
treated as a non-finite output.
"""

from __future__ import annotations

import gc
import json
import math
import os
import select
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from . import feed as feed_mod
from . import link as link_mod
from .artifacts import Artifacts, load_artifacts

__all__ = ["FailsafeConfig", "RuntimeConfig", "AgentCore", "Command", "Runtime", "link_schema", "main"]

FORMATION, HOLD, SEARCH = "formation", "hold", "search"
MEAS = ("delta.x", "delta.y", "psi", "q.x", "q.y", "R_q.0", "R_q.1", "R_q.2")  # scalar inputs of both phases


@dataclass
class FailsafeConfig:
    stale_periods: float = 3.0
    uwb_timeout_s: float = 2.0
    target_timeout_s: float = 3.0
    persist_s: float = 5.0
    search_yaw_rate: float = 0.5
    detection_max_age_s: float = 0.15


@dataclass
class RuntimeConfig:
    agent_id: int
    artifacts: str
    initial_positions: list  # (N, 2) surveyed ENU launch positions of every agent (m)
    mavlink: str = "udpin:127.0.0.1:14540"
    link: dict = field(default_factory=dict)  # circumnav_onboard.link.link_from_config keys
    feed_bind: str = "127.0.0.1:0"
    # this agent's LinkTrack on a serial port: {"port": "/dev/ttyUSB0", "baudrate": 921600,
    # "module_id": 1, "agents": {"2": 1, "3": 2}} (LinkTrack id -> agent id); None: ranges
    # come on the sensor feed only (the SITL)
    uwb_serial: dict | None = None
    # the detector's messages (circumnav_onboard.detection, binary or JSON over UDP), turned
    # into q_i0 by the exported ``detect`` function with the current yaw: {"bind":
    # "127.0.0.1:14700", "camera_id": 0, "max_age_s": 0.2, "min_confidence": 0.5}; None:
    # q_i0 comes on the sensor feed (the SITL)
    detections: dict | None = None
    t0: float | None = None
    duration_s: float | None = None
    preflight_s: float = 3.0
    collect_s: float = 0.03
    altitude_m: float = 2.0
    log: str | None = None
    stats: str | None = None
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    test_faults: dict = field(default_factory=dict)  # test hooks, documented in FAULT_HOOKS
    realtime_priority: int | None = 10  # SCHED_FIFO priority of the loop (None: the default scheduler)
    allow_placeholder_key: bool = False

    @classmethod
    def from_dict(cls, d: dict) -> "RuntimeConfig":
        d = {k: v for k, v in d.items() if not k.startswith("_")}
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"runtime config: unknown keys {unknown} (known: {sorted(known)})")
        for req in ("agent_id", "artifacts", "initial_positions"):
            if req not in d:
                raise ValueError(f"runtime config: {req!r} is required")
        fs = d.pop("failsafe", {}) or {}
        bad = sorted(set(fs) - set(FailsafeConfig.__dataclass_fields__))
        if bad:
            raise ValueError(f"runtime config: unknown failsafe keys {bad}")
        badf = sorted(set(d.get("test_faults", {})) - set(FAULT_HOOKS))
        if badf:
            raise ValueError(f"runtime config: unknown test_faults {badf} (known: {sorted(FAULT_HOOKS)})")
        return cls(failsafe=FailsafeConfig(**fs), **d)


FAULT_HOOKS = {
    "nan_step_input": "[t_from, t_to] seconds after t0: the yaw fed to the step functions is NaN (a corrupted "
                      "value past the input checks: the step's output is non-finite)",
    "drop_telemetry": "[t_from, t_to]: every MAVLink message from the vehicle is discarded (telemetry lost)",
    "mute_setpoints": "[t_from, t_to]: no setpoints are sent (the vehicle's offboard-loss failsafe fires)",
}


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


def _pct(xs, q):
    return float(np.percentile(xs, q)) if len(xs) else float("nan")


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
        self._meas_idx_a = _f64_offsets(art.step_a.inputs, MEAS)
        self._meas_idx_b = _f64_offsets(art.step_b.inputs, MEAS)
        out_b = art.step_b.outputs  # the state prefix is the same in every function's vectors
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
            self.counts["messages_late"] += 1  # its tick's phase B is done: lost, as in the simulator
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
        f = self.art.step_a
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
        self._log("step_a", _vectors(f), {"k": k, "t": now})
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
        f = self.art.step_b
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
        self._log("step_b", _vectors(f), {"k": k, "t": now})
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


def _realtime(priority):
    """SCHED_FIFO at ``priority`` for this process (Linux; needs CAP_SYS_NICE or root):
    (scheduler description, None) or ("SCHED_OTHER", why not)."""
    if priority is None:
        return "SCHED_OTHER", None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return f"SCHED_FIFO {int(priority)}", None
    except (AttributeError, OSError, PermissionError) as e:
        return "SCHED_OTHER", f"SCHED_FIFO {priority} refused ({e}); running with the default scheduler"


class Runtime:
    """The real-time loop with its sockets: PX4 (MAVLink), the neighbour link, the sensor feed."""

    def __init__(self, cfg: RuntimeConfig, art: Artifacts | None = None, clock=time.time):
        from . import px4 as px4_mod  # pymavlink: imported only when a vehicle is flown

        self.cfg = cfg
        self.clock = clock
        # real-time scheduling first, so that every thread XLA creates while loading inherits it
        self.scheduler, sched_note = _realtime(cfg.realtime_priority)
        self.art = art or load_artifacts(cfg.artifacts)
        if not self.art.warm:
            self.art.warm_up()
        self.log = None
        if cfg.log:
            from .flightlog import FlightLogWriter

            self.log = FlightLogWriter(cfg.log, {"agent": cfg.agent_id, "artifacts": os.path.abspath(cfg.artifacts),
                                                 "manifest_sha256": self.art.manifest_sha256,
                                                 "param_hash": self.art.manifest["param_hash"],
                                                 "n_agents": self.art.n_agents, "dt": self.art.dt,
                                                 "format": "circumnav-flightlog/1"})
        self.core = AgentCore(self.art, cfg.agent_id, cfg.initial_positions, cfg.failsafe, self.log)
        if sched_note:
            self.core.event(clock(), "realtime_unavailable", sched_note)
        lk = dict(cfg.link)
        lk.setdefault("own_id", cfg.agent_id)
        if int(lk["own_id"]) != cfg.agent_id:
            raise ValueError(f"link own_id {lk['own_id']} differs from agent_id {cfg.agent_id}")
        lk.setdefault("timeout_s", self.art.manifest.get("neighbour_timeout_s", 1.0))
        self.link = link_mod.link_from_config(lk, clock=clock, schema=link_schema(self.art.manifest),
                                              allow_placeholder_key=cfg.allow_placeholder_key)
        host, _, port = cfg.feed_bind.rpartition(":")
        self.feed = feed_mod.FeedReceiver(bind=(host, int(port)), own_id=cfg.agent_id)
        self.uwb = None
        self.detections = None
        if cfg.detections:
            from .detection import DetectionSource

            dc = dict(cfg.detections)
            if "detect" not in self.art.functions:
                raise ValueError("config 'detections' needs artifacts with the 'detect' function (re-export)")
            h, _, p = dc.get("bind", "127.0.0.1:14700").rpartition(":")
            self.detections = DetectionSource((h, int(p)), camera_id=dc.get("camera_id"))
            self._det_gate = (float(dc.get("max_age_s", 0.2)), float(dc.get("min_confidence", 0.5)))
        if cfg.uwb_serial:
            from .uwb_serial import DEFAULT_BAUDRATE, SerialRangeSource

            u = cfg.uwb_serial
            self.uwb = SerialRangeSource(u["port"], u["module_id"], u["agents"], u.get("baudrate", DEFAULT_BAUDRATE))
        self.px4_mod = px4_mod
        self.px4 = px4_mod.Px4Link(cfg.mavlink, sysid=cfg.agent_id + 1, target_system=cfg.agent_id + 1, clock=clock)
        self.handshake = px4_mod.OffboardHandshake(self.px4)
        self.stop_reason = None
        self.latency_ms: list[float] = []
        self.log_ms: list[float] = []
        self.phase_ms: list[tuple] = []
        self.jitter_ms: list[float] = []
        self.overruns = 0
        self.ticks = 0
        self.holding = False
        self.live_prev: set[int] = set()
        self.heard: set[int] = set()
        self._hb_mode_prev = None

    # -- io ----------------------------------------------------------------------------------
    def _drain(self, now, tick):
        try:
            if self._fault("drop_telemetry", now):
                while True:  # the link's receive side is dead: read and discard
                    try:
                        self.px4.conn.port.recv(65536)
                    except OSError:  # BlockingIOError: nothing left
                        break
            else:
                self.px4.poll(now)
        except Exception as e:  # noqa: BLE001 - the loop must not die on a malformed packet
            self.core.counts["tick_errors"] += 1
            self.core.event(now, "px4_poll_error", repr(e))
        for kind, f in self.feed.poll():
            if kind == "range":
                self.core.add_range(f["peer"], f["range"], now)
            elif kind == "detection":
                self.core.add_detection(f["visible"], f["q"], f["R_q"], f["timestamp"])
        for msg in self.link.poll(now):
            self.core.add_message(msg.sender, msg.fields, tick)
        if self.uwb is not None:
            for peer, r in self.uwb.poll():
                self.core.add_range(peer, r, now)
        if self.detections is not None:
            self._ingest_detections(now)

    def _ingest_detections(self, now):
        from .detection import is_fresh

        psi = self.px4.telemetry.psi_enu
        for det in self.detections.poll():
            if not is_fresh(det, now, *self._det_gate) or not math.isfinite(psi):
                self.core.counts["detections_rejected"] = self.core.counts.get("detections_rejected", 0) + 1
                continue
            out = self.art.detect({"u_px": det.u_px, "v_px": det.v_px, "depth_m": det.depth_m, "psi": psi})
            self.core.add_detection(True, [out["q.x"], out["q.y"]], [out["R_q.0"], out["R_q.1"], out["R_q.2"]],
                                    det.timestamp_s)

    def _wait_until(self, t_end, tick, until=None):
        fds = [self.px4.fileno(), self.link.fileno(), self.feed.fileno()]
        fds += [s.fileno() for s in (self.uwb, self.detections) if s is not None]
        while True:
            now = self.clock()
            if now >= t_end or self.stop_reason or (until is not None and until()):
                return now
            try:
                select.select(fds, [], [], max(0.0, t_end - now))
            except InterruptedError:
                pass
            self._drain(self.clock(), tick)

    def _on_signal(self, signum, frame):
        self.stop_reason = signal.Signals(signum).name

    def _fault(self, name, t):
        w = self.cfg.test_faults.get(name)
        return w is not None and self.core.t_started is not None and w[0] <= t - self.core.t_started < w[1]

    def _send(self, now, cmd: Command | None):
        if self.holding or self._fault("mute_setpoints", now):
            return
        tel = self.px4.telemetry
        z = self.cfg.altitude_m
        if cmd is None or cmd.mode != FORMATION:
            psi = None if cmd is None or not math.isfinite(cmd.psi_sp) else cmd.psi_sp
            self.px4.hold_setpoint(now, z_enu=z, psi_enu=psi)
            return
        v = tel.vel_enu[:2] + cmd.u * self.art.dt
        if not self.px4.send_setpoint(np.array([v[0], v[1], 0.0]), np.array([cmd.u[0], cmd.u[1], 0.0]),
                                      psi_enu=cmd.psi_sp, z_enu=z, now=now):
            self.core.event(now, "setpoint_refused", "a non-finite setpoint was not sent; hold instead")
            self.px4.hold_setpoint(now, z_enu=z)

    def _check_vehicle(self, now):
        st = self.handshake.step(now)
        if st == "failed" and "offboard_lost" not in self.core.active and self.handshake.reason:
            name = "offboard_lost" if self.handshake.event_time("offboard_lost") else "handshake_failed"
            self.core._set(now, name, True, self.handshake.reason)
        live = set(self.link.live_neighbours(now))
        for j in sorted(self.live_prev - live):
            self.core.event(now, "neighbour_lost", f"agent {j} silent for {self.link.timeout_s:g} s")
        for j in sorted(live - self.live_prev):
            if j in self.heard:
                self.core.event(now, "neighbour_back", f"agent {j} heard again")
        self.heard |= live
        self.live_prev = live

    # -- the loop ----------------------------------------------------------------------------
    def run(self) -> dict:
        cfg, dt = self.cfg, self.art.dt
        for s in (signal.SIGINT, signal.SIGTERM):
            try:
                signal.signal(s, self._on_signal)
            except ValueError:  # not the main thread (tests)
                pass
        print("READY", flush=True)
        t0 = cfg.t0
        if t0 is None:
            line = sys.stdin.readline().split()
            if len(line) != 2 or line[0] != "START":
                raise SystemExit(f"expected 'START <t0>' on stdin, got {line!r}")
            t0 = float(line[1])
        self.px4.request_message_intervals(50.0, self.clock())
        # no garbage collection inside a step: what exists now is frozen, the collector runs
        # only between steps, so that a collection never lands inside one
        gc.collect()
        gc.freeze()
        gc.disable()
        k = -int(round(cfg.preflight_s / dt))
        k_end = None if cfg.duration_s is None else int(round(cfg.duration_s / dt))
        stale = cfg.failsafe.stale_periods * dt
        while not self.stop_reason and (k_end is None or k < k_end):
            t_k = t0 + k * dt
            now = self._wait_until(t_k, k)
            if self.stop_reason:
                break
            if k >= 0:
                self.jitter_ms.append((now - t_k) * 1e3)
            self._drain(now, k)
            self.px4.heartbeat_if_due(now)
            if k < 0:
                self.core.clear_ranges()  # before t0 nothing consumes them
                self._send(now, None)
                self._check_vehicle(now)
                k += 1
                continue
            try:
                self._tick(k, t_k, stale)
            except Exception as e:  # noqa: BLE001 - no exception escapes a step
                self.core.counts["tick_errors"] += 1
                self.core.event(self.clock(), "tick_error", "".join(traceback.format_exception_only(type(e), e)).strip())
                self._send(self.clock(), None)
            self.ticks += 1
            gc.collect(2 if self.ticks % 600 == 0 else 1 if self.ticks % 50 == 0 else 0)  # idle time
            now = self.clock()
            k_next = k + 1
            if now > t0 + k_next * dt:
                self.overruns += 1
                k_next = int(math.floor((now - t0) / dt)) + 1
            k = k_next
        return self.stop()

    def _tick(self, k, t_k, stale):
        core = self.core
        now = self.clock()
        tel = self.px4.telemetry
        age_pos, age_att = self.px4.telemetry_age(now)
        fresh_pos, fresh_att = age_pos <= stale, age_att <= stale
        psi = tel.psi_enu if fresh_att and math.isfinite(tel.psi_enu) else float("nan")
        fresh_att = fresh_att and math.isfinite(psi)
        pos = tel.pos_enu if fresh_pos else np.full(3, np.nan)
        psi_in = psi if fresh_att else core._last_psi() if core.state_f is not None else 0.0  # stale: the last yaw
        if self._fault("nan_step_input", now):
            psi_in = float("nan")
        c0 = time.perf_counter()
        if core.state_f is None:
            core.initialise(now, pos, psi_in)
        wire = core.phase_a(k, now, pos, psi_in, fresh_pos)
        c1 = time.perf_counter()
        self.link.send(wire, now)
        live = self.link.live_neighbours(now)
        self._wait_until(t_k + self.cfg.collect_s, k, until=lambda: core.have_all(k, live))
        c2 = time.perf_counter()
        cmd = core.phase_b(k, self.clock(), fresh_pos, fresh_att,
                           flying=self.handshake.state == "active" and not self.holding)
        c3 = time.perf_counter()
        self.latency_ms.append(((c1 - c0) + (c3 - c2)) * 1e3)
        self.phase_ms.append(((c1 - c0) * 1e3, (c3 - c2) * 1e3))
        now = self.clock()
        self._send(now, cmd)
        self._check_vehicle(now)
        if self.log is not None:
            c4 = time.perf_counter()
            core.flush_log()
            self.log_ms.append((time.perf_counter() - c4) * 1e3)
        if not self.holding and core.persistent_fault(now):
            self.holding = True
            core.event(now, "persistent_fault", f"{sorted(core.active)} for {core.fs.persist_s:g} s: requesting Hold")
            self.px4.request_hold(now)

    def stop(self) -> dict:
        gc.enable()
        now = self.clock()
        if self.stop_reason:
            self.core.event(now, "stop", f"{self.stop_reason}: requesting Hold, clean stop")
        try:
            self.px4.request_hold(now)
        except Exception:  # noqa: BLE001
            pass
        st = self.stats()
        if self.cfg.stats:
            tmp = self.cfg.stats + ".tmp"
            with open(tmp, "w") as fh:
                json.dump(st, fh, indent=1)
            os.replace(tmp, self.cfg.stats)
        if self.log is not None:
            self.core.flush_log()
            self.log.write("stats", {}, {k: v for k, v in st.items() if k != "events"})
            self.log.close()
        for c in (self.link, self.feed, self.px4) + tuple(s for s in (self.uwb, self.detections) if s is not None):
            try:
                c.close()
            except Exception:  # noqa: BLE001
                pass
        return st

    def stats(self) -> dict:
        lat, jit = self.latency_ms, self.jitter_ms
        return {
            "agent": self.cfg.agent_id, "ticks": self.ticks, "overruns": self.overruns, "scheduler": self.scheduler,
            "step_latency_ms": {"p50": _pct(lat, 50), "p99": _pct(lat, 99), "max": max(lat) if lat else None},
            "jitter_ms": {"p50": _pct(jit, 50), "p99": _pct(jit, 99), "max": max(jit) if jit else None},
            "log_write_ms": {"p50": _pct(self.log_ms, 50), "p99": _pct(self.log_ms, 99)},
            "phase_a_ms": {"p50": _pct([a for a, _ in self.phase_ms], 50), "p99": _pct([a for a, _ in self.phase_ms], 99)},
            "phase_b_ms": {"p50": _pct([b for _, b in self.phase_ms], 50), "p99": _pct([b for _, b in self.phase_ms], 99)},
            "warmup_latency_ms": self.art.warmup_latency_ms, "counts": self.core.counts,
            "handshake": {"state": self.handshake.state, "reason": self.handshake.reason,
                          "events": self.handshake.events},
            "link_dropped": dict(self.link.dropped_counts), "feed_dropped": dict(self.feed.dropped_counts),
            "setpoints_sent": self.px4.setpoints_sent, "setpoints_refused": self.px4.refused_non_finite,
            "stop_reason": self.stop_reason, "events": self.core.events,
        }


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m circumnav_onboard.runtime CONFIG.json", file=sys.stderr)
        return 2
    with open(argv[0]) as fh:
        cfg = RuntimeConfig.from_dict(json.load(fh))
    rt = Runtime(cfg)
    st = rt.run()
    print(json.dumps({k: st[k] for k in ("agent", "ticks", "overruns", "step_latency_ms", "jitter_ms")}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
