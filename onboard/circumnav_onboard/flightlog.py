"""The onboard flight log: every input and output of every control step, exactly, append-only.

Standard library + numpy only; never imports ``circumnav_jax``.

The onboard runtime writes, each control step (dt = 0.1 s), one record per exported step
function (kinds such as ``"step_a"``, ``"step_b"``) holding the named arrays that went in and
came out, plus ``"init"``/``"event"`` records as it likes; ``circumnav replay LOG`` re-runs the
same step functions on the recorded inputs and compares with the recorded outputs bit for bit.
So the log must be exact (the bytes of every array are stored as they are: float64 NaN
payloads, -0.0 and subnormals survive), self-describing (names, dtypes and shapes travel with
every record), append-only and readable after a crash.

* :class:`FlightLogWriter` ``(path, header, *, fsync_every=0)``: ``write(kind, arrays, meta)``;
  ``close()``; a context manager. Opening an existing log appends to it.
* :func:`read_flight_log` ``(path) -> FlightLog`` (``header``, ``records``, ``skipped_bytes``,
  ``corrupt_records``, ``truncated``) and the streaming :func:`iter_records` ``(path, stats)``.
* :func:`encode_record` builds one record's bytes (what ``write`` hands to the OS).

File format (all integers little-endian, unsigned)
--------------------------------------------------

File header, written once when the file is created::

    offset  size  field
    0       8     file magic b"\\x89CNAVLG\\n" (89 43 4E 41 56 4C 47 0A)
    8       2     format version (u16) = 1
    10      2     flags (u16) = 0 (reserved; a reader refuses a file with any bit set)
    12      4     n: length of the header blob (u32)
    16      4     CRC-32 (zlib.crc32) of the header blob (u32)
    20      n     header blob: UTF-8 JSON object, the ``header`` dict given to the writer
                  (free-form metadata: artifact manifest hash, agent id, start time, ...)

then records back to back, from offset 20 + n to the end of the file. One record::

    offset  size  field
    0       4     record magic b"\\xd3CNR" (D3 43 4E 52)
    4       12    kind: 1 to 12 printable ASCII characters (0x21..0x7E), NUL-padded
    16      4     L: payload length (u32)
    20      4     CRC-32 of the payload (u32)
    24      4     CRC-32 of record bytes 0 .. 23 (u32): the header is checked before L is used
    28      L     payload

Payload::

    offset  size  field
    0       4     J: length of the index (u32)
    4       J     index: UTF-8 JSON object (below)
    4+J     L-4-J array data: every array's raw bytes, little-endian, C order, back to back
                  in index order (offset 0 is the first byte after the index)

Index (compact JSON, Python's dialect: NaN/Infinity allowed in ``meta``)::

    {"n": 17,                     record number within this writer session (0, 1, ...)
     "t": 1718000000.123,         time.time() at write (the writer's wall clock)
     "meta": {"k": 42, ...},      the caller's metadata (step k, wall time, ...), JSON
     "arrays": [[name, dtype, shape, offset], ...]}
                                  dtype: numpy ``dtype.str`` ("<f8", "<f4", "<i4", "<i8",
                                  "|b1", "|u1", ...), shape: list of ints (0-d: []),
                                  offset: byte offset into the array data

Stored arrays: any fixed-size numeric or bool dtype (kinds b, i, u, f, c: float64, float32,
int32, int64, bool, uint8, ...); big-endian input is byte-swapped to little-endian (values
unchanged); Python scalars become 0-d arrays (float -> float64, int -> int64, bool -> bool).
Strings, objects, structured and datetime arrays are refused (TypeError naming the field).
Meta, header: JSON; numpy scalars and arrays in them become Python numbers and lists (exact
for float64; use ``arrays`` for anything that must keep its dtype).

Writing (:class:`FlightLogWriter`): the file is opened ``O_APPEND``; each record is built in
memory and handed to the OS in a single ``os.write`` (a short write, only possible on a full
disk or a signal, is completed by further writes), so a crash of the process leaves at most
one torn record, at the end; ``fsync_every = n > 0`` also ``fsync``s every n records (power
loss; ``close`` always fsyncs). The header of an existing file is never rewritten: opening
it appends after whatever is there (its header is validated first, a file that is not a flight
log is refused with a ValueError naming it); the ``header`` given then is not stored, so write
per-session metadata as a record (e.g. kind ``"init"``). One writer per file.

Reading (:func:`iter_records`, :func:`read_flight_log`): a missing file raises
FileNotFoundError, an empty file, a wrong magic, an unknown version/flags or a damaged file
header raise :class:`FlightLogError` (a ValueError) naming the path. After a valid file
header reading never raises: a record is accepted only when its magic, header CRC, payload
CRC and index all check out; at anything else the reader resynchronises on the next record
magic (and validates again), and the bytes it passed over are counted in ``skipped_bytes``.
A damaged run followed by a valid record counts as one ``corrupt_records``; an incomplete
record at the very end (fewer bytes left than its header declares, or a prefix of a record
header: what a crash mid-write leaves) sets ``truncated`` and is not counted as corrupt; a
complete but damaged final record is corrupt. A crash followed by a reopen leaves the torn
record in the middle: it is then one corrupt record, and everything after it is read.
"""

from __future__ import annotations

import json
import math
import mmap
import os
import struct
import sys
import time
import zlib
from dataclasses import dataclass, field
from typing import Any, Iterator, Mapping

import numpy as np

__all__ = ["FILE_MAGIC", "RECORD_MAGIC", "VERSION", "FILE_HEADER", "RECORD_HEADER", "MAX_KIND",
           "FlightLogError", "FlightLogWriter", "Record", "ReadStats", "FlightLog",
           "encode_record", "iter_records", "read_flight_log"]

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


# -- writing -------------------------------------------------------------------------------

def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


class FlightLogWriter:
    """Appends records to a flight log (created with ``header`` if it does not exist or is
    empty; otherwise its header is validated and kept, see the module docstring).

    Args:
      path: the log file.
      header: free-form JSON metadata (str keys) for the file header of a new log.
      fsync_every: n > 0: fsync after every n records (0: only at close).

    Attributes: ``path``, ``header`` (the file's header), ``appended`` (True when the file
    existed), ``records_written``, ``bytes_written`` (this session).
    """

    def __init__(self, path, header: Mapping | None, *, fsync_every: int = 0):
        self.path = os.fspath(path)
        self.fsync_every = int(fsync_every)
        if self.fsync_every < 0:
            raise ValueError(f"fsync_every must be >= 0, not {fsync_every}")
        blob = _encode_file_header(header)  # validate before touching the file
        self.records_written = 0
        self.bytes_written = 0
        self._fd = -1
        flags = os.O_RDWR | os.O_APPEND | os.O_CREAT | getattr(os, "O_CLOEXEC", 0)
        fd = os.open(self.path, flags, 0o644)
        try:
            size = os.fstat(fd).st_size
            if size == 0:
                _write_all(fd, blob)
                self.header = json.loads(blob[FILE_HEADER.size:].decode("utf-8"))
                self.appended = False
            else:
                head = os.pread(fd, FILE_HEADER.size, 0)
                need = FILE_HEADER.size
                if len(head) == FILE_HEADER.size and head[:8] == FILE_MAGIC:
                    need += FILE_HEADER.unpack(head)[3]
                buf = os.pread(fd, min(need, size), 0)
                self.header, _, _ = _parse_file_header(buf, len(buf), self.path)
                self.appended = True
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd

    @property
    def closed(self) -> bool:
        return self._fd < 0

    def write(self, kind: str, arrays: Mapping[str, Any], meta: Mapping | None = None) -> int:
        """Append one record (one os.write); returns its size in bytes. TypeError/ValueError
        (naming the field) for a value that cannot be stored, and nothing is written then;
        OSError from the OS (e.g. a full disk) propagates."""
        if self._fd < 0:
            raise ValueError(f"{self.path}: flight log writer is closed")
        rec = encode_record(kind, arrays, meta, seq=self.records_written)
        _write_all(self._fd, rec)
        self.records_written += 1
        self.bytes_written += len(rec)
        if self.fsync_every and self.records_written % self.fsync_every == 0:
            os.fsync(self._fd)
        return len(rec)

    def sync(self) -> None:
        """fsync now."""
        if self._fd >= 0:
            os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass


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
