"""Regenerate ``circle.ulg``: a small PX4 ULog of a known trajectory, for tests/test_ulog.py.

pyulog reads ULog files; this script writes one with a minimal, independent ULog writer
(:class:`ULogWriter`, only what is documented in the PX4 "ULog File Format" spec, all
little-endian):

* file header (16 bytes): magic ``55 4C 6F 67 01 12 35`` ("ULog" 01 12 35), version (u8, 1),
  timestamp (u64, microseconds since boot when logging started);
* definitions: ``B`` flag bits (first message; 8 compat + 8 incompat flag bytes + 3 u64
  appended-data offsets, all zero here), ``I`` info (u8 key length, key "type name",
  value), ``F`` format ("name:type field;type field;..."), ``P`` parameter (as ``I``);
* data: ``A`` add_logged_msg (u8 multi_id, u16 msg_id, name), ``D`` data (u16 msg_id, the
  struct bytes), ``L`` logged string (u8 level, u64 timestamp, text), ``S`` sync (8 magic
  bytes), ``O`` dropout (u16 duration in ms).

Every message is ``u16 size, u8 type, size bytes``. The topics are laid out the way PX4's
logger does (fields ordered by size, ``_padding0`` at the end of the format, not written in
the data messages), a subset of the uORB fields
of ``msg/VehicleLocalPosition.msg`` and ``msg/VehicleAttitude.msg`` (``q`` is the rotation
from the FRD body frame to NED, Hamilton, order w, x, y, z).

The trajectory (NED, :func:`trajectory`): a circle of radius 2 m about (north, east) =
(1.0, -0.5) at 1.5 m height (z = -1.5), one turn every 8 s, the vehicle facing the centre
(heading = atan2(east_c - east, north_c - north)), with a small roll and pitch in the
attitude. ``vehicle_local_position`` instance 0 at 25 Hz and ``vehicle_attitude`` at 50 Hz for
10 s; a decoy ``vehicle_local_position`` instance 1 (the same circle shifted by 100 m north,
subscribed first, msg_id 0) at 5 Hz, which a loader must not mix in. Values are stored as
float32, so a test compares with ``trajectory()`` rounded to float32.

Usage (from the repository root): ``python tests/data/make_ulog_fixture.py``
"""

from __future__ import annotations

import pathlib
import struct

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE / "circle.ulg"

MAGIC = b"ULog\x01\x12\x35"
SYNC = b"\x2F\x73\x13\x20\x25\x0C\xBB\x12"
START_US = 3_000_000                  # ULog header timestamp (us since boot)
LPOS_T0_US, LPOS_DT_US, LPOS_N = START_US + 200_000, 40_000, 250    # 25 Hz, 10 s
ATT_T0_US, ATT_DT_US, ATT_N = START_US + 210_000, 20_000, 500       # 50 Hz
DECOY_T0_US, DECOY_DT_US, DECOY_N = START_US + 205_000, 200_000, 50  # 5 Hz
CENTER_NE = (1.0, -0.5)
RADIUS = 2.0
HEIGHT = 1.5
OMEGA = 2 * np.pi / 8.0

LPOS_FIELDS = [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
               ("float", "x"), ("float", "y"), ("float", "z"),
               ("float", "vx"), ("float", "vy"), ("float", "vz"), ("float", "heading"),
               ("bool", "xy_valid"), ("bool", "z_valid"), ("bool", "v_xy_valid"), ("bool", "v_z_valid"),
               ("uint8_t", "xy_reset_counter"), ("uint8_t[3]", "_padding0")]
ATT_FIELDS = [("uint64_t", "timestamp"), ("uint64_t", "timestamp_sample"),
              ("float[4]", "q"), ("float[4]", "delta_q_reset"),
              ("uint8_t", "quat_reset_counter"), ("uint8_t[7]", "_padding0")]
_PACK = {"uint64_t": "Q", "float": "f", "bool": "?", "uint8_t": "B"}


class ULogWriter:
    """Builds a ULog file in memory (see the module docstring for the messages)."""

    def __init__(self, start_us: int):
        self.buf = bytearray(MAGIC + bytes([1]) + struct.pack("<Q", start_us))
        self._msg(b"B", bytes(16) + struct.pack("<3Q", 0, 0, 0))
        self._next_id = 0

    def _msg(self, kind: bytes, payload: bytes) -> None:
        self.buf += struct.pack("<HB", len(payload), kind[0]) + payload

    @staticmethod
    def _key_value(type_name: str, key: str, value) -> bytes:
        k = f"{type_name} {key}".encode()
        if type_name.startswith("char["):
            v = value.encode()
        else:
            v = struct.pack("<" + {"int32_t": "i", "float": "f", "uint32_t": "I"}[type_name], value)
        return bytes([len(k)]) + k + v

    def info(self, key: str, value: str) -> None:
        self._msg(b"I", self._key_value(f"char[{len(value.encode())}]", key, value))

    def parameter(self, type_name: str, name: str, value) -> None:
        self._msg(b"P", self._key_value(type_name, name, value))

    def format(self, name: str, fields) -> None:
        self._msg(b"F", (name + ":" + "".join(f"{t} {n};" for t, n in fields)).encode())

    def add_logged(self, name: str, multi_id: int) -> int:
        msg_id = self._next_id
        self._next_id += 1
        self._msg(b"A", struct.pack("<BH", multi_id, msg_id) + name.encode())
        return msg_id

    def data(self, msg_id: int, payload: bytes) -> None:
        self._msg(b"D", struct.pack("<H", msg_id) + payload)

    def logging(self, level: str, timestamp_us: int, text: str) -> None:
        self._msg(b"L", level.encode() + struct.pack("<Q", timestamp_us) + text.encode())

    def sync(self) -> None:
        self._msg(b"S", SYNC)

    def dropout(self, duration_ms: int) -> None:
        self._msg(b"O", struct.pack("<H", duration_ms))


def pack(fields, values: dict) -> bytes:
    """One data message's struct bytes: the fields in order (arrays ``type[n]``, missing values
    zero), without the trailing ``_padding`` fields (PX4's logger does not write them, and
    pyulog rejects a message longer than the format without its trailing padding)."""
    fields = list(fields)
    while fields and fields[-1][1].startswith("_padding"):
        fields.pop()
    out = bytearray()
    for t, name in fields:
        base, _, n = t.partition("[")
        n = int(n[:-1]) if n else 0
        v = values.get(name, [0] * n if n else 0)
        out += struct.pack("<" + (str(n) if n else "") + _PACK[base], *(v if n else [v]))
    return bytes(out)


def trajectory(t_s, north_offset: float = 0.0):
    """Truth at times t_s (s since the log start): dict of NED position (N, 3), velocity
    (N, 3), heading (N,), roll, pitch (N,) and the attitude quaternion q (N, 4) [w, x, y, z]."""
    t = np.asarray(t_s, dtype=np.float64)
    a = OMEGA * t
    n = CENTER_NE[0] + north_offset + RADIUS * np.cos(a)
    e = CENTER_NE[1] + RADIUS * np.sin(a)
    d = np.full_like(t, -HEIGHT)
    vn, ve, vd = -RADIUS * OMEGA * np.sin(a), RADIUS * OMEGA * np.cos(a), np.zeros_like(t)
    heading = np.arctan2(CENTER_NE[1] - e, CENTER_NE[0] + north_offset - n)
    roll, pitch = 0.05 * np.sin(3 * a), 0.03 * np.cos(2 * a)
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(heading / 2), np.sin(heading / 2)
    q = np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                  cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=-1)  # ZYX Euler
    return {"pos": np.stack([n, e, d], -1), "vel": np.stack([vn, ve, vd], -1), "heading": heading,
            "roll": roll, "pitch": pitch, "q": q}


def times_us(t0, dt, n):
    return t0 + dt * np.arange(n, dtype=np.int64)


def build_log(*, local_position: bool = True, attitude: bool = True, decoy: bool = True,
              drop_field: tuple[str, str] | None = None) -> bytes:
    """The fixture's bytes; the options leave a topic (or one field of one) out, for the
    loader's error tests."""
    lpos_fields, att_fields = list(LPOS_FIELDS), list(ATT_FIELDS)
    if drop_field is not None:
        topic, name = drop_field
        fields = lpos_fields if topic == "vehicle_local_position" else att_fields
        i = next(k for k, (_, n) in enumerate(fields) if n == name)
        t, _ = fields[i]  # keep the size: rename the field to a padding field
        fields[i] = ("uint8_t[%d]" % (4 * (int(t.partition("[")[2][:-1] or 1))), "_padding_x")
    w = ULogWriter(START_US)
    w.info("sys_name", "PX4")
    w.info("ver_hw", "SITL")
    w.parameter("int32_t", "SYS_AUTOSTART", 10016)
    w.parameter("float", "MPC_XY_VEL_MAX", 12.0)
    w.format("vehicle_local_position", lpos_fields)
    w.format("vehicle_attitude", att_fields)
    events = []  # (timestamp, order, msg_id, payload)
    if decoy and local_position:
        did = w.add_logged("vehicle_local_position", 1)
        ts = times_us(DECOY_T0_US, DECOY_DT_US, DECOY_N)
        tr = trajectory((ts - START_US) / 1e6, north_offset=100.0)
        for k, t in enumerate(ts):
            events.append((int(t), 2, did, _lpos_payload(lpos_fields, int(t), tr, k)))
    if local_position:
        lid = w.add_logged("vehicle_local_position", 0)
        ts = times_us(LPOS_T0_US, LPOS_DT_US, LPOS_N)
        tr = trajectory((ts - START_US) / 1e6)
        for k, t in enumerate(ts):
            events.append((int(t), 0, lid, _lpos_payload(lpos_fields, int(t), tr, k)))
    if attitude:
        aid = w.add_logged("vehicle_attitude", 0)
        ts = times_us(ATT_T0_US, ATT_DT_US, ATT_N)
        tr = trajectory((ts - START_US) / 1e6)
        for k, t in enumerate(ts):
            events.append((int(t), 1, aid, pack(att_fields, {
                "timestamp": int(t), "timestamp_sample": int(t) - 500, "q": [float(v) for v in tr["q"][k]],
                "delta_q_reset": [0.0, 0.0, 0.0, 0.0]})))
    w.logging("6", START_US + 100_000, "[commander] Takeoff detected")
    for i, (_, _, msg_id, payload) in enumerate(sorted(events, key=lambda e: (e[0], e[1]))):
        w.data(msg_id, payload)
        if i % 200 == 199:
            w.sync()
    w.dropout(12)
    return bytes(w.buf)


def _lpos_payload(fields, t_us, tr, k):
    p, v = tr["pos"][k], tr["vel"][k]
    return pack(fields, {"timestamp": t_us, "timestamp_sample": t_us - 1000,
                         "x": float(p[0]), "y": float(p[1]), "z": float(p[2]),
                         "vx": float(v[0]), "vy": float(v[1]), "vz": float(v[2]),
                         "heading": float(tr["heading"][k]),
                         "xy_valid": True, "z_valid": True, "v_xy_valid": True, "v_z_valid": k % 50 != 7})


def main():
    data = build_log()
    OUT.write_bytes(data)
    print(f"wrote {OUT} ({len(data)} bytes)")


if __name__ == "__main__":
    main()
