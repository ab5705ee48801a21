"""The incremental, resynchronising LinkTrack stream parser (:class:`LinkTrackParser`) and
what it counts (:class:`ParserStats`): bytes in, complete valid frames out, never raising.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .linktrack_frames import (_SPECS, HEADER, Frame, NodeFrame3, _content_problem, _decode_checked,  # noqa: F401
                               _length_problem, _spec_for, encode_frame)  # NodeFrame3, encode_frame: the doctest

__all__ = ["ParserStats", "LinkTrackParser"]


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
