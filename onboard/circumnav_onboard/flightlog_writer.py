"""Appending records to a flight log (:class:`FlightLogWriter`): one ``os.write`` per record,
an existing log's header validated and kept.

A full disk (or any other OS error while writing) either raises (``on_error="raise"``, the
default) or, with ``on_error="flag"`` (what the runtime uses: a full disk must not stop the
flight), is flagged: ``write_errors`` counts the failed attempts, ``first_error`` keeps the
first one's text, ``records_skipped`` the records lost, ``incomplete`` is set and ``write``
returns 0 without raising. While failing, every ``retry_every``-th record is tried again (the
others are skipped without a system call); when a retry goes through, a ``log_gap`` record
(meta: ``records_skipped``, ``write_errors``, ``first_error``) is written first, so the log
itself says what it lacks. A write cut short by the error leaves a torn record in the file,
which the reader skips as one corrupt record. Record numbers (the index's ``n``) count every
record handed to the writer, written or not, so a gap is visible there too.
"""

from __future__ import annotations

import json
import os
from typing import Any, Mapping

from .flightlog_format import FILE_HEADER, FILE_MAGIC, _encode_file_header, _parse_file_header, encode_record

__all__ = ["FlightLogWriter"]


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
      on_error: "raise" (an OSError while writing, syncing or closing propagates) or "flag"
        (counted and kept, see the module docstring; opening a log still raises).
      retry_every: with "flag", while failing, try every n-th record again (n >= 1).

    Attributes: ``path``, ``header`` (the file's header), ``appended`` (True when the file
    existed), ``records_written``, ``bytes_written`` (this session); with "flag":
    ``write_errors``, ``first_error``, ``records_skipped``, ``incomplete``, ``failing``.
    """

    def __init__(self, path, header: Mapping | None, *, fsync_every: int = 0, on_error: str = "raise",
                 retry_every: int = 100):
        self.path = os.fspath(path)
        self.fsync_every = int(fsync_every)
        if self.fsync_every < 0:
            raise ValueError(f"fsync_every must be >= 0, not {fsync_every}")
        if on_error not in ("raise", "flag"):
            raise ValueError(f"on_error must be 'raise' or 'flag', not {on_error!r}")
        if int(retry_every) < 1:
            raise ValueError(f"retry_every must be >= 1, not {retry_every}")
        self.on_error = on_error
        self.retry_every = int(retry_every)
        blob = _encode_file_header(header)  # validate before touching the file
        self.records_written = 0
        self.bytes_written = 0
        self.write_errors = 0
        self.first_error: str | None = None
        self.records_skipped = 0
        self.incomplete = False  # a record was lost (skipped or torn) in this session
        self.failing = False  # the last attempt failed: records are skipped until a retry goes through
        self._skipped_since_try = 0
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
        an OSError from the OS (e.g. a full disk) propagates, or with ``on_error="flag"`` is
        counted and 0 returned (the record is lost; see the module docstring)."""
        if self._fd < 0:
            raise ValueError(f"{self.path}: flight log writer is closed")
        seq = self.records_written + self.records_skipped
        rec = encode_record(kind, arrays, meta, seq=seq)  # a value that cannot be stored raises here
        if self.failing:
            self._skipped_since_try += 1
            if self._skipped_since_try < self.retry_every:
                self.records_skipped += 1
                return 0
            gap = encode_record("log_gap", {}, {"records_skipped": self.records_skipped,
                                                "write_errors": self.write_errors,
                                                "first_error": self.first_error}, seq=seq)
            if not self._try_write(gap):
                self.records_skipped += 1
                return 0
            self.failing = False
            rec = encode_record(kind, arrays, meta, seq=seq + 1)
        if not self._try_write(rec):
            self.records_skipped += 1
            return 0
        if self.fsync_every and self.records_written % self.fsync_every == 0:
            self._try(os.fsync, self._fd)
        return len(rec)

    def _try_write(self, rec: bytes) -> bool:
        """Write one record; False (flagged) on an OSError in "flag" mode."""
        if not self._try(_write_all, self._fd, rec):
            self.incomplete = self.failing = True
            self._skipped_since_try = 0
            return False
        self.records_written += 1
        self.bytes_written += len(rec)
        return True

    def _try(self, fn, *args) -> bool:
        if self.on_error == "raise":
            fn(*args)
            return True
        try:
            fn(*args)
            return True
        except OSError as e:
            self.write_errors += 1
            if self.first_error is None:
                self.first_error = f"{type(e).__name__}: {e}"
            return False

    def sync(self) -> None:
        """fsync now."""
        if self._fd >= 0:
            self._try(os.fsync, self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            try:
                self._try(os.fsync, fd)
            finally:
                self._try(os.close, fd)

    def health(self) -> dict:
        """The writer's counters (JSON): records and bytes written, errors, records lost."""
        return {"records_written": self.records_written, "bytes_written": self.bytes_written,
                "write_errors": self.write_errors, "first_error": self.first_error,
                "records_skipped": self.records_skipped, "incomplete": self.incomplete, "failing": self.failing}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
