"""The MAVLink reader under garbage and wrong messages (``circumnav faults``, section
``mavlink``).

The runtime's reader (:class:`circumnav_onboard.px4_link.Px4Link` ``.poll``, i.e.
:func:`circumnav_onboard.mavlink_io.drain_messages` on a real loopback UDP socket) gets a
genuine autopilot stream (system 1, component 1: LOCAL_POSITION_NED and ATTITUDE at 50 Hz,
ODOMETRY at 10 Hz, HEARTBEAT at 1 Hz, a moving vehicle, strictly increasing timestamps) on a
fake clock, mixed with, from a seeded Generator:

- garbage: datagrams of random bytes from 16 other ports (some sprinkled with the v1/v2
  start markers 0xFE/0xFD, some a real frame with a corrupted byte (bad CRC), some cut
  short), and garbage inside the genuine datagrams (before, after and between the genuine
  messages, and a fake start marker whose claimed length covers the genuine message);
- well-formed wrong messages (valid CRC), :data:`WRONG_KINDS`: another system, another
  component of the vehicle's system, ODOMETRY in another frame, stale (older or equal
  autopilot timestamp: delayed, replayed, duplicated, also while the telemetry has aged
  because the genuine stream paused), NaN fields, out-of-range values, a COMMAND_ACK for
  another target, an unused message type.

A shadow reader (another ``Px4Link``, the same parsing of each datagram) gets the same
datagrams in the same order without the wrong messages. After every step the two must agree
(telemetry, its times, the vehicle's mode and arming, the acks): a wrong message was accepted
when the reader used more messages than the shadow (``mavlink_wrong_accepted``) or when their
states differ (``wrong_changed_state``). The genuine fraction is the genuine messages the
reader used over those sent (garbage in the same datagram may cost some).
"""

from __future__ import annotations

import math
import select
import socket
import time
from collections import Counter

import numpy as np
from matplotlib.figure import Figure

__all__ = ["run_mavlink_faults", "figure", "WRONG_KINDS", "PLACEMENTS"]

WRONG_KINDS = ("other_system", "other_component", "other_frame", "stale", "nan", "out_of_range",
               "ack_other", "unused")
PLACEMENTS = ("alone", "prefix", "suffix", "between", "fake_marker")
STEP_S = 0.02


class _Clock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


def _snapshot(lk) -> tuple:
    t = lk.telemetry
    return (t.pos_enu.tobytes(), t.vel_enu.tobytes(), repr(t.psi_enu), repr(t.yaw_rate), t.t_pos, t.t_att,
            t.time_boot_ms_pos, t.time_boot_ms_att, lk.vehicle_custom_mode, lk.vehicle_base_mode, lk.armed,
            lk.t_heartbeat, tuple(sorted(lk.acks.items())))


class _Stream:
    """The genuine autopilot (system 1, component 1) and the messages of the wrong kinds."""

    def __init__(self, mavlink, rng):
        self.m, self.rng = mavlink, rng
        self.enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.others = {}
        self.boot_ms = 5000
        self.history: list[tuple[int, object]] = []  # (step, genuine message) for stale copies

    def _pack(self, msg, src=(1, 1)) -> bytes:
        if src == (1, 1):
            return msg.pack(self.enc)
        enc = self.others.get(src)
        if enc is None:
            enc = self.others[src] = self.m.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
        return msg.pack(enc)

    def _lpn(self, tb, p=None, v=None):
        p = self.rng.normal(0, 5, 3) if p is None else p
        v = self.rng.normal(0, 1, 3) if v is None else v
        return self.m.MAVLink_local_position_ned_message(int(tb), *map(float, p), *map(float, v))

    def _att(self, tb, yaw=None, r=None):
        yaw = float(self.rng.uniform(-math.pi, math.pi)) if yaw is None else yaw
        r = float(self.rng.normal(0, 0.3)) if r is None else r
        return self.m.MAVLink_attitude_message(int(tb), 0.01, -0.02, yaw, 0.0, 0.0, r)

    def _odo(self, tb, frame=None, child=None, p=None):
        m = self.m
        p = self.rng.normal(0, 5, 3) if p is None else p
        c, s = math.cos(0.3), math.sin(0.3)
        return m.MAVLink_odometry_message(int(tb) * 1000, m.MAV_FRAME_LOCAL_NED if frame is None else frame,
                                          m.MAV_FRAME_BODY_FRD if child is None else child, *map(float, p),
                                          [c, 0.0, 0.0, s], 0.5, 0.1, 0.0, 0.0, 0.0, 0.0,
                                          [math.nan] * 21, [math.nan] * 21)

    def _hb(self, base=None, custom=None):
        m = self.m
        base = (m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_SAFETY_ARMED) if base is None else base
        custom = (6 << 16) if custom is None else custom  # PX4 OFFBOARD
        return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, base, custom,
                                           m.MAV_STATE_ACTIVE, 3)

    def genuine(self, step: int) -> list[bytes]:
        """This step's genuine messages, each packed (the autopilot's clock moves 20 ms)."""
        self.boot_ms += 20
        tb, t = self.boot_ms, step * STEP_S
        p = np.array([3.0 * math.cos(0.2 * t), 3.0 * math.sin(0.2 * t), -2.0])
        v = np.array([-0.6 * math.sin(0.2 * t), 0.6 * math.cos(0.2 * t), 0.0])
        msgs = [self._lpn(tb, p, v), self._att(tb, 0.2 * t % (2 * math.pi) - math.pi, 0.2)]
        if step % 5 == 0:
            msgs.append(self._odo(tb, p=p))
        if step % 50 == 0:
            msgs.append(self._hb())
        for mm in msgs:
            self.history.append((step, mm))
        if len(self.history) > 2000:
            del self.history[:500]
        return [self._pack(mm) for mm in msgs]

    def wrong(self, kind: str, step: int) -> bytes:
        """One well-formed wrong message of ``kind``."""
        m, rng, tb = self.m, self.rng, self.boot_ms
        if kind == "other_system":
            src = (int(rng.choice([2, 3, 42, 255])), 1)
            msg = [self._lpn(tb + 1), self._att(tb + 1), self._hb(0, 0), self._odo(tb + 1)][int(rng.integers(0, 4))]
            return self._pack(msg, src)
        if kind == "other_component":
            src = (1, int(rng.choice([0, 100, 154, 190, m.MAV_COMP_ID_ONBOARD_COMPUTER])))
            msg = [self._lpn(tb + 1), self._att(tb + 1), self._hb(0, 0), self._odo(tb + 1)][int(rng.integers(0, 4))]
            return self._pack(msg, src)
        if kind == "other_frame":
            if rng.random() < 0.5:
                frame = int(rng.choice([m.MAV_FRAME_LOCAL_FRD, m.MAV_FRAME_BODY_FRD, m.MAV_FRAME_LOCAL_ENU,
                                        m.MAV_FRAME_GLOBAL, m.MAV_FRAME_LOCAL_FLU]))
                return self._pack(self._odo(tb + 1, frame=frame))
            child = int(rng.choice([m.MAV_FRAME_LOCAL_ENU, m.MAV_FRAME_GLOBAL, m.MAV_FRAME_LOCAL_FLU, m.MAV_FRAME_LOCAL_FRD]))
            return self._pack(self._odo(tb + 1, child=child))
        if kind == "stale":
            # copies of what the autopilot sent before this step (a copy cannot beat its original)
            last = max((s for s, _ in self.history if s < step), default=None)
            same = [mm for s, mm in self.history if s == last and mm.get_type() != "HEARTBEAT"]
            if rng.random() < 0.2 and same:  # the newest delivered again (a duplicate)
                return self._pack(same[int(rng.integers(0, len(same)))])
            old = [mm for s, mm in self.history if s < step - 1 and mm.get_type() != "HEARTBEAT"]
            if not old:
                return self._pack(self._lpn(max(0, tb - 1000)))
            return self._pack(old[int(rng.integers(0, len(old)))])  # delayed or replayed
        if kind == "nan":
            which = int(rng.integers(0, 3))
            if which == 0:
                vals = rng.normal(0, 1, 6)
                vals[int(rng.integers(0, 6))] = math.nan
                return self._pack(self._lpn(tb + 1, vals[:3], vals[3:]))
            if which == 1:
                return self._pack(self._att(tb + 1, *((math.nan, 0.1) if rng.random() < 0.5 else (0.5, math.nan))))
            return self._pack(self._odo(tb + 1, p=[math.nan, 0.0, 0.0]))
        if kind == "out_of_range":
            big = float(rng.choice([1e7, -3e9, 1e30]))
            if rng.random() < 0.5:
                return self._pack(self._lpn(tb + 1, [big, 0.0, 0.0], [0.0, 0.0, 0.0]))
            return self._pack(self._lpn(tb + 1, [0.0, 0.0, -2.0], [0.0, 5e4, 0.0]))
        if kind == "ack_other":
            ts, tc = (int(rng.choice([2, 7, 200])), 191) if rng.random() < 0.5 else (1, int(rng.choice([1, 55])))
            return self._pack(m.MAVLink_command_ack_message(400, 0, 0, 0, ts, tc))
        if kind == "unused":
            return self._pack(m.MAVLink_gps_raw_int_message(tb * 1000, 3, 1, 2, 3, 0, 0, 0, 0, 9))
        raise ValueError(f"unknown wrong kind {kind!r}")


def _garbage(rng, n) -> bytes:
    """n random bytes, with MAVLink start markers sprinkled in now and then."""
    b = rng.integers(0, 256, n, dtype=np.uint8)
    if n and rng.random() < 0.5:
        idx = rng.integers(0, n, max(1, n // 20))
        b[idx] = rng.choice([0xFD, 0xFE], idx.size)
    return b.tobytes()


def run_mavlink_faults(out_dir, *, seed: int = 0, quick: bool = False, steps: int | None = None) -> dict:
    """Feed the reader the mixed stream (module docstring) for 2000 steps of 20 ms (quick) or
    15000 (or ``steps``); ``out_dir`` is not written to. Return (JSON) ``mavlink_garbage_bytes``, ``garbage_datagrams``, ``mavlink_wrong_sent``
    and ``wrong_by_kind``, ``mavlink_wrong_accepted`` (messages used beyond the reference's)
    and ``wrong_changed_state`` (steps whose state differs from the reference's) with
    ``wrong_accepted_by_kind``, ``mavlink_good_sent``, ``mavlink_good_accepted_fraction`` and
    ``good_fraction_by_placement``, the reader's drop reasons (``dropped``), ``clients`` (the
    addresses the reader answers: 1, the autopilot) and ``client_refused``, the parse cost
    (``poll_us_per_kb``: the reader's time per KB fed to it, everything included), the reboot
    check (``reboot_accepted_at``: the restarted stream's message the reader first takes,
    1-based: REBASE_AFTER) and ``seconds``."""
    from circumnav_onboard.mavlink_io import _parse_datagram, mavlink
    from circumnav_onboard.px4_link import REBASE_AFTER, Px4Link

    t_start = time.perf_counter()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 23, 2]))
    n_steps = int(steps) if steps is not None else 2000 if quick else 15000
    clock = _Clock()
    link = Px4Link("udpin:127.0.0.1:0", clock=clock)
    shadow = Px4Link("udpin:127.0.0.1:0", clock=clock)
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    strangers = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(16)]
    for s in strangers:
        s.bind(("127.0.0.1", 0))
    dest = link.address
    stream = _Stream(mavlink, rng)
    garbage_bytes = garbage_dgrams = good_sent = 0
    wrong_sent, wrong_acc, changed = Counter(), Counter(), Counter()
    place_sent, place_used = Counter(), Counter()
    parse_s = parse_bytes = 0.0
    pause_until = -1
    try:
        for step in range(n_steps):
            clock.t += STEP_S
            dgrams: list[tuple[socket.socket, bytes, bool]] = []  # (from, bytes, holds a wrong message)
            genuine_bytes: list[bytes] = []
            kinds_here: list[str] = []
            paused = step < pause_until
            if not paused and rng.random() < 0.004:
                pause_until = step + 25  # the stream stops 0.5 s: the telemetry ages (stale after 0.3 s)
            if not paused:
                g = stream.genuine(step)
                genuine_bytes = g
                place = PLACEMENTS[int(rng.integers(0, len(PLACEMENTS)))]
                junk = [_garbage(rng, int(rng.integers(1, 300))) for _ in range(2)]
                if place == "alone":
                    body = b"".join(g)
                elif place == "prefix":
                    body = junk[0] + b"".join(g)
                elif place == "suffix":
                    body = b"".join(g) + junk[0]
                elif place == "between":
                    body = g[0] + junk[0] + b"".join(g[1:]) + junk[1]
                else:  # a start marker whose claimed length covers the genuine messages
                    fake = bytes([int(rng.choice([0xFD, 0xFE])), int(rng.integers(40, 256))]) + junk[0][:8]
                    body = fake + b"".join(g)
                garbage_bytes += len(body) - sum(len(x) for x in g)
                place_sent[place] += len(g)
                dgrams.append((ap, body, False))
                good_sent += len(g)
            # wrong messages: from the autopilot's port (another component on the same link) or strangers;
            # while the stream pauses a stale one now and then (never REBASE_AFTER in a row)
            if paused:
                wrongs = ["stale"] if step % 8 == 0 else []
            else:
                wrongs = [WRONG_KINDS[int(rng.integers(0, len(WRONG_KINDS)))] for _ in range(int(rng.poisson(0.6)))]
            for kind in wrongs:
                sock = ap if rng.random() < 0.5 else strangers[int(rng.integers(0, len(strangers)))]
                data = stream.wrong(kind, step)
                dgrams.append((sock, data, True))
                wrong_sent[kind] += 1
                kinds_here.append(kind)
            for _ in range(int(rng.poisson(1.0))):  # garbage datagrams
                n = int(rng.integers(0, 1200))
                r = rng.random()
                if r < 0.6:
                    data = _garbage(rng, n)
                elif r < 0.8:  # a real frame, one byte corrupted: bad CRC
                    fr = bytearray(stream.wrong("other_system", step))
                    fr[int(rng.integers(1, len(fr)))] ^= int(rng.integers(1, 256))
                    data = bytes(fr)
                else:  # a genuine-looking frame cut short
                    fr = stream.wrong("unused", step)
                    data = fr[:int(rng.integers(1, len(fr)))]
                dgrams.append((strangers[int(rng.integers(0, len(strangers)))], data, False))
                garbage_bytes += len(data)
                garbage_dgrams += 1
            if rng.random() < 0.3:
                rng.shuffle(dgrams)
            for sock, data, _ in dgrams:
                sock.sendto(data, dest)
            before_l, before_s = sum(link.received.values()), sum(shadow.received.values())
            select.select([link.fileno()], [], [], 0.05)
            c = time.perf_counter()
            link.poll(clock.t)
            parse_s += time.perf_counter() - c
            parse_bytes += sum(len(d) for _, d, _ in dgrams)
            for _, data, wrong in dgrams:
                if not wrong:
                    for mm in _parse_datagram(shadow.conn.mav, data, Counter()):
                        shadow.handle_message(mm, clock.t)
            d_l, d_s = sum(link.received.values()) - before_l, sum(shadow.received.values()) - before_s
            if d_l > d_s:
                for kd in set(kinds_here) or {"?"}:
                    wrong_acc[kd] += d_l - d_s
            if genuine_bytes:
                place_used[place] += min(d_l, d_s)
            if _snapshot(link) != _snapshot(shadow):
                for kd in set(kinds_here) or {"?"}:
                    changed[kd] += 1
                _copy_state(shadow, link)  # count each difference once
        reboot_at = _reboot_check(mavlink, REBASE_AFTER)
        clients = len(link.conn.clients)
        rebased = int(sum(link.rebased.values()))
        dropped = dict(link.dropped)
        ignored = dict(link.ignored)
    finally:
        for s in [ap] + strangers:
            s.close()
        link.close()
        shadow.close()
    used_good = sum(place_used.values())
    wrong_total = int(sum(wrong_sent.values()))
    return {
        "mavlink_garbage_bytes": int(garbage_bytes), "garbage_datagrams": int(garbage_dgrams),
        "mavlink_wrong_sent": wrong_total, "wrong_by_kind": {k: int(wrong_sent[k]) for k in WRONG_KINDS},
        "mavlink_wrong_accepted": int(sum(wrong_acc.values())),
        "wrong_accepted_by_kind": {k: int(v) for k, v in wrong_acc.items()},
        "wrong_changed_state": int(sum(changed.values())), "changed_by_kind": {k: int(v) for k, v in changed.items()},
        "mavlink_good_sent": int(good_sent), "mavlink_good_accepted": int(used_good),
        "mavlink_good_accepted_fraction": float(used_good / good_sent) if good_sent else float("nan"),
        "good_fraction_by_placement": {p: float(place_used[p] / place_sent[p]) if place_sent[p] else None
                                       for p in PLACEMENTS},
        "dropped": {k: int(v) for k, v in dropped.items()}, "ignored": {k: int(v) for k, v in ignored.items()},
        "clients": int(clients), "client_refused": int(dropped.get("client_refused", 0)),
        "poll_us_per_kb": float(1e6 * parse_s / (parse_bytes / 1024.0)) if parse_bytes else float("nan"),
        "reboot_accepted_at": reboot_at, "rebase_after": int(REBASE_AFTER), "rebased_in_campaign": rebased,
        "steps": int(n_steps), "simulated_s": float(n_steps * STEP_S),
        "seed": int(seed), "quick": bool(quick), "seconds": time.perf_counter() - t_start,
    }


def _copy_state(dst, src) -> None:
    for k, v in src.telemetry.__dict__.items():
        setattr(dst.telemetry, k, np.copy(v) if isinstance(v, np.ndarray) else v)
    for k in ("vehicle_custom_mode", "vehicle_main_mode", "vehicle_sub_mode", "vehicle_base_mode", "armed",
              "t_heartbeat"):
        setattr(dst, k, getattr(src, k))
    dst.acks = dict(src.acks)
    dst._newest, dst._behind = dict(src._newest), dict(src._behind)


def _reboot_check(mavlink, rebase_after: int) -> int | None:
    """A genuine autopilot reboot: its clock restarts at 0. The 1-based number of the first
    restarted LOCAL_POSITION_NED the reader takes (None: never in 3 * rebase_after)."""
    from circumnav_onboard.px4_link import Px4Link

    clock = _Clock()
    lk = Px4Link("udpin:127.0.0.1:0", clock=clock)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    try:
        for tb in (90_000, 90_020):
            lk.handle_message(_decoded(mavlink, mavlink.MAVLink_local_position_ned_message(
                tb, 1.0, 2.0, -2.0, 0.0, 0.0, 0.0).pack(enc)), clock())
        for n in range(1, 3 * rebase_after + 1):
            clock.t += STEP_S
            if lk.handle_message(_decoded(mavlink, mavlink.MAVLink_local_position_ned_message(
                    200 + 20 * n, 5.0, 5.0, -2.0, 0.0, 0.0, 0.0).pack(enc)), clock()):
                return n
        return None
    finally:
        lk.close()


def _decoded(mavlink, data: bytes):
    p = mavlink.MAVLink(None)
    return p.parse_buffer(data)[0]


def figure(result: dict) -> Figure:
    """Left: well-formed wrong messages sent per kind and those the reader took (must be 0);
    right: the genuine messages parsed per placement of the garbage around them."""
    fig = Figure(figsize=(11, 4.2), layout="constrained")
    ax, bx = fig.subplots(1, 2)
    kinds = list(result["wrong_by_kind"])
    x = np.arange(len(kinds))
    ax.bar(x - 0.2, [result["wrong_by_kind"][k] for k in kinds], 0.4, label="sent")
    ax.bar(x + 0.2, [result["wrong_accepted_by_kind"].get(k, 0) for k in kinds], 0.4, color="red",
           label="accepted (telemetry or state changed / extra message used)")
    ax.set_xticks(x, kinds, rotation=40)
    ax.set_ylabel("wrong MAVLink messages")
    ax.set_title(f"{result['mavlink_wrong_sent']} wrong messages: {result['mavlink_wrong_accepted']} accepted, "
                 f"{result['wrong_changed_state']} changed the state")
    ax.set_ylim(0, 1.3 * max(list(result["wrong_by_kind"].values()) + [1]))
    ax.legend(fontsize=8, loc="upper left")
    pl = [p for p, v in result["good_fraction_by_placement"].items() if v is not None]
    bx.bar(pl, [result["good_fraction_by_placement"][p] for p in pl], color="tab:green")
    bx.set_ylim(0, 1.05)
    bx.set_ylabel("genuine messages parsed (fraction)")
    bx.set_title(f"{result['mavlink_garbage_bytes'] / 1e6:.2f} MB of garbage ({result['garbage_datagrams']} datagrams"
                 f" and around the genuine messages):\n{100 * result['mavlink_good_accepted_fraction']:.2f} % of "
                 f"{result['mavlink_good_sent']} genuine messages parsed, by where the garbage was", fontsize=10)
    bx.set_xlabel("garbage in the genuine datagram")
    for i, p in enumerate(pl):
        bx.text(i, result["good_fraction_by_placement"][p] + 0.01, f"{result['good_fraction_by_placement'][p]:.4f}",
                ha="center", fontsize=8)
    return fig
