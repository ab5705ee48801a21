"""Appending records to a flight log (:class:`FlightLogWriter`): one ``os.write`` per record,
an existing log's header validated and kept.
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
