"""Reading a flight log (:func:`read_flight_log`, the streaming :func:`iter_records`): record
validation and resynchronisation after damage, counted in :class:`ReadStats`, the whole log
as a :class:`FlightLog`.
"""

from __future__ import annotations

import json
import math
import mmap
import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np

from .flightlog_format import (_BIG_HOST, _STORABLE_KINDS, _U32, RECORD_HEADER, RECORD_MAGIC, VERSION, Record,
                               _parse_file_header)

__all__ = ["ReadStats", "FlightLog", "iter_records", "read_flight_log"]


@dataclass
class ReadStats:
    """Filled in by :func:`iter_records` as it goes (final once the iterator is exhausted)."""

    header: dict[str, Any] = field(default_factory=dict)
    version: int = 0
    records: int = 0
    skipped_bytes: int = 0
    corrupt_records: int = 0
    truncated: bool = False
    file_size: int = 0


@dataclass
class FlightLog:
    """A whole log read by :func:`read_flight_log`."""

    path: str
    header: dict[str, Any]
    records: list[Record]
    skipped_bytes: int = 0
    corrupt_records: int = 0
    truncated: bool = False
    version: int = VERSION

    def of_kind(self, kind: str) -> list[Record]:
        """The records of one kind, in file order."""
        return [r for r in self.records if r.kind == kind]


# -- reading -------------------------------------------------------------------------------

_OK, _BAD, _INCOMPLETE = 0, 1, 2


_dtype_cache: dict[str, np.dtype | None] = {}


def _stored_dtype(s) -> np.dtype | None:
    """The dtype named by an index entry, None if it is not one a writer stores."""
    dt = _dtype_cache.get(s) if isinstance(s, str) else None
    if dt is None:
        try:
            dt = np.dtype(s)
        except (TypeError, ValueError):
            return None
        if (dt.kind not in _STORABLE_KINDS or dt.fields is not None or dt.subdtype is not None
                or dt.byteorder == ">" or (dt.byteorder == "=" and _BIG_HOST)):
            return None
        if len(_dtype_cache) < 256:
            _dtype_cache[s] = dt
    return dt


_layout_cache: dict[bytes, tuple | None] = {}
_ARRAYS_KEY = b',"arrays":'


def _layout(entries) -> tuple | None:
    """Validated ((name, dtype, shape, offset, count), ...) of an index's "arrays" list."""
    out, names = [], set()
    for name, dts, shape, off in entries:
        dt = _stored_dtype(dts)
        if dt is None or not isinstance(name, str) or name in names or not isinstance(shape, list):
            return None
        shape = tuple(int(s) for s in shape)
        off = int(off)
        if off < 0 or (shape and min(shape) < 0):
            return None
        names.add(name)
        out.append((name, dt, shape, off, math.prod(shape)))
    return tuple(out)


def _decode_payload(kind: str, payload: bytes, offset: int) -> Record | None:
    """The record of a CRC-checked payload; None if its index is inconsistent (a foreign or
    buggy writer). The arrays share one writable buffer, a copy of the payload's data."""
    try:
        (j,) = _U32.unpack_from(payload, 0)
        if 4 + j > len(payload):
            return None
        index = payload[4:4 + j]
        # fast path: this writer puts "arrays" last; its layout is parsed once per signature
        cut = index.rfind(_ARRAYS_KEY)
        layout = None
        if cut > 0 and index.endswith(b"}"):
            key = index[cut + len(_ARRAYS_KEY):-1]
            layout = _layout_cache.get(key)
            if layout is None:
                layout = _layout(json.loads(key.decode("utf-8")))
                if layout is not None:
                    if len(_layout_cache) >= 256:
                        _layout_cache.clear()
                    _layout_cache[key] = layout
            if layout is not None:
                top = json.loads((index[:cut] + b"}").decode("utf-8"))
        if layout is None:  # any other key order
            top = json.loads(index.decode("utf-8"))
            layout = _layout(top["arrays"])
            if layout is None:
                return None
        meta = top.get("meta", {})
        if not isinstance(meta, dict):
            return None
        data = bytearray(payload[4 + j:])
        data_len = len(data)
        arrays = {}
        for name, dt, shape, off, count in layout:
            if off + count * dt.itemsize > data_len:
                return None
            arrays[name] = np.frombuffer(data, dtype=dt, count=count, offset=off).reshape(shape)
        return Record(kind, arrays, meta, int(top.get("n", -1)), float(top.get("t", math.nan)), offset)
    except (ValueError, TypeError, KeyError, struct.error, UnicodeDecodeError, OverflowError,
            AttributeError, RecursionError):
        return None


def _parse_at(mm, pos: int, size: int) -> tuple[int, Record | None, int]:
    """(status, record, next position) for a record candidate at ``pos``."""
    left = size - pos
    if left < RECORD_HEADER.size:
        n = min(left, len(RECORD_MAGIC))
        return (_INCOMPLETE if mm[pos:pos + n] == RECORD_MAGIC[:n] else _BAD), None, 0
    magic, kb, length, pcrc, hcrc = RECORD_HEADER.unpack_from(mm, pos)
    if magic != RECORD_MAGIC or zlib.crc32(mm[pos:pos + 24]) != hcrc:
        return _BAD, None, 0
    kb = kb.rstrip(b"\0")
    if not kb or not all(0x21 <= c <= 0x7E for c in kb):
        return _BAD, None, 0
    start = pos + RECORD_HEADER.size
    if start + length > size:
        return _INCOMPLETE, None, 0
    payload = mm[start:start + length]
    if zlib.crc32(payload) != pcrc:
        return _BAD, None, 0
    rec = _decode_payload(kb.decode("ascii"), payload, pos)
    if rec is None:
        return _BAD, None, 0
    return _OK, rec, start + length


def _records(mm, pos: int, size: int, stats: ReadStats) -> Iterator[Record]:
    bad_start = None  # start of the current damaged run
    last_fail, last_status = -1, _BAD
    while pos < size:
        status, rec, nxt = _parse_at(mm, pos, size)
        if status == _OK:
            if bad_start is not None:
                stats.corrupt_records += 1
                stats.skipped_bytes += pos - bad_start
                bad_start = None
            stats.records += 1
            yield rec
            pos = nxt
            continue
        if bad_start is None:
            bad_start = pos
        last_fail, last_status = pos, status
        nxt = mm.find(RECORD_MAGIC, pos + 1)
        if nxt < 0:
            break
        pos = nxt
    if bad_start is not None:  # the file ends in a damaged run
        stats.skipped_bytes += size - bad_start
        if last_status == _INCOMPLETE:
            stats.truncated = True
            if last_fail > bad_start:
                stats.corrupt_records += 1
        else:
            stats.corrupt_records += 1


def iter_records(path, stats: ReadStats | None = None) -> Iterator[Record]:
    """Stream the records of a flight log in file order. ``stats`` (a :class:`ReadStats`),
    when given, gets the header at once and the counters as reading goes. Raises (at the first
    ``next``) FileNotFoundError or :class:`FlightLogError` naming the path for a missing file
    or one that is not a flight log; never raises on the records after a valid header."""
    path = os.fspath(path)
    stats = ReadStats() if stats is None else stats
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        stats.file_size = size
        if size == 0:
            _parse_file_header(b"", 0, path)
        with mmap.mmap(f.fileno(), size, access=mmap.ACCESS_READ) as mm:
            header, version, pos = _parse_file_header(mm, size, path)
            stats.header, stats.version = header, version
            yield from _records(mm, pos, size, stats)


def read_flight_log(path) -> FlightLog:
    """The whole log (header, every valid record, what was skipped); see :func:`iter_records`."""
    stats = ReadStats()
    records = list(iter_records(path, stats))
    return FlightLog(os.fspath(path), stats.header, records, stats.skipped_bytes,
                     stats.corrupt_records, stats.truncated, stats.version)
