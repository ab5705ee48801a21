"""NoopLoop LinkTrack UWB serial protocol: the range-carrying NodeFrame2 and NodeFrame3.

A LinkTrack module in a distributed-ranging (DR) mode streams, over its UART (921600 baud by
default), frames that carry its ranges to the other modules. This module turns those bytes
into the raw range input of the filters (the 200 Hz samples that Algorithm 1 of the paper,
Sec. III-B, :mod:`circumnav_jax.uwb_preprocessing`, consumes):

* :class:`LinkTrackParser`: an incremental, resynchronising parser: ``feed(bytes)`` returns
  the frames completed so far; never raises on any byte content; counts what it saw in a
  :class:`ParserStats`;
* :class:`NodeFrame2`, :class:`NodeFrame3`, :class:`NodeRecord`: the parsed frames;
* :func:`ranges_from_frames`: per (own id, node id) pair, a time stamp and the distance in m
  (NaN where a node did not report), the filters' raw range input;
* :func:`encode_frame`: builds valid frames (tests, software-in-the-loop);
* :func:`iter_frames` (any binary file-like stream) and :func:`read_serial_frames` (a serial
  port through pyserial) as generators.

Protocol (common to all NLink frames)
-------------------------------------
All multi-byte fields are little-endian and packed (no padding)::

    offset  size  field
    0       1     frame header, 0x55
    1       1     function mark (0x04: NodeFrame2, 0x05: NodeFrame3)
    2       2     frame length (uint16): the whole frame, header and checksum included
    ...           payload
    L-1     1     checksum: the sum of bytes 0 .. L-2, modulo 256

Scales (the ``MULTIPLY_*`` constants of the reference unpacker): a distance or position is a
signed 24-bit integer in mm (value / 1000 -> m); a velocity int24 / 10000 -> m/s; the
voltage uint16 / 1000 -> V; an angle int16 / 100 -> deg; eop (estimated position precision)
uint8 / 100 -> m; an RSSI uint8 / -2 -> dB (fp_rssi: first-path power, rx_rssi: received
power). Times are uint32 in ms: ``system_time`` is the network's synchronised clock,
``local_time`` the module's own. Roles (:class:`Role`): 0 node, 1 anchor, 2 tag, 3 console,
4 data-transmission master, 5 data-transmission slave, 6 monitor.

NodeFrame2 (function mark 0x04; fixed part 119 bytes, 13 bytes per node)::

    offset  type           field
    0       uint8          header 0x55
    1       uint8          function mark 0x04
    2       uint16         frame length = 119 + 13 n + 1
    4       uint8          role
    5       uint8          id
    6       uint32         system_time (ms)
    10      uint8[3]       eop_3d (m * 100)
    13      int24[3]       pos_3d (m * 1000)
    22      int24[3]       vel_3d (m/s * 10000)
    31      9 bytes        reserved
    40      float32[3]     imu_gyro_3d (as sent)
    52      float32[3]     imu_acc_3d (as sent)
    64      12 bytes       reserved
    76      int16[3]       angle_3d (deg * 100)
    82      float32[4]     quaternion (in the order sent)
    98      4 bytes        reserved
    102     uint32         local_time (ms)
    106     10 bytes       reserved
    116     uint16         voltage (V * 1000)
    118     uint8          valid_node_count n
    119     n x 13 bytes   nodes: role uint8, id uint8, dis int24 (m * 1000), fp_rssi uint8,
                           rx_rssi uint8 (dB * -2), system_time uint32 (ms), 2 bytes reserved
    119+13n uint8          checksum

NodeFrame3 (function mark 0x05; fixed part 21 bytes, 7 bytes per node)::

    offset  type           field
    0       uint8          header 0x55
    1       uint8          function mark 0x05
    2       uint16         frame length = 21 + 7 n + 1
    4       uint8          role
    5       uint8          id
    6       uint32         local_time (ms)
    10      uint32         system_time (ms)
    14      4 bytes        reserved
    18      uint16         voltage (V * 1000)
    20      uint8          valid_node_count n
    21      n x 7 bytes    nodes: role uint8, id uint8, dis int24 (m * 1000), fp_rssi uint8,
                           rx_rssi uint8 (dB * -2)
    21+7n   uint8          checksum

Source of these layouts: NoopLoop's reference parser ``nooploop-dev/nlink_parser`` on GitHub,
``src/utils/nlink_unpack/nlink_linktrack_nodeframe2.c`` and ``nlink_linktrack_nodeframe3.c``
(packed structs ``nlt_nodeframe2_raw_t``/``nlt_nodeframe2_node_raw_t`` with
``fixed_part_size = 119``, ``function_mark = 0x04``; ``nlt_nodeframe3_raw_t``/
``nlt_nodeframe3_node_raw_t`` with ``fixed_part_size = 21``, ``function_mark = 0x05``), with
``nlink_utils.c/.h`` for the int24 decoding, the checksum and the scales; the older
``nlink_linktrack_node_frame2.h`` of the same project has the same NodeFrame2 layout, and
PX4's NoopLoop LinkTrack driver header names 0x05 as NodeFrame3 too. Note: function mark
0x06 is NodeFrame4 in that source (a different, tag-grouped layout), not NodeFrame3.

Validation beyond the reference parser (which trusts ``valid_node_count``): a frame is
accepted only when its declared length is exactly ``fixed + n * node + 1`` for its own node
count n. This makes resynchronisation after garbage sound: a candidate must match the header,
a known function mark, a plausible length, the checksum and the count.

Only what is written here was implemented; no code was copied from the sources above.
"""

from __future__ import annotations

import enum
import struct
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, NamedTuple, Sequence, Union

import numpy as np

__all__ = [
    "HEADER", "NODE_FRAME2_MARK", "NODE_FRAME3_MARK", "DEFAULT_BAUDRATE", "Role",
    "NodeRecord", "NodeFrame2", "NodeFrame3", "Frame", "ParserStats", "LinkTrackParser",
    "encode_frame", "decode_frame", "checksum", "ranges_from_frames", "RangeSamples",
    "iter_frames", "read_serial_frames", "SerialRangeSource",
]

HEADER = 0x55
NODE_FRAME2_MARK = 0x04
NODE_FRAME3_MARK = 0x05
DEFAULT_BAUDRATE = 921600

_DIS_SCALE = 1000.0  # MULTIPLY_DIS, MULTIPLY_POS
_VEL_SCALE = 10000.0  # MULTIPLY_VEL
_VOLT_SCALE = 1000.0  # MULTIPLY_VOLTAGE
_ANGLE_SCALE = 100.0  # MULTIPLY_ANGLE
_EOP_SCALE = 100.0  # MULTIPLY_EOP
_RSSI_SCALE = -2.0  # MULTIPLY_RSSI

# fixed parts (including header, mark and length; excluding nodes and checksum)
_F2_FIXED = struct.Struct("<BBHBBI3B9s9s9x3f3f12x3h4f4xI10xHB")
_F2_NODE = struct.Struct("<BB3sBBI2x")
_F3_FIXED = struct.Struct("<BBHBBII4xHB")
_F3_NODE = struct.Struct("<BB3sBB")


class Role(enum.IntEnum):
    """LinkTrack roles (``linktrack_role_e`` of the reference parser)."""

    NODE = 0
    ANCHOR = 1
    TAG = 2
    CONSOLE = 3
    DT_MASTER = 4
    DT_SLAVE = 5
    MONITOR = 6


@dataclass(frozen=True)
class NodeRecord:
    """One remote node's block in a NodeFrame2/NodeFrame3.

    Attributes
    ----------
    role, id : int
        The remote node's role (:class:`Role` value) and id.
    distance_m : float
        Range from the reporting module to this node (int24 mm / 1000).
    fp_rssi_dbm, rx_rssi_dbm : float
        First-path and received power (uint8 / -2), dB.
    system_time_ms : int or None
        NodeFrame2 only: the node block's system time (ms); None in a NodeFrame3.
    """

    role: int
    id: int
    distance_m: float
    fp_rssi_dbm: float = 0.0
    rx_rssi_dbm: float = 0.0
    system_time_ms: int | None = None


@dataclass(frozen=True)
class NodeFrame3:
    """A parsed NodeFrame3 (function mark 0x05): the reporting module and its ranges.

    ``raw`` holds the frame's exact bytes as received (empty for a frame built in code); it
    takes no part in equality.
    """

    role: int
    id: int
    local_time_ms: int
    system_time_ms: int
    voltage_v: float
    nodes: tuple[NodeRecord, ...]
    raw: bytes = field(default=b"", compare=False, repr=False)

    kind = "NodeFrame3"
    function_mark = NODE_FRAME3_MARK


@dataclass(frozen=True)
class NodeFrame2:
    """A parsed NodeFrame2 (function mark 0x04): the reporting module, its own navigation
    state (position, velocity, IMU, attitude) and its ranges. Units: see the module docstring.
    ``raw``: the exact bytes as received (no part in equality)."""

    role: int
    id: int
    local_time_ms: int
    system_time_ms: int
    voltage_v: float
    nodes: tuple[NodeRecord, ...]
    pos_3d_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    vel_3d_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    eop_3d_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_gyro_3d: tuple[float, float, float] = (0.0, 0.0, 0.0)
    imu_acc_3d: tuple[float, float, float] = (0.0, 0.0, 0.0)
    angle_3d_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    raw: bytes = field(default=b"", compare=False, repr=False)

    kind = "NodeFrame2"
    function_mark = NODE_FRAME2_MARK


Frame = Union[NodeFrame2, NodeFrame3]


class _Spec(NamedTuple):
    kind: str
    mark: int
    fixed_size: int
    node_size: int

    @property
    def min_length(self) -> int:
        return self.fixed_size + 1

    @property
    def max_length(self) -> int:
        return self.fixed_size + 255 * self.node_size + 1


_SPECS = (
    _Spec("NodeFrame2", NODE_FRAME2_MARK, _F2_FIXED.size, _F2_NODE.size),
    _Spec("NodeFrame3", NODE_FRAME3_MARK, _F3_FIXED.size, _F3_NODE.size),
)


def _spec_for(mark: int) -> _Spec | None:
    for spec in _SPECS:
        if spec.mark == mark:
            return spec
    return None


def checksum(data: bytes) -> int:
    """The NLink checksum of ``data`` (all bytes before the checksum byte): sum modulo 256."""
    return sum(data) & 0xFF


# ---------------------------------------------------------------------------------------
# decoding

def _int24(b: bytes) -> int:
    return int.from_bytes(b, "little", signed=True)


def _decode_nodes(spec: _Spec, data: bytes, count: int) -> tuple[NodeRecord, ...]:
    nodes = []
    for i in range(count):
        off = spec.fixed_size + i * spec.node_size
        if spec.mark == NODE_FRAME2_MARK:
            role, nid, dis, fp, rx, st = _F2_NODE.unpack_from(data, off)
        else:
            role, nid, dis, fp, rx = _F3_NODE.unpack_from(data, off)
            st = None
        nodes.append(NodeRecord(role, nid, _int24(dis) / _DIS_SCALE, fp / _RSSI_SCALE,
                                rx / _RSSI_SCALE, st))
    return tuple(nodes)


def _decode_checked(spec: _Spec, data: bytes) -> Frame:
    """Decode a frame whose header, length, checksum and count were already validated."""
    if spec.mark == NODE_FRAME3_MARK:
        _, _, _, role, fid, local, system, volt, count = _F3_FIXED.unpack_from(data, 0)
        return NodeFrame3(role, fid, local, system, volt / _VOLT_SCALE,
                          _decode_nodes(spec, data, count), raw=bytes(data))
    v = _F2_FIXED.unpack_from(data, 0)
    (_, _, _, role, fid, system), eop, (pos, vel) = v[:6], v[6:9], v[9:11]
    gyro, acc, angle, quat = v[11:14], v[14:17], v[17:20], v[20:24]
    local, volt, count = v[24:27]
    return NodeFrame2(
        role, fid, local, system, volt / _VOLT_SCALE, _decode_nodes(spec, data, count),
        pos_3d_m=tuple(_int24(pos[3 * k:3 * k + 3]) / _DIS_SCALE for k in range(3)),
        vel_3d_mps=tuple(_int24(vel[3 * k:3 * k + 3]) / _VEL_SCALE for k in range(3)),
        eop_3d_m=tuple(e / _EOP_SCALE for e in eop),
        imu_gyro_3d=tuple(gyro), imu_acc_3d=tuple(acc),
        angle_3d_deg=tuple(a / _ANGLE_SCALE for a in angle), quaternion=tuple(quat),
        raw=bytes(data))


def _length_problem(spec: _Spec, length: int) -> str | None:
    """Why a declared frame length is impossible for ``spec`` (None when plausible)."""
    if length > spec.max_length:
        return "oversized"
    if length < spec.min_length or (length - spec.min_length) % spec.node_size:
        return "bad_length"
    return None


def _content_problem(spec: _Spec, data: bytes) -> str | None:
    """Checksum and node-count checks of a complete candidate (None when valid)."""
    if checksum(data[:-1]) != data[-1]:
        return "checksum"
    count = data[spec.fixed_size - 1]
    if spec.fixed_size + count * spec.node_size + 1 != len(data):
        return "count_mismatch"
    return None


def decode_frame(data: bytes) -> Frame | None:
    """Decode exactly one complete frame; None when ``data`` is not one valid frame.

    Checks the header (0x55), the function mark (0x04 or 0x05), that the length field equals
    ``len(data)`` and is plausible, the checksum and the node count. Never raises on bytes.
    """
    data = bytes(data)
    if len(data) < 4 or data[0] != HEADER:
        return None
    spec = _spec_for(data[1])
    if spec is None:
        return None
    length = data[2] | data[3] << 8
    if length != len(data) or _length_problem(spec, length) or _content_problem(spec, data):
        return None
    return _decode_checked(spec, data)


# ---------------------------------------------------------------------------------------
# encoding

def _quantise(value: float, scale: float, lo: int, hi: int, name: str) -> int:
    q = int(round(float(value) * scale))
    if not lo <= q <= hi:
        raise ValueError(f"{name}={value!r} does not fit the protocol field ({lo}..{hi} after x{scale})")
    return q


def _int24_bytes(value: float, scale: float, name: str) -> bytes:
    return _quantise(value, scale, -(1 << 23), (1 << 23) - 1, name).to_bytes(3, "little", signed=True)


def _uint(value: int, bits: int, name: str) -> int:
    v = int(value)
    if not 0 <= v < (1 << bits):
        raise ValueError(f"{name}={value!r} does not fit uint{bits}")
    return v


def _encode_node(mark: int, node: NodeRecord) -> bytes:
    head = (_uint(node.role, 8, "node.role"), _uint(node.id, 8, "node.id"),
            _int24_bytes(node.distance_m, _DIS_SCALE, "distance_m"),
            _quantise(node.fp_rssi_dbm, _RSSI_SCALE, 0, 255, "fp_rssi_dbm"),
            _quantise(node.rx_rssi_dbm, _RSSI_SCALE, 0, 255, "rx_rssi_dbm"))
    if mark == NODE_FRAME3_MARK:
        return _F3_NODE.pack(*head)
    st = 0 if node.system_time_ms is None else node.system_time_ms
    return _F2_NODE.pack(*head, _uint(st, 32, "node.system_time_ms"))


def encode_frame(frame: Frame) -> bytes:
    """Build the exact bytes of a valid NodeFrame2 or NodeFrame3 (length and checksum filled in).

    Values are quantised to the protocol's scales (module docstring); reserved bytes are zero.
    ``decode_frame(encode_frame(f)) == f`` whenever ``f``'s values are on the protocol's grid.

    Raises
    ------
    ValueError
        When a value does not fit its field (more than 255 nodes, a distance beyond
        +-8388.607 m, an RSSI outside [-127.5, 0] dB, ...).
    TypeError
        When ``frame`` is not a :class:`NodeFrame2` or :class:`NodeFrame3`.
    """
    if not isinstance(frame, (NodeFrame2, NodeFrame3)):
        raise TypeError(f"cannot encode {type(frame).__name__}")
    spec = _spec_for(frame.function_mark)
    n = len(frame.nodes)
    if n > 255:
        raise ValueError(f"{n} nodes: a frame carries at most 255")
    length = spec.fixed_size + n * spec.node_size + 1
    common = (HEADER, spec.mark, length, _uint(frame.role, 8, "role"), _uint(frame.id, 8, "id"))
    volt = _quantise(frame.voltage_v, _VOLT_SCALE, 0, 0xFFFF, "voltage_v")
    local = _uint(frame.local_time_ms, 32, "local_time_ms")
    system = _uint(frame.system_time_ms, 32, "system_time_ms")
    if spec.mark == NODE_FRAME3_MARK:
        fixed = _F3_FIXED.pack(*common, local, system, volt, n)
    else:
        f = frame
        fixed = _F2_FIXED.pack(
            *common, system,
            *(_quantise(e, _EOP_SCALE, 0, 255, "eop_3d_m") for e in f.eop_3d_m),
            b"".join(_int24_bytes(p, _DIS_SCALE, "pos_3d_m") for p in f.pos_3d_m),
            b"".join(_int24_bytes(v, _VEL_SCALE, "vel_3d_mps") for v in f.vel_3d_mps),
            *map(float, f.imu_gyro_3d), *map(float, f.imu_acc_3d),
            *(_quantise(a, _ANGLE_SCALE, -(1 << 15), (1 << 15) - 1, "angle_3d_deg") for a in f.angle_3d_deg),
            *map(float, f.quaternion), local, volt, n)
    body = fixed + b"".join(_encode_node(spec.mark, node) for node in frame.nodes)
    return body + bytes([checksum(body)])


# ---------------------------------------------------------------------------------------
# streaming parser

@dataclass
class ParserStats:
    """What a :class:`LinkTrackParser` has seen.

    Every byte fed ends up in exactly one place:
    ``bytes_fed == bytes_in_frames + bytes_skipped + parser.bytes_buffered``.

    Rejected candidates (a 0x55 followed by a known function mark) are counted by reason;
    each rejection skips one byte and the scan resumes, so one damaged frame may produce more
    than one rejection (when its payload holds further 0x55 bytes) and garbage that is not a
    candidate is only counted in ``bytes_skipped``.

    Attributes
    ----------
    frames_ok : dict
        Valid frames per type (``{"NodeFrame2": n2, "NodeFrame3": n3}``).
    checksum_failures : int
        Complete candidates whose checksum does not match.
    truncated : int
        Candidates cut short: a checksum failure whose span holds the start of another
        plausible frame (the next frame began before this one ended), or, at :meth:`~LinkTrackParser.flush`,
        a candidate the stream ended inside.
    oversized : int
        Candidates declaring a length above the type's maximum (255 nodes).
    bad_length : int
        Candidates declaring a length below the fixed part or off the node stride.
    count_mismatch : int
        Candidates with a valid checksum whose node count disagrees with the length.
    """

    bytes_fed: int = 0
    bytes_in_frames: int = 0
    bytes_skipped: int = 0
    frames_ok: dict = field(default_factory=lambda: {spec.kind: 0 for spec in _SPECS})
    checksum_failures: int = 0
    truncated: int = 0
    oversized: int = 0
    bad_length: int = 0
    count_mismatch: int = 0

    @property
    def frames_total(self) -> int:
        """All valid frames."""
        return sum(self.frames_ok.values())

    @property
    def rejected_total(self) -> int:
        """All rejected candidates."""
        return self.checksum_failures + self.truncated + self.oversized + self.bad_length + self.count_mismatch


def _holds_candidate_start(data: bytes, start: int) -> bool:
    """Whether a plausible frame header (0x55, known mark, plausible length) begins at or
    after ``start`` inside ``data``."""
    pos = data.find(HEADER, start)
    while 0 <= pos:
        if pos + 1 < len(data):
            spec = _spec_for(data[pos + 1])
            if spec is not None:
                if pos + 3 >= len(data) or _length_problem(spec, data[pos + 2] | data[pos + 3] << 8) is None:
                    return True
        pos = data.find(HEADER, pos + 1)
    return False


class LinkTrackParser:
    """Incremental parser of a LinkTrack byte stream (NodeFrame2 and NodeFrame3).

    Feed it chunks of any size with :meth:`feed`; it returns the frames completed by that
    chunk and keeps the unfinished rest. It scans for 0x55, checks the function mark, the
    declared length (plausible for the type), waits until the whole candidate is there, then
    checks the checksum and the node count; a failed candidate skips one byte (so a valid
    frame starting inside a damaged one is never lost) and the scan resumes. The result is
    independent of how the stream is split into chunks. No input bytes make it raise.

    The buffer never exceeds the largest frame (3435 bytes for 255 nodes in a NodeFrame2)
    plus one chunk. A garbage header that declares a long plausible length delays the frames
    after it until that many bytes have arrived (at most about 37 ms at 921600 baud).

    Examples
    --------
    >>> parser = LinkTrackParser()
    >>> frames = parser.feed(b"noise" + encode_frame(NodeFrame3(2, 0, 10, 10, 5.0, ())))
    >>> [f.kind for f in frames], parser.stats.bytes_skipped
    (['NodeFrame3'], 5)
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.stats = ParserStats()

    @property
    def bytes_buffered(self) -> int:
        """Bytes kept for a frame not yet complete."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Append ``data`` (any bytes-like object) and return the frames it completed, in order."""
        self._buf += data
        self.stats.bytes_fed += len(data)
        return self._scan(final=False)

    def flush(self) -> list[Frame]:
        """End of stream: resolve what is buffered. Candidates that cannot complete count as
        truncated; frames after them are still recovered; the buffer ends empty."""
        return self._scan(final=True)

    def _scan(self, final: bool) -> list[Frame]:
        buf, st = self._buf, self.stats
        frames: list[Frame] = []
        pos, n = 0, len(buf)
        while True:
            start = buf.find(HEADER, pos)
            if start < 0:
                st.bytes_skipped += n - pos
                pos = n
                break
            st.bytes_skipped += start - pos
            pos = start
            if n - pos < 2:
                if final:
                    st.bytes_skipped += 1
                    pos += 1
                    continue
                break
            spec = _spec_for(buf[pos + 1])
            if spec is None:  # a 0x55 in garbage
                st.bytes_skipped += 1
                pos += 1
                continue
            if n - pos < 4:
                if final:
                    st.truncated += 1
                    st.bytes_skipped += 1
                    pos += 1
                    continue
                break
            length = buf[pos + 2] | buf[pos + 3] << 8
            problem = _length_problem(spec, length)
            if problem is None and n - pos < length:
                if not final:
                    break
                problem = "truncated"
            if problem is None:
                data = bytes(buf[pos:pos + length])
                problem = _content_problem(spec, data)
                if problem == "checksum" and _holds_candidate_start(data, 1):
                    problem = "truncated"
                if problem is None:
                    frames.append(_decode_checked(spec, data))
                    st.frames_ok[spec.kind] += 1
                    st.bytes_in_frames += length
                    pos += length
                    continue
            if problem == "checksum":
                st.checksum_failures += 1
            else:
                setattr(st, problem, getattr(st, problem) + 1)
            st.bytes_skipped += 1
            pos += 1
        del buf[:pos]
        return frames


# ---------------------------------------------------------------------------------------
# frames -> the filters' raw range input

class RangeSamples(NamedTuple):
    """Raw ranges, one row per frame.

    Attributes
    ----------
    time_s : ndarray (T,)
        The frame's time stamp (its ``system_time_ms`` / 1000 by default).
    pairs : ndarray (P, 2) int
        The columns: (own id, node id), own id being the reporting module.
    distance_m : ndarray (T, P) float64
        Distance of each pair in that frame; NaN where the frame does not report the pair
        (another module's frame, or a node that did not answer): the "missing" value that
        :func:`circumnav_jax.uwb_preprocessing.sample_step` skips.
    """

    time_s: np.ndarray
    pairs: np.ndarray
    distance_m: np.ndarray


def ranges_from_frames(frames: Iterable[Frame], pairs: Sequence[tuple[int, int]] | None = None,
                       clock: str = "system") -> RangeSamples:
    """Turn parsed frames into the filters' raw range input.

    Parameters
    ----------
    frames : iterable of NodeFrame2 / NodeFrame3
        In arrival order (e.g. from :func:`iter_frames`); frames from several modules may be
        mixed.
    pairs : sequence of (own id, node id), optional
        The columns wanted, in order (e.g. the links of the filter). Default: every pair seen,
        sorted. Records of other pairs are ignored.
    clock : {"system", "local"}
        Time stamp source: the network-synchronised ``system_time`` (default) or the module's
        ``local_time``; ms -> s. The uint32 ms clocks wrap after about 49.7 days (not unwrapped).

    Returns
    -------
    RangeSamples
    """
    if clock not in ("system", "local"):
        raise ValueError(f"clock must be 'system' or 'local', not {clock!r}")
    frames = list(frames)
    if pairs is None:
        pairs = sorted({(f.id, node.id) for f in frames for node in f.nodes})
    pairs = [(int(a), int(b)) for a, b in pairs]
    column = {pair: k for k, pair in enumerate(pairs)}
    distance = np.full((len(frames), len(pairs)), np.nan)
    times = np.empty(len(frames))
    for t, f in enumerate(frames):
        times[t] = (f.system_time_ms if clock == "system" else f.local_time_ms) / 1000.0
        for node in f.nodes:
            k = column.get((f.id, node.id))
            if k is not None:
                distance[t, k] = node.distance_m
    return RangeSamples(times, np.asarray(pairs, dtype=np.int64).reshape(-1, 2), distance)


# ---------------------------------------------------------------------------------------
# readers

def iter_frames(stream: Any, parser: LinkTrackParser | None = None, chunk_size: int = 4096) -> Iterator[Frame]:
    """Frames from a binary file-like ``stream`` (anything with ``read(n)``) until its end.

    An empty read (or None, from a non-blocking stream with nothing ready) is taken as the
    end of the stream; the parser is then flushed. Pass your own ``parser`` to read its
    :attr:`~LinkTrackParser.stats` afterwards.
    """
    if parser is None:
        parser = LinkTrackParser()
    while True:
        chunk = stream.read(chunk_size)
        if not chunk:
            yield from parser.flush()
            return
        yield from parser.feed(chunk)


def read_serial_frames(port: Any, baudrate: int = DEFAULT_BAUDRATE, parser: LinkTrackParser | None = None,
                       timeout_s: float = 0.05, max_frames: int | None = None,
                       max_idle_s: float | None = None) -> Iterator[Frame]:
    """Frames from a LinkTrack on a serial port, as they arrive (a generator).

    Parameters
    ----------
    port : str or serial.Serial
        A device name (``"/dev/ttyUSB0"``, ``"COM3"``) or any pyserial URL (``"loop://"``,
        ``"socket://host:port"``, ``"rfc2217://..."``), opened with
        ``serial.serial_for_url(port, baudrate=baudrate, timeout=timeout_s)`` (for a device
        name that is ``serial.Serial(port, baudrate)``) and closed when the generator ends;
        or an already open port object (anything with ``read`` and ``in_waiting``), left open.
    baudrate : int
        921600 (the LinkTrack default) unless configured otherwise in NAssistant.
    parser : LinkTrackParser, optional
        Pass one to read its stats.
    timeout_s : float
        Read timeout of a port opened here: how long one read waits for the first byte.
    max_frames : int, optional
        Stop after this many frames.
    max_idle_s : float, optional
        Stop when no byte arrived for this long (default: run until closed).
    """
    if parser is None:
        parser = LinkTrackParser()
    own = not hasattr(port, "read")
    if own:
        import serial  # pyserial; imported here so the rest of the module works without it

        port = serial.serial_for_url(port, baudrate=baudrate, timeout=timeout_s)
    try:
        count, last_data = 0, time.monotonic()
        while True:
            chunk = port.read(max(1, port.in_waiting))
            now = time.monotonic()
            if chunk:
                last_data = now
                for frame in parser.feed(chunk):
                    yield frame
                    count += 1
                    if max_frames is not None and count >= max_frames:
                        return
            elif max_idle_s is not None and now - last_data >= max_idle_s:
                return
    finally:
        if own:
            port.close()


class SerialRangeSource:
    """The onboard runtime's UWB input: this agent's LinkTrack on a serial port, read without
    blocking inside the real-time loop (select on :meth:`fileno`, then :meth:`poll`).

    Parameters
    ----------
    port : str or port object
        A device name or pyserial URL (opened with ``timeout=0``: reads never block), or an
        already open port object with ``read``, ``in_waiting`` and ``fileno``.
    module_id : int
        This agent's own LinkTrack id: only the frames it reports are used (a module in DR
        mode may also relay others' frames).
    agents : mapping {node id: agent id}
        Which swarm agent each remote LinkTrack id belongs to; ranges to other ids are
        counted in ``unknown_node`` and dropped.
    """

    def __init__(self, port: Any, module_id: int, agents: dict, baudrate: int = DEFAULT_BAUDRATE):
        self.parser = LinkTrackParser()
        self.module_id = int(module_id)
        self.agents = {int(k): int(v) for k, v in agents.items()}
        self._own = not hasattr(port, "read")
        if self._own:
            import serial

            port = serial.serial_for_url(port, baudrate=baudrate, timeout=0)
        self.port = port
        self.counts = {"frames": 0, "other_module": 0, "unknown_node": 0, "ranges": 0}

    def fileno(self) -> int:
        return self.port.fileno()

    def poll(self) -> list[tuple[int, float]]:
        """(peer agent id, raw range in m) of every range received since the last poll."""
        out = []
        try:
            chunk = self.port.read(max(1, self.port.in_waiting))
        except (OSError, ValueError):  # a port that went away: no ranges (the runtime's UWB timeout acts)
            return out
        for frame in self.parser.feed(chunk or b""):
            self.counts["frames"] += 1
            if frame.id != self.module_id:
                self.counts["other_module"] += 1
                continue
            for node in frame.nodes:
                peer = self.agents.get(node.id)
                if peer is None:
                    self.counts["unknown_node"] += 1
                    continue
                out.append((peer, float(node.distance_m)))
                self.counts["ranges"] += 1
        return out

    def close(self) -> None:
        if self._own:
            self.port.close()
