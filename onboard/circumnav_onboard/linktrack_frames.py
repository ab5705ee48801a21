"""NoopLoop LinkTrack NodeFrame2 / NodeFrame3: the protocol constants and struct layouts, the
frame types (:class:`NodeFrame2`, :class:`NodeFrame3`, :class:`NodeRecord`, :class:`Role`),
the checksum, and decoding / encoding one complete frame (:func:`decode_frame`,
:func:`encode_frame`). The byte layouts and their source are documented in :mod:`.uwb_serial`.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass, field
from typing import NamedTuple, Union

__all__ = [
    "HEADER", "NODE_FRAME2_MARK", "NODE_FRAME3_MARK", "Role", "NodeRecord", "NodeFrame2", "NodeFrame3",
    "Frame", "encode_frame", "decode_frame", "checksum",
]

HEADER = 0x55
NODE_FRAME2_MARK = 0x04
NODE_FRAME3_MARK = 0x05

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
