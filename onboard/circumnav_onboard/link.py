"""The neighbour link: what agents exchange each control step (dt = 0.1 s), over UDP.

Standard library + numpy only; never imports ``circumnav_jax``.

What is exchanged (the default schema, :func:`default_schema`), per agent i and step k,
and what the paper's algorithms use it for:

- ``theta_i`` (): the oscillator phase theta_i,k. Neighbours use it in the coupled-oscillator
  update theta_i <- theta_i + Delta_theta + dt sum_j sum_l G_l/(l N) sin(l (theta_i - theta_j))
  (formation control section, the phase-spacing law).
- ``u_i`` (2,): the control u_i,k-1 applied last step (planar velocity command). Neighbour j's
  relative filter to i predicts with u_ij,k-1 = u_i,k-1 - u_j,k-1 (eq:relative_displacement),
  and the DKF prediction (eq:predictDKF) uses it too.
- ``delta_i`` (2,): the VIO displacement delta_i,k over the last step; the relative filters
  use delta_ij,k = delta_i,k - delta_j,k as their measured relative displacement.
- ``q_i0`` (2,) and ``q_visible`` (): the stereo camera's measurement of the target relative
  to agent i, and 1.0 when the target is seen this step, else 0.0 (then ``q_i0`` is sent as
  zeros: NaN, which the simulator uses for "not seen", is rejected on the wire). The DKF's
  measurement model (eq:measrement_model_target) uses neighbours' q_j0 through the relative
  estimate, and only when the flag is set.
- ``R_q`` (2, 2): Sigma^i_i0,q, the covariance of q_i0 (used with q_i0 in eq:updateDKF).
- ``x_prior`` (4,), ``P_prior`` (4, 4): the DKF prior xbar^i_i0 and P^-_i0 (target position and
  velocity relative to agent i) after eq:predictDKF, which neighbours fuse in eq:updateDKF
  (the event-triggered DKF section).
- ``rel_ids`` (M,), ``x_rel`` (M, 4), ``P_rel`` (M, 4, 4): agent i's relative-filter
  estimates xhat_ij, P^+_ij (relative position and velocity of neighbour j) for up to M
  neighbours; ``rel_ids[m]`` is j (as a float, -1.0 for an unused row, then the row is zeros).

The schema is given at construction (both ends must build the same one; its hash is in
every header, so a mismatch is rejected, not misread). Any other schema works the same way.

Wire format (all little-endian)::

    offset size  field
    0      4     magic b"CNAV"
    4      1     version (1)
    5      1     flags: bit 0 = an HMAC-SHA256 tag is appended
    6      2     sender id (u16)
    8      4     sequence number (u32; increases by one per message sent)
    12     8     timestamp (f64, seconds, sender's clock; clocks must be synchronised,
                 e.g. GNSS/PTP/chrony, to within much less than max_age_s)
    20     8     schema hash (first 8 bytes of SHA-256 of the canonical schema text)
    28     8*F   payload: the schema's fields in order, each C-order float64 (F = total size)
    28+8F  32    HMAC-SHA256(key, bytes 0 .. 28+8F) when flag bit 0 is set

Receiver-side handling (:class:`NeighbourLink`): a packet is dropped, and counted under its
reason in ``link.dropped_counts``, when it is ``short`` (shorter than a header), has a wrong
``magic``/``version``/``schema`` hash, the wrong ``auth_mode`` (a tag present when no key is
configured or absent when one is), the wrong ``length``, a bad ``hmac`` tag (constant-time
compare), ``non_finite`` values, is ``late`` (older than max_age_s by the local clock) or from
the ``future`` (more than max_age_s ahead), a ``duplicate`` (same sender and seq as the newest
seen), ``out_of_order`` (seq lower than the newest seen from that sender: the newest is
kept), or is ``own`` (our own id, e.g. looped back by multicast). Receiving never raises.

A neighbour silent (no accepted packet) for longer than timeout_s (1.0 s, the simulator's
CommParams.timeout_s) is dropped from :meth:`NeighbourLink.live_neighbours`; it reappears when
it speaks again. A sender that was dropped may restart its sequence numbers (a reboot): its
first packet after the timeout is accepted whatever its seq, provided its timestamp is newer
than that of the last packet accepted from it (a rebooted sender's clock has moved on; a
replay of an old packet has not: ``out_of_order``, whatever max_age_s and timeout_s are). The
u32 seq does not wrap in practice (13 years at 10 Hz).

Replays: a captured genuine packet re-sent later is ``duplicate`` (the newest one again),
``out_of_order`` (an older seq from a live sender, or an older timestamp after its timeout) or
``late`` (older than max_age_s); none is accepted twice. ``record_accepted = n > 0`` keeps the
last n accepted packets as (sender, seq, timestamp, receive time, first 16 hex digits of the
packet's SHA-256) in ``accepted_record``, so that what was accepted can be checked against
what the senders sent (the fault campaign does).

Time is injectable: every method that needs the time takes ``now`` (seconds), defaulting to
the link's ``clock()`` (``time.time`` unless given), so tests are deterministic.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import socket
import struct
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Callable, Iterable, Mapping

import numpy as np

from .udp import udp_socket

__all__ = ["MAGIC", "VERSION", "HEADER", "TAG_SIZE", "DROP_REASONS", "Schema", "Message",
           "default_schema", "encode", "decode", "NeighbourLink", "PLACEHOLDER_KEY",
           "link_from_config"]

MAGIC = b"CNAV"
VERSION = 1
HEADER = struct.Struct("<4sBBHId8s")  # magic, version, flags, sender, seq, timestamp, schema hash
TAG_SIZE = 32  # HMAC-SHA256
FLAG_HMAC = 0x01
MAX_DATAGRAM = 65507  # the largest UDP payload over IPv4
PLACEHOLDER_KEY = "CHANGE-ME-this-placeholder-key-is-public"

DROP_REASONS = ("short", "magic", "version", "auth_mode", "schema", "length", "hmac",
                "non_finite", "late", "future", "duplicate", "out_of_order", "own")

_F64 = np.dtype("<f8")


class Schema:
    """An ordered, fixed list of named float64 fields with shapes, e.g.
    ``Schema([("theta_i", ()), ("u_i", (2,))])``. ``hash`` (8 bytes) identifies it on the wire."""

    def __init__(self, fields: Iterable[tuple[str, tuple[int, ...]]]):
        out = []
        for name, shape in fields:
            if not isinstance(name, str) or not name or not name.isascii():
                raise ValueError(f"field name must be a non-empty ASCII string: {name!r}")
            shape = tuple(int(s) for s in shape)
            if any(s < 0 for s in shape):
                raise ValueError(f"negative dimension in {name}: {shape}")
            out.append((name, shape))
        names = [n for n, _ in out]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate field names: {names}")
        self.fields: tuple[tuple[str, tuple[int, ...]], ...] = tuple(out)
        self.sizes = tuple(math.prod(s) for _, s in out)
        self.size = sum(self.sizes)  # float64 count
        self.payload_bytes = 8 * self.size
        canonical = json.dumps([[n, list(s)] for n, s in out], separators=(",", ":"))
        self.hash = hashlib.sha256(b"circumnav-link-schema\n" + canonical.encode()).digest()[:8]

    def packet_size(self, authenticated: bool) -> int:
        return HEADER.size + self.payload_bytes + (TAG_SIZE if authenticated else 0)

    def __eq__(self, other):
        return isinstance(other, Schema) and self.fields == other.fields

    def __hash__(self):
        return hash(self.fields)

    def __repr__(self):
        return f"Schema({list(self.fields)!r})"


def default_schema(max_neighbours: int = 7) -> Schema:
    """The per-step message of the paper's algorithms (see the module docstring for each field);
    max_neighbours M rows of relative-filter estimates (N - 1 for N agents, all-to-all)."""
    m = int(max_neighbours)
    return Schema([
        ("theta_i", ()), ("u_i", (2,)), ("delta_i", (2,)),
        ("q_i0", (2,)), ("q_visible", ()), ("R_q", (2, 2)),
        ("x_prior", (4,)), ("P_prior", (4, 4)),
        ("rel_ids", (m,)), ("x_rel", (m, 4)), ("P_rel", (m, 4, 4)),
    ])


@dataclass(frozen=True)
class Message:
    """A decoded message: sender id, seq, sender timestamp (s) and the named float64 arrays."""

    sender: int
    seq: int
    timestamp: float
    fields: Mapping[str, np.ndarray] = field(default_factory=dict)


def _key_bytes(key) -> bytes | None:
    if key is None:
        return None
    if isinstance(key, str):
        key = key.encode()
    key = bytes(key)
    if not key:
        raise ValueError("empty HMAC key")
    return key


def encode(schema: Schema, sender: int, seq: int, timestamp: float,
           fields: Mapping[str, object], key: bytes | str | None = None) -> bytes:
    """One packet (see the wire format in the module docstring). Raises ValueError on a missing
    or extra field, a wrong shape, a non-finite value or an out-of-range id/seq (sender side)."""
    if not 0 <= int(sender) <= 0xFFFF:
        raise ValueError(f"sender id out of u16 range: {sender}")
    if not 0 <= int(seq) <= 0xFFFFFFFF:
        raise ValueError(f"seq out of u32 range: {seq}")
    timestamp = float(timestamp)
    if not math.isfinite(timestamp):
        raise ValueError("non-finite timestamp")
    extra = set(fields) - {n for n, _ in schema.fields}
    if extra:
        raise ValueError(f"fields not in the schema: {sorted(extra)}")
    parts = []
    for name, shape in schema.fields:
        if name not in fields:
            raise ValueError(f"missing field {name}")
        a = np.asarray(fields[name], dtype=np.float64)
        if a.shape != shape:
            raise ValueError(f"field {name}: shape {a.shape}, schema says {shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"field {name}: non-finite values (send a flag instead of NaN)")
        parts.append(np.ascontiguousarray(a, dtype=_F64).tobytes())
    k = _key_bytes(key)
    flags = FLAG_HMAC if k is not None else 0
    body = HEADER.pack(MAGIC, VERSION, flags, int(sender), int(seq), timestamp, schema.hash) + b"".join(parts)
    if k is not None:
        body += hmac.new(k, body, hashlib.sha256).digest()
    return body


def decode(data: bytes, schema: Schema, key: bytes | str | None = None) -> tuple[Message | None, str | None]:
    """(Message, None) for a valid packet, else (None, reason) with reason in DROP_REASONS.
    Never raises on any input bytes. With a key, a valid HMAC tag is required; without one,
    a tagged packet is rejected (``auth_mode``) rather than accepted unchecked."""
    try:
        data = bytes(data)
    except Exception:  # noqa: BLE001 - not bytes-like at all
        return None, "short"
    if len(data) < HEADER.size:
        return None, "short"
    magic, version, flags, sender, seq, ts, shash = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        return None, "magic"
    if version != VERSION:
        return None, "version"
    k = _key_bytes(key)
    tagged = bool(flags & FLAG_HMAC)
    if flags & ~FLAG_HMAC or tagged != (k is not None):
        return None, "auth_mode"
    if shash != schema.hash:
        return None, "schema"
    if len(data) != schema.packet_size(tagged):
        return None, "length"
    end = HEADER.size + schema.payload_bytes
    if k is not None:
        expect = hmac.new(k, data[:end], hashlib.sha256).digest()
        if not hmac.compare_digest(expect, data[end:]):
            return None, "hmac"
    flat = np.frombuffer(data, dtype=_F64, count=schema.size, offset=HEADER.size)
    if not (math.isfinite(ts) and np.all(np.isfinite(flat))):
        return None, "non_finite"
    out, off = {}, 0
    for (name, shape), n in zip(schema.fields, schema.sizes):
        out[name] = flat[off:off + n].reshape(shape).copy()
        off += n
    return Message(int(sender), int(seq), float(ts), out), None


@dataclass
class _Peer:
    newest_seq: int
    last_heard: float  # local clock, time of the last accepted packet
    message: Message


class NeighbourLink:
    """One agent's end of the link: owns its UDP socket and its per-sender tables.

    Args:
      own_id: this agent's id (u16).
      schema: the message schema (both ends must agree).
      bind: local (host, port) to receive on; port 0 picks an ephemeral port (``address``).
      peers: unicast destinations [(host, port), ...] (each gets every message).
      multicast: optional (group, port) to send to and receive from (joined on ``interface``).
      interface: the local IPv4 address for multicast membership and sending (default any).
      ttl: multicast TTL (1: the local link only).
      key: the shared HMAC-SHA256 key (bytes or str); None disables authentication.
      max_age_s: a packet older than this (local clock - its timestamp) is dropped as late.
      timeout_s: a neighbour silent for longer than this is not in live_neighbours().
      clock: the local clock (seconds), used when ``now`` is not passed.
      sock: an already bound socket to use instead of creating one (tests, special setups).
      record_accepted: keep the last n accepted packets in ``accepted_record`` (0: none).
    """

    def __init__(self, own_id: int, schema: Schema, *, bind: tuple[str, int] = ("0.0.0.0", 0),
                 peers: Iterable[tuple[str, int]] = (), multicast: tuple[str, int] | None = None,
                 interface: str = "0.0.0.0", ttl: int = 1, key: bytes | str | None = None,
                 max_age_s: float = 0.3, timeout_s: float = 1.0,
                 clock: Callable[[], float] = time.time, sock: socket.socket | None = None,
                 record_accepted: int = 0):
        if not 0 <= int(own_id) <= 0xFFFF:
            raise ValueError(f"own_id out of u16 range: {own_id}")
        self.own_id = int(own_id)
        self.schema = schema
        self.key = _key_bytes(key)
        if schema.packet_size(self.key is not None) > MAX_DATAGRAM:
            raise ValueError(f"schema too large for one UDP datagram: {schema.packet_size(True)} bytes")
        self.max_age_s = float(max_age_s)
        self.timeout_s = float(timeout_s)
        self.clock = clock
        self.peers = [(str(h), int(p)) for h, p in peers]
        self.multicast = None if multicast is None else (str(multicast[0]), int(multicast[1]))
        self.seq = 0
        self.sent = 0
        self.send_errors = 0
        self.accepted = 0
        self.dropped_counts: Counter[str] = Counter()
        self._peers: dict[int, _Peer] = {}
        self.accepted_record: deque | None = deque(maxlen=int(record_accepted)) if record_accepted > 0 else None
        if sock is None:
            sock = udp_socket(bind, multicast=self.multicast, interface=interface, ttl=ttl)
        sock.setblocking(False)
        self.sock = sock

    # -- lifecycle -------------------------------------------------------------------------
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

    def _now(self, now):
        return float(self.clock() if now is None else now)

    # -- sending ---------------------------------------------------------------------------
    def send(self, fields: Mapping[str, object], now: float | None = None) -> bytes:
        """Encode ``fields`` with the next seq and timestamp ``now`` and send it to every peer
        (and the multicast group). Returns the packet. Socket errors (a peer unreachable, a
        full buffer) are counted in ``send_errors``, not raised; encoding errors are raised."""
        packet = encode(self.schema, self.own_id, self.seq, self._now(now), fields, self.key)
        self.seq = (self.seq + 1) & 0xFFFFFFFF
        dests = list(self.peers) + ([self.multicast] if self.multicast else [])
        for dest in dests:
            try:
                self.sock.sendto(packet, dest)
            except OSError:
                self.send_errors += 1
        self.sent += 1
        return packet

    # -- receiving -------------------------------------------------------------------------
    def handle_packet(self, data: bytes, now: float | None = None) -> Message | None:
        """Apply the receiver-side rules to one datagram; the Message if accepted, else None
        (the reason counted in ``dropped_counts``). Never raises."""
        now = self._now(now)
        msg, reason = decode(data, self.schema, self.key)
        if msg is not None:
            reason = self._admit(msg, now)
        if reason is not None:
            self.dropped_counts[reason] += 1
            return None
        self.accepted += 1
        if self.accepted_record is not None:
            self.accepted_record.append((msg.sender, msg.seq, msg.timestamp, now,
                                         hashlib.sha256(bytes(data)).hexdigest()[:16]))
        return msg

    def _admit(self, msg: Message, now: float) -> str | None:
        if msg.sender == self.own_id:
            return "own"
        age = now - msg.timestamp
        if age > self.max_age_s:
            return "late"
        if -age > self.max_age_s:
            return "future"
        peer = self._peers.get(msg.sender)
        if peer is not None:
            if now - peer.last_heard <= self.timeout_s:
                if msg.seq == peer.newest_seq:
                    return "duplicate"
                if msg.seq < peer.newest_seq:
                    return "out_of_order"
            elif msg.timestamp <= peer.message.timestamp:
                # after the timeout any seq goes (a reboot), but not an old packet again
                return "duplicate" if msg.seq == peer.newest_seq else "out_of_order"
        self._peers[msg.sender] = _Peer(msg.seq, now, msg)
        return None

    def poll(self, now: float | None = None, max_packets: int = 10_000) -> list[Message]:
        """Drain the socket without blocking; the accepted messages in arrival order."""
        out = []
        for _ in range(max_packets):
            try:
                data, _addr = self.sock.recvfrom(MAX_DATAGRAM + 1)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on a later recv (Linux)
                continue
            msg = self.handle_packet(data, now)
            if msg is not None:
                out.append(msg)
        return out

    # -- neighbour tables ------------------------------------------------------------------
    def live_neighbours(self, now: float | None = None) -> list[int]:
        """Ids heard from within timeout_s (sorted); a silent one is dropped, and reappears
        when it speaks again."""
        now = self._now(now)
        return sorted(s for s, p in self._peers.items() if now - p.last_heard <= self.timeout_s)

    def dropped_neighbours(self, now: float | None = None) -> list[int]:
        """Ids heard from before but silent for longer than timeout_s (sorted)."""
        now = self._now(now)
        return sorted(s for s, p in self._peers.items() if now - p.last_heard > self.timeout_s)

    def latest(self, sender: int) -> Message | None:
        """The newest accepted message from ``sender`` (also once it has timed out)."""
        p = self._peers.get(int(sender))
        return None if p is None else p.message

    def last_heard(self, sender: int) -> float | None:
        p = self._peers.get(int(sender))
        return None if p is None else p.last_heard


def _addr(s: str) -> tuple[str, int]:
    host, _, port = s.rpartition(":")
    return host, int(port)


def link_from_config(config: Mapping | str, *, clock: Callable[[], float] = time.time,
                     allow_placeholder_key: bool = False, **overrides) -> NeighbourLink:
    """A NeighbourLink from a dict or a JSON file like ``onboard/link_example.json``.

    Keys: own_id, bind ("host:port"), peers (["host:port", ...]), multicast (null or
    {"group", "port", "interface", "ttl"}), hmac_key (string; null disables authentication),
    max_age_s, timeout_s, max_neighbours (the default schema's M), record_accepted (see
    :class:`NeighbourLink`; default 0). Keys starting with "_" are
    comments. The public placeholder key is refused unless ``allow_placeholder_key``.
    ``overrides`` replace constructor arguments (e.g. ``schema=``, ``sock=``)."""
    if isinstance(config, str):
        with open(config, encoding="utf-8") as f:
            config = json.load(f)
    cfg = {k: v for k, v in config.items() if not k.startswith("_")}
    key = cfg.get("hmac_key")
    if key == PLACEHOLDER_KEY and not allow_placeholder_key:
        raise ValueError("hmac_key is the public placeholder: set a secret shared key")
    mc = cfg.get("multicast")
    kwargs = dict(
        bind=_addr(cfg.get("bind", "0.0.0.0:0")),
        peers=[_addr(p) for p in cfg.get("peers", [])],
        multicast=None if not mc else (mc["group"], int(mc["port"])),
        interface=(mc or {}).get("interface", "0.0.0.0"),
        ttl=int((mc or {}).get("ttl", 1)),
        key=key,
        max_age_s=float(cfg.get("max_age_s", 0.3)),
        timeout_s=float(cfg.get("timeout_s", 1.0)),
        clock=clock,
        record_accepted=int(cfg.get("record_accepted", 0)),
    )
    kwargs.update(overrides)
    schema = kwargs.pop("schema", None) or default_schema(int(cfg.get("max_neighbours", 7)))
    return NeighbourLink(int(cfg["own_id"]), schema, **kwargs)
