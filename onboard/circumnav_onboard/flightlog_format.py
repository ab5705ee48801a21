"""The flight-log file format (documented in :mod:`.flightlog`): its constants, the
:class:`Record` type, :class:`FlightLogError`, encoding one record (:func:`encode_record`)
and the file header (writing and parsing it).
"""

from __future__ import annotations

import json
import math
import struct
import sys
import time
import zlib
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

__all__ = ["FILE_MAGIC", "RECORD_MAGIC", "VERSION", "FILE_HEADER", "RECORD_HEADER", "MAX_KIND",
           "FlightLogError", "Record", "encode_record"]


FILE_MAGIC = b"\x89CNAVLG\n"
RECORD_MAGIC = b"\xd3CNR"
VERSION = 1
FILE_HEADER = struct.Struct("<8sHHII")  # magic, version, flags, blob length, blob CRC
RECORD_HEADER = struct.Struct("<4s12sIII")  # magic, kind, payload length, payload CRC, header CRC
MAX_KIND = 12
_U32 = struct.Struct("<I")
_STORABLE_KINDS = frozenset("biufc")
_BIG_HOST = sys.byteorder == "big"


class FlightLogError(ValueError):
    """A file that cannot be read as a flight log (the message names the file)."""


@dataclass(frozen=True)
class Record:
    """One record: its kind, the named arrays (numpy, writable; one record's arrays share a
    buffer of their own, not the file's), the caller's meta, and
    from the index: ``seq`` (record number within its writer session), ``t_write`` (the
    writer's time.time()), ``offset`` (byte offset of the record in the file)."""

    kind: str
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)
    seq: int = -1
    t_write: float = math.nan
    offset: int = -1


# -- encoding ------------------------------------------------------------------------------

def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON-serialisable")


def _dumps(obj) -> str:
    return json.dumps(obj, separators=(",", ":"), default=_json_default, allow_nan=True)


def _encode_json_mapping(what: str, m: Mapping | None) -> str:
    """JSON text of a str-keyed mapping; TypeError/ValueError naming the offending key."""
    if m is None:
        return "{}"
    if not isinstance(m, Mapping):
        raise TypeError(f"{what} must be a mapping, not {type(m).__name__}")
    for k in m:
        if not isinstance(k, str):
            raise TypeError(f"{what} key {k!r}: keys must be str")
    try:
        return _dumps(dict(m))
    except (TypeError, ValueError, RecursionError, OverflowError):
        for k, v in m.items():
            try:
                _dumps(v)
            except (TypeError, ValueError, RecursionError, OverflowError) as e:
                raise type(e)(f"{what} field {k!r}: cannot be stored as JSON: {e}") from None
        raise


def _as_storable(name, value) -> np.ndarray:
    if not isinstance(name, str) or not name:
        raise TypeError(f"array name must be a non-empty str, not {name!r}")
    if isinstance(value, np.ndarray):
        a = value
    else:
        try:
            a = np.asarray(value)
        except (TypeError, ValueError, OverflowError) as e:
            raise ValueError(f"array {name!r}: cannot convert {type(value).__name__} "
                             f"to an array: {e}") from None
    dt = a.dtype
    if dt.kind not in _STORABLE_KINDS or dt.fields is not None or dt.subdtype is not None:
        if dt.kind == "O" and isinstance(value, int) and not isinstance(value, bool):
            raise ValueError(f"array {name!r}: integer {value} does not fit in int64/uint64")
        raise TypeError(f"array {name!r}: dtype {dt} cannot be stored "
                        f"(numeric and bool only; got {type(value).__name__})")
    if dt.byteorder == ">" or (dt.byteorder == "=" and _BIG_HOST):
        a = a.byteswap().view(dt.newbyteorder("<"))
    return a


# dtypes whose bytes are stored as they are (the fast path of encode_record)
_NATIVE_LE = frozenset(() if _BIG_HOST else (np.dtype(c).newbyteorder("<") for c in "?bBhHiIlLqQefdgFDG"))
_index_cache: dict[tuple, tuple[str, int]] = {}  # array signature -> (arrays JSON, data bytes)


def _arrays_json(sig: tuple) -> tuple[str, int]:
    hit = _index_cache.get(sig)
    if hit is None:
        entries, off = [], 0
        for name, dt, shape in sig:
            entries.append([name, dt.str, list(shape), off])
            off += dt.itemsize * math.prod(shape)
        hit = (_dumps(entries), off)
        if len(_index_cache) >= 256:
            _index_cache.clear()
        _index_cache[sig] = hit
    return hit


def encode_record(kind: str, arrays: Mapping[str, Any], meta: Mapping | None = None, *,
                  seq: int = 0, t_write: float | None = None) -> bytes:
    """The bytes of one record (format in the module docstring). Raises TypeError/ValueError
    naming the kind, array or meta field that cannot be stored."""
    kb = _KIND_CACHE.get(kind) if isinstance(kind, str) else None
    if kb is None:
        kb = _check_kind(kind)
    if not isinstance(arrays, Mapping):
        raise TypeError(f"arrays must be a mapping of name -> array, not {type(arrays).__name__}")
    sig, parts = [], []
    native = _NATIVE_LE
    for name, value in arrays.items():
        if type(value) is np.ndarray and value.dtype in native and type(name) is str and name:
            a = value
        else:
            a = _as_storable(name, value)
        sig.append((name, a.dtype, a.shape))
        parts.append(a.tobytes())  # C order
    arrays_json, nbytes = _arrays_json(tuple(sig))
    meta_json = _encode_json_mapping("meta", meta)
    t = time.time() if t_write is None else float(t_write)
    t_json = repr(t) if math.isfinite(t) else _dumps(t)
    index = ('{"n":%d,"t":%s,"meta":%s,"arrays":%s}'
             % (int(seq), t_json, meta_json, arrays_json)).encode("utf-8")
    payload = b"".join([_U32.pack(len(index)), index, *parts])
    head = _HEAD24.pack(RECORD_MAGIC, kb, len(payload), zlib.crc32(payload))
    return head + _U32.pack(zlib.crc32(head)) + payload


_HEAD24 = struct.Struct("<4s12sII")
_KIND_CACHE: dict[str, bytes] = {}


def _check_kind(kind) -> bytes:
    if not isinstance(kind, str):
        raise TypeError(f"record kind must be a str, not {type(kind).__name__}")
    kb = kind.encode("ascii", "replace")
    if not 1 <= len(kb) <= MAX_KIND or not all(0x21 <= c <= 0x7E for c in kb) or not kind.isascii():
        raise ValueError(f"record kind {kind!r}: 1 to {MAX_KIND} printable ASCII characters, no spaces")
    if len(_KIND_CACHE) < 256:
        _KIND_CACHE[kind] = kb
    return kb


def _encode_file_header(header: Mapping | None) -> bytes:
    blob = _encode_json_mapping("header", header).encode("utf-8")
    return FILE_HEADER.pack(FILE_MAGIC, VERSION, 0, len(blob), zlib.crc32(blob)) + blob


def _parse_file_header(buf, size: int, path: str) -> tuple[dict, int, int]:
    """(header dict, version, offset of the first record); FlightLogError naming ``path``."""
    if size == 0:
        raise FlightLogError(f"{path}: empty file, not a flight log")
    if size < FILE_HEADER.size or bytes(buf[:8]) != FILE_MAGIC:
        raise FlightLogError(f"{path}: not a circumnav flight log (no file magic {FILE_MAGIC!r})")
    magic, version, flags, n, crc = FILE_HEADER.unpack_from(buf, 0)
    if version != VERSION:
        raise FlightLogError(f"{path}: flight log version {version}, this reader knows version {VERSION}")
    if flags:
        raise FlightLogError(f"{path}: unknown flight log flags 0x{flags:04x}")
    end = FILE_HEADER.size + n
    if end > size:
        raise FlightLogError(f"{path}: flight log header truncated ({size} bytes, header needs {end})")
    blob = bytes(buf[FILE_HEADER.size:end])
    if zlib.crc32(blob) != crc:
        raise FlightLogError(f"{path}: flight log header corrupt (CRC mismatch)")
    try:
        header = json.loads(blob.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        raise FlightLogError(f"{path}: flight log header is not valid JSON: {e}") from None
    if not isinstance(header, dict):
        raise FlightLogError(f"{path}: flight log header is not a JSON object")
    return header, version, end
