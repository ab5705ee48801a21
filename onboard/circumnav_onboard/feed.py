"""The sensor feed: what the onboard runtime receives from its own sensors, over UDP.

Standard library + numpy only; never imports ``circumnav_jax``.

In the software-in-the-loop (SITL) run the world process (``circumnav_jax.sitl.world``) owns
the truth and sends each agent its sensor samples in this format; on hardware the same
samples come from the UWB serial parser and the stereo camera pipeline (which may publish
them in this format too, so the runtime's input side is the same in both).

Two packet kinds, one sample per datagram, all little-endian. Common header (20 bytes)::

    offset size  field
    0      4     magic b"CNFD"
    4      1     version (1)
    5      1     kind: 1 = UWB range sample, 2 = target detection
    6      2     agent id (u16): the agent whose sensor took the sample (the receiver)
    8      4     sequence number (u32; one counter per (agent, kind) stream, +1 a packet, wraps)
    12     8     timestamp (f64, seconds, ``time.time()`` clock): when the sample was taken

Kind 1, UWB range sample (36 bytes in all), one raw two-way range (before Algorithm 1)::

    20     2     peer id (u16): the other end of the link (!= agent id)
    22     2     reserved, 0
    24     8     range (f64, metres; NaN = missing sample, e.g. no answer; +-inf is invalid)
    32     4     reserved, 0

Kind 2, target detection (64 bytes in all), the stereo camera's measurement::

    20     1     visible flag (u8: 1 = the target is seen, 0 = not seen; nothing else valid)
    21     3     reserved, 0
    24     16    q_i0 = p_i - p_0 (2 x f64, ENU x east, y north, metres): the target's position
                 relative to the agent as the camera measures it (agent minus target, the
                 simulator's convention); zeros when not visible
    40     24    R_q, the covariance of q_i0, upper triangle (3 x f64: xx, xy, yy, m^2);
                 positive definite when visible (the world sends the identity when not)

Receiver-side rules (:func:`decode`, :class:`FeedReceiver`): a datagram is dropped, and
counted under its reason, when it is ``short`` (shorter than the header), has a wrong
``magic`` or ``version``, an unknown ``kind``, the wrong ``length`` for its kind, a
``non_finite`` timestamp, q, R_q or an infinite range, a bad ``value`` (visible flag not 0/1,
a non-positive-definite R_q on a visible detection, peer id equal to the agent id), or is for
another ``agent`` than the receiver's ``own_id`` (when one is set). Decoding never raises.
"""

from __future__ import annotations

import math
import socket
import struct
from collections import Counter

import numpy as np

from .udp import udp_socket

__all__ = ["MAGIC", "VERSION", "KIND_RANGE", "KIND_DETECTION", "KINDS", "HEADER", "RANGE", "DETECTION",
           "DROP_REASONS", "encode_range", "encode_detection", "decode", "FeedSender", "FeedReceiver"]

MAGIC = b"CNFD"
VERSION = 1
KIND_RANGE = 1
KIND_DETECTION = 2
KINDS = {KIND_RANGE: "range", KIND_DETECTION: "detection"}
HEADER = struct.Struct("<4sBBHId")  # magic, version, kind, agent, seq, timestamp: 20 bytes
RANGE = struct.Struct("<4sBBHIdHHdI")  # header + peer, reserved, range, reserved: 36 bytes
DETECTION = struct.Struct("<4sBBHIdB3x5d")  # header + visible, pad, qx, qy, rxx, rxy, ryy: 64 bytes
_SIZE = {KIND_RANGE: RANGE.size, KIND_DETECTION: DETECTION.size}
MAX_DATAGRAM = 65507

DROP_REASONS = ("short", "magic", "version", "kind", "length", "non_finite", "value", "agent")


def _check_id(name, v):
    v = int(v)
    if not 0 <= v <= 0xFFFF:
        raise ValueError(f"{name} out of u16 range: {v}")
    return v


def _check_ts(timestamp):
    timestamp = float(timestamp)
    if not math.isfinite(timestamp):
        raise ValueError(f"non-finite timestamp: {timestamp}")
    return timestamp


def encode_range(agent: int, peer: int, range_m: float, timestamp: float, seq: int = 0) -> bytes:
    """One UWB range packet (kind 1). ``range_m`` may be NaN (missing); raises ValueError on an
    infinite range, equal ids, ids out of u16 range or a non-finite timestamp (sender side)."""
    agent, peer = _check_id("agent", agent), _check_id("peer", peer)
    if agent == peer:
        raise ValueError(f"peer id equals agent id: {agent}")
    r = float(range_m)
    if math.isinf(r):
        raise ValueError(f"infinite range: {r}")
    return RANGE.pack(MAGIC, VERSION, KIND_RANGE, agent, int(seq) & 0xFFFFFFFF, _check_ts(timestamp), peer, 0,
                      r, 0)


def encode_detection(agent: int, visible: bool, q, R_q, timestamp: float, seq: int = 0) -> bytes:
    """One target-detection packet (kind 2). ``q`` (2,) = p_i - p_0 (ENU); ``R_q`` its
    covariance as the upper triangle (xx, xy, yy) or a (2, 2) matrix. Not visible: q and R_q
    are sent as zeros and the identity whatever is passed. Raises ValueError on non-finite or
    mis-shaped values or a non-positive-definite R_q for a visible detection."""
    agent = _check_id("agent", agent)
    vis = bool(visible)
    if vis:
        qa = np.asarray(q, dtype=np.float64).reshape(-1)
        ra = np.asarray(R_q, dtype=np.float64)
        if ra.shape == (2, 2):
            ra = np.array([ra[0, 0], 0.5 * (ra[0, 1] + ra[1, 0]), ra[1, 1]])
        ra = ra.reshape(-1)
        if qa.shape != (2,) or ra.shape != (3,):
            raise ValueError(f"q must have 2 values and R_q 3 (or 2x2), got {qa.shape} and {ra.shape}")
        if not (np.all(np.isfinite(qa)) and np.all(np.isfinite(ra))):
            raise ValueError("non-finite q or R_q (send visible=False instead of NaN)")
        if not (ra[0] > 0 and ra[2] > 0 and ra[0] * ra[2] - ra[1] * ra[1] > 0):
            raise ValueError(f"R_q is not positive definite: {ra}")
        vals = (float(qa[0]), float(qa[1]), float(ra[0]), float(ra[1]), float(ra[2]))
    else:
        vals = (0.0, 0.0, 1.0, 0.0, 1.0)
    return DETECTION.pack(MAGIC, VERSION, KIND_DETECTION, agent, int(seq) & 0xFFFFFFFF, _check_ts(timestamp),
                          1 if vis else 0, *vals)


def decode(data) -> tuple[str | None, dict | str]:
    """("range", fields) or ("detection", fields) for a valid packet, else (None, reason) with
    reason in DROP_REASONS. Never raises on any input.

    range fields: agent, peer, seq, timestamp, range (float; NaN = missing).
    detection fields: agent, seq, timestamp, visible (bool), q (ndarray (2,)), R_q (ndarray (3,):
    xx, xy, yy)."""
    try:
        data = bytes(data)
    except Exception:  # noqa: BLE001 - not bytes-like at all
        return None, "short"
    if len(data) < HEADER.size:
        return None, "short"
    magic, version, kind, agent, seq, ts = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        return None, "magic"
    if version != VERSION:
        return None, "version"
    if kind not in _SIZE:
        return None, "kind"
    if len(data) != _SIZE[kind]:
        return None, "length"
    if not math.isfinite(ts):
        return None, "non_finite"
    if kind == KIND_RANGE:
        *_, peer, _r1, r, _r2 = RANGE.unpack(data)
        if math.isinf(r):
            return None, "non_finite"
        if peer == agent:
            return None, "value"
        return "range", {"agent": agent, "peer": peer, "seq": seq, "timestamp": ts, "range": r}
    *_, vis, qx, qy, rxx, rxy, ryy = DETECTION.unpack(data)
    if not all(math.isfinite(v) for v in (qx, qy, rxx, rxy, ryy)):
        return None, "non_finite"
    if vis not in (0, 1):
        return None, "value"
    if vis and not (rxx > 0 and ryy > 0 and rxx * ryy - rxy * rxy > 0):
        return None, "value"
    return "detection", {"agent": agent, "seq": seq, "timestamp": ts, "visible": bool(vis),
                         "q": np.array([qx, qy]), "R_q": np.array([rxx, rxy, ryy])}


class FeedSender:
    """Sends one agent's feed to ``dest`` (host, port) with its own sequence counter. Socket
    errors are counted in ``send_errors``, not raised (nobody listening is not an error of the
    sender); a packet that failed still uses up its seq (the receiver sees a gap). ``sock``: a shared unbound UDP socket (one is created if None)."""

    def __init__(self, dest: tuple[str, int], *, sock: socket.socket | None = None):
        self.dest = (str(dest[0]), int(dest[1]))
        self._own_sock = sock is None
        self.sock = sock or udp_socket()
        self.seq: dict[str, int] = {"range": 0, "detection": 0}  # next seq of each stream
        self.sent: Counter[str] = Counter()
        self.send_errors = 0

    def _send(self, kind: str, packet: bytes) -> bytes:
        self.seq[kind] = (self.seq[kind] + 1) & 0xFFFFFFFF
        try:
            self.sock.sendto(packet, self.dest)
            self.sent[kind] += 1
        except OSError:
            self.send_errors += 1
        return packet

    def send_range(self, agent: int, peer: int, range_m: float, timestamp: float) -> bytes:
        return self._send("range", encode_range(agent, peer, range_m, timestamp, self.seq["range"]))

    def send_detection(self, agent: int, visible: bool, q, R_q, timestamp: float) -> bytes:
        return self._send("detection", encode_detection(agent, visible, q, R_q, timestamp, self.seq["detection"]))

    def close(self) -> None:
        if self._own_sock:
            self.sock.close()


class FeedReceiver:
    """The onboard end: owns a non-blocking UDP socket bound to ``bind``; :meth:`poll` drains it.

    own_id: when set, packets for another agent are dropped (reason ``agent``).
    rcvbuf: optional SO_RCVBUF size in bytes (the ranges come at 200 Hz per link).
    Counters: ``received`` (accepted, by kind), ``dropped_counts`` (by reason), ``seq_gaps``
    (packets missing by sequence number, per (agent, kind) stream: lost on the way or sent
    while nobody listened), ``reordered`` (a sequence number lower than the newest seen)."""

    def __init__(self, bind: tuple[str, int] = ("127.0.0.1", 0), *, own_id: int | None = None,
                 rcvbuf: int | None = None, sock: socket.socket | None = None):
        self.own_id = None if own_id is None else int(own_id)
        if sock is None:
            sock = udp_socket(bind, rcvbuf=rcvbuf)
        sock.setblocking(False)
        self.sock = sock
        self.received: Counter[str] = Counter()
        self.dropped_counts: Counter[str] = Counter()
        self.seq_gaps = 0
        self.reordered = 0
        self._newest: dict[tuple[int, str], int] = {}

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        self.sock.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def handle_packet(self, data) -> tuple[str, dict] | None:
        """Apply the rules to one datagram: (kind, fields) if accepted, else None (counted)."""
        kind, fields = decode(data)
        if kind is None:
            self.dropped_counts[fields] += 1
            return None
        if self.own_id is not None and fields["agent"] != self.own_id:
            self.dropped_counts["agent"] += 1
            return None
        key = (fields["agent"], kind)
        last = self._newest.get(key)
        seq = fields["seq"]
        if last is not None:
            ahead = (seq - last) & 0xFFFFFFFF
            if ahead == 0 or ahead >= 0x80000000:
                self.reordered += 1
            else:
                self.seq_gaps += ahead - 1
                self._newest[key] = seq
        else:
            self._newest[key] = seq
        self.received[kind] += 1
        return kind, fields

    def poll(self, max_packets: int = 10_000) -> list[tuple[str, dict]]:
        """Drain the socket without blocking: the accepted (kind, fields) in arrival order."""
        out = []
        for _ in range(int(max_packets)):
            try:
                data, _addr = self.sock.recvfrom(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. an ICMP error reported on a later recv
                continue
            got = self.handle_packet(data)
            if got is not None:
                out.append(got)
        return out
