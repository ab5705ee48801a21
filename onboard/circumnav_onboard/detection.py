"""The target-detection message: what a detector (e.g. YOLOv5 on the colour image) and the
aligned depth image send to the estimator, one detection per message.

Standard library + numpy only; never imports ``circumnav_jax``. Its conversion to q_i0 with
the camera model is :func:`circumnav_jax.estimation.detection_input.detection_to_q_i0` in the library
and, on the companion computer, the exported ``detect`` function (``circumnav export``),
which the runtime applies to each fresh detection received by :class:`DetectionSource`.

Message (:class:`Detection`)
----------------------------
============  =======  ============================================================
field         unit     meaning
============  =======  ============================================================
u_px, v_px    px       target pixel: column (right) and row (down) in the image
depth_m       m        D: depth along the optical axis (z of the optical frame) > 0
confidence    1        detector score in [0, 1]
timestamp_s   s        capture time of the image, on the estimator's clock
camera_id     -        uint8: which camera
============  =======  ============================================================

Binary encoding (48 bytes, little-endian, ``struct`` format ``<2sBBdddddI``)::

    offset  type      field
    0       2 bytes   magic b"CD"
    2       uint8     version (1)
    3       uint8     camera_id
    4       float64   timestamp_s
    12      float64   u_px
    20      float64   v_px
    28      float64   depth_m
    36      float64   confidence
    44      uint32    CRC-32 (zlib.crc32) of bytes 0..43

JSON encoding: one object, ``{"type": "detection", "version": 1, "camera_id": 0,
"timestamp_s": ..., "u_px": ..., "v_px": ..., "depth_m": ..., "confidence": ...}``
(unknown keys are ignored so later versions can add fields; floats written with ``repr``
precision, so the round trip is exact; NaN and infinities are never written).

Decoding never raises on bad input: :func:`decode_binary` and :func:`decode_json` return None
and count the reason in a :class:`DecodeStats` (``truncated``, ``bad_length``, ``bad_magic``,
``bad_version``, ``bad_crc``, ``bad_json``, ``missing_field``, ``bad_field_type``,
``not_finite``, ``bad_depth``, ``bad_confidence``, ``bad_camera_id``, ``bad_type``).
:func:`is_fresh` decides whether a detection counts as "target visible" now: stale (older
than ``max_age_s``, or from the future beyond ``max_future_s``) or low-confidence (below
``min_confidence``) detections do not.
"""

from __future__ import annotations

import json
import math
import socket  # noqa: F401 - importable from here as before
import struct
import zlib
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from .udp import udp_socket

__all__ = ["MAGIC", "VERSION", "BINARY_SIZE", "Detection", "DecodeStats", "validate_detection",
           "encode_binary", "decode_binary", "encode_json", "decode_json", "is_fresh", "DetectionSource"]

MAGIC = b"CD"
VERSION = 1
_BIN = struct.Struct("<2sBBdddddI")
BINARY_SIZE = _BIN.size  # 48
_JSON_TYPE = "detection"
_FLOAT_FIELDS = ("timestamp_s", "u_px", "v_px", "depth_m", "confidence")


class Detection(NamedTuple):
    """One target detection (units and meaning: module docstring)."""

    u_px: float
    v_px: float
    depth_m: float
    confidence: float
    timestamp_s: float
    camera_id: int = 0


@dataclass
class DecodeStats:
    """Counts of decoded messages: ``ok`` and the rejected ones by reason."""

    ok: int = 0
    rejected: Counter = field(default_factory=Counter)

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())


def _reject(stats: DecodeStats | None, reason: str) -> None:
    if stats is not None:
        stats.rejected[reason] += 1
    return None


def validate_detection(det: Detection) -> str | None:
    """The reason ``det`` is not a valid detection (see the module docstring), or None."""
    cid = det.camera_id
    if isinstance(cid, bool) or not isinstance(cid, (int, np.integer)) or not 0 <= cid <= 255:
        return "bad_camera_id"
    values = (det.timestamp_s, det.u_px, det.v_px, det.depth_m, det.confidence)
    if any(isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) for x in values):
        return "bad_field_type"
    try:
        if not all(math.isfinite(x) for x in values):
            return "not_finite"
    except OverflowError:  # an int too large for a float
        return "not_finite"
    if not det.depth_m > 0.0:
        return "bad_depth"
    if not 0.0 <= det.confidence <= 1.0:
        return "bad_confidence"
    return None


def _checked(det: Detection) -> Detection:
    reason = validate_detection(det)
    if reason is not None:
        raise ValueError(f"invalid detection ({reason}): {det!r}")
    return det


def encode_binary(det: Detection) -> bytes:
    """The 48-byte binary message (layout: module docstring).

    Raises
    ------
    ValueError
        For an invalid detection (:func:`validate_detection`).
    """
    d = _checked(det)
    body = _BIN.pack(MAGIC, VERSION, int(d.camera_id), float(d.timestamp_s), float(d.u_px), float(d.v_px),
                     float(d.depth_m), float(d.confidence), 0)[:-4]
    return body + struct.pack("<I", zlib.crc32(body))


def decode_binary(data: Any, stats: DecodeStats | None = None) -> Detection | None:
    """Decode a binary message; None (and the reason counted in ``stats``) when it is not a
    valid version-1 detection. Never raises."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        return _reject(stats, "bad_type")
    data = bytes(data)
    if len(data) < len(MAGIC):
        return _reject(stats, "truncated")
    if data[:len(MAGIC)] != MAGIC:
        return _reject(stats, "bad_magic")
    if len(data) < 3:
        return _reject(stats, "truncated")
    if data[2] != VERSION:
        return _reject(stats, "bad_version")
    if len(data) != BINARY_SIZE:
        return _reject(stats, "truncated" if len(data) < BINARY_SIZE else "bad_length")
    _, _, cid, t, u, v, depth, conf, crc = _BIN.unpack(data)
    if zlib.crc32(data[:-4]) != crc:
        return _reject(stats, "bad_crc")
    return _accept(Detection(u, v, depth, conf, t, cid), stats)


def _accept(det: Detection, stats):
    """A decoded detection if it is valid (counted as ok), else None with the reason counted."""
    reason = validate_detection(det)
    if reason is not None:
        return _reject(stats, reason)
    if stats is not None:
        stats.ok += 1
    return det


def encode_json(det: Detection) -> str:
    """The JSON message (module docstring). Raises ValueError for an invalid detection."""
    d = _checked(det)
    obj = {"type": _JSON_TYPE, "version": VERSION, "camera_id": int(d.camera_id)}
    obj.update({name: float(getattr(d, name)) for name in _FLOAT_FIELDS})
    return json.dumps(obj, allow_nan=False, separators=(",", ":"))


def decode_json(text: Any, stats: DecodeStats | None = None) -> Detection | None:
    """Decode a JSON message (str or UTF-8 bytes); None (reason counted in ``stats``) when it
    is not a valid version-1 detection. Never raises."""
    if isinstance(text, (bytes, bytearray, memoryview)):
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError:
            return _reject(stats, "bad_json")
    if not isinstance(text, str):
        return _reject(stats, "bad_type")
    try:
        obj = json.loads(text)
    except (ValueError, RecursionError):
        return _reject(stats, "bad_json")
    if not isinstance(obj, dict):
        return _reject(stats, "bad_json")
    if "type" not in obj or "version" not in obj:
        return _reject(stats, "missing_field")
    if obj["type"] != _JSON_TYPE:
        return _reject(stats, "bad_magic")
    if isinstance(obj["version"], bool) or obj["version"] != VERSION:
        return _reject(stats, "bad_version")
    if any(name not in obj for name in _FLOAT_FIELDS + ("camera_id",)):
        return _reject(stats, "missing_field")
    values = [obj[name] for name in _FLOAT_FIELDS]
    if any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in values):
        return _reject(stats, "bad_field_type")
    cid = obj["camera_id"]
    if isinstance(cid, bool) or not isinstance(cid, int):
        return _reject(stats, "bad_camera_id")
    try:
        t, u, v, depth, conf = (float(x) for x in values)
    except OverflowError:
        return _reject(stats, "not_finite")
    return _accept(Detection(u, v, depth, conf, t, cid), stats)


def is_fresh(det: Detection | None, now_s: float, max_age_s: float = 0.2, min_confidence: float = 0.5,
             max_future_s: float = 0.02) -> bool:
    """Whether ``det`` counts as "target visible" at time ``now_s``.

    It must be valid (:func:`validate_detection`), have ``confidence >= min_confidence`` and
    an age ``now_s - timestamp_s`` in ``[-max_future_s, max_age_s]`` (a detection from the
    future beyond the tolerance means a clock error and is not trusted). The defaults suit the
    10 Hz detection rate of DESIGN.md: at most two periods old.
    """
    if det is None or validate_detection(det) is not None:
        return False
    age = float(now_s) - float(det.timestamp_s)
    return bool(det.confidence >= min_confidence and -max_future_s <= age <= max_age_s)


class DetectionSource:
    """Detections over UDP (binary or JSON messages, one per datagram), read without blocking
    inside the real-time loop: select on :meth:`fileno`, then :meth:`poll`. Invalid
    datagrams are dropped and counted in ``stats`` (never raised)."""

    def __init__(self, bind: tuple[str, int] = ("127.0.0.1", 0), *, camera_id: int | None = None):
        self.sock = udp_socket(bind, proto=0, blocking=False)  # proto 0: the system's default (UDP)
        self.camera_id = camera_id
        self.stats = DecodeStats()

    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()[:2]

    def fileno(self) -> int:
        return self.sock.fileno()

    def poll(self, max_packets: int = 1000) -> list[Detection]:
        out = []
        for _ in range(int(max_packets)):
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            det = decode_json(data, self.stats) if data[:1] == b"{" else decode_binary(data, self.stats)
            if det is None:
                continue
            if self.camera_id is not None and det.camera_id != self.camera_id:
                self.stats.rejected["other_camera"] += 1
                continue
            out.append(det)
        return out

    def close(self) -> None:
        self.sock.close()
