"""The onboard flight log: every input and output of every control step, exactly, append-only.

Standard library + numpy only; never imports ``circumnav_jax``.

The onboard runtime writes, each control step (dt = 0.1 s), one record per exported step
function (kinds such as ``"predict"``, ``"update"``) holding the named arrays that went in and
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

The code lives in :mod:`.flightlog_format` (constants, :class:`Record`, encoding),
:mod:`.flightlog_writer` and :mod:`.flightlog_reader`; everything is re-exported here.
"""

from __future__ import annotations

# what this module imported before the split, still importable from here (the writer's
# ``os.write``/``os.fsync`` are the ones of this ``os``: tests patch ``F.os``)
import json  # noqa: F401
import math  # noqa: F401
import mmap  # noqa: F401
import os  # noqa: F401
import struct  # noqa: F401
import sys  # noqa: F401
import time  # noqa: F401
import zlib  # noqa: F401
from dataclasses import dataclass, field  # noqa: F401
from typing import Any, Iterator, Mapping  # noqa: F401

import numpy as np  # noqa: F401

from .flightlog_format import (_BIG_HOST, _HEAD24, _KIND_CACHE, _NATIVE_LE, _STORABLE_KINDS, _U32,  # noqa: F401
                               FILE_HEADER, FILE_MAGIC, MAX_KIND, RECORD_HEADER, RECORD_MAGIC, VERSION,
                               FlightLogError, Record, _arrays_json, _as_storable, _check_kind, _dumps,
                               _encode_file_header, _encode_json_mapping, _index_cache, _json_default,
                               _parse_file_header, encode_record)
from .flightlog_reader import (_ARRAYS_KEY, _BAD, _INCOMPLETE, _OK, FlightLog, ReadStats,  # noqa: F401
                               _decode_payload, _dtype_cache, _layout, _layout_cache, _parse_at, _records,
                               _stored_dtype, iter_records, read_flight_log)
from .flightlog_writer import FlightLogWriter, _write_all  # noqa: F401

__all__ = ["FILE_MAGIC", "RECORD_MAGIC", "VERSION", "FILE_HEADER", "RECORD_HEADER", "MAX_KIND",
           "FlightLogError", "FlightLogWriter", "Record", "ReadStats", "FlightLog",
           "encode_record", "iter_records", "read_flight_log"]
