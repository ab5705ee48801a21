"""pymavlink set up for MAVLink 2, and reading a connection without blocking.

The package's one import of pymavlink: ``MAVLINK20=1`` is set first (MAVLink 2 framing),
then ``mavutil`` and the common dialect ``mavlink`` (v2.0) are imported. Also
:func:`drain_messages` (everything pending on a connection, one UDP datagram at a time).
Imported (through :mod:`.px4`) only when a vehicle is flown.
"""

from __future__ import annotations

import os
import time
from collections import Counter

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 framing

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

__all__ = ["mavutil", "mavlink", "drain_messages"]


def _reset_parser(mav) -> None:
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink.HEADER_LEN_V1 + 2
    mav.have_prefix_error = False


MAX_FRAME = 280  # the longest MAVLink 2 frame: 10 header + 255 payload + 2 CRC + 13 signature bytes
MAX_BAD_MARKERS = 64  # per datagram: plausible start markers whose frame failed (each costs a CRC)
MAX_MARKERS = 1024  # per datagram: start markers looked at (the rest of the datagram is dropped)
_V2, _V1 = mavlink.PROTOCOL_MARKER_V2, mavlink.PROTOCOL_MARKER_V1
_MARKERS = (_V2, _V1)
_TYPES = mavlink.mavlink_map


def _next_marker(buf: bytes, pos: int) -> int:
    a, b = buf.find(b"\xfd", pos), buf.find(b"\xfe", pos)
    return b if a < 0 else a if b < 0 else min(a, b)


def _plausible(buf: bytes, i: int) -> bool:
    """A frame could start at i: a known message id, a payload no longer than its type's and
    (MAVLink 2) no incompatibility flag but signing. Too short to tell: True (the parser then
    finds it cut off)."""
    n = len(buf) - i
    if buf[i] == _V2:
        if n < 10:
            return True
        if buf[i + 2] & ~mavlink.MAVLINK_IFLAG_SIGNED:
            return False
        t = _TYPES.get(buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16)
    else:
        if n < 6:
            return True
        t = _TYPES.get(buf[i + 5])
    return t is not None and buf[i + 1] <= t.unpacker.size


def _frame(mav, buf: bytes, i: int, stats: Counter):
    """(message, end) of the frame at marker i; (None, None) if it runs past the datagram's
    end, (None, i) if it fails (bad CRC, bad header, an id the dialect lacks)."""
    chunk = buf[i:i + MAX_FRAME]
    _reset_parser(mav)
    try:
        m = mav.parse_char(chunk)
    except Exception:  # noqa: BLE001 - the parser choked: count it, go on after the marker
        stats["parse_error"] += 1
        return None, i
    if m is None:
        return None, None
    kind = m.get_type()
    if kind == "BAD_DATA" or kind.startswith("UNKNOWN_"):
        if kind != "BAD_DATA":
            stats["unknown_dropped"] += 1  # no CRC to check it by: not taken as a frame
        return None, i
    return m, i + len(chunk) - mav.buf_len()


def _parse_datagram(mav, data: bytes, stats: Counter) -> list:
    """The messages of one datagram, parsed on its own, one frame at a time from each start
    marker (0xFD, 0xFE). pymavlink drops the whole length a marker claims when its frame
    fails (bad CRC, unknown id, cut off at the end), so a stray marker in garbage would
    swallow the good messages behind it; here the search goes on from the byte after a
    failed marker (``resync``). A marker that cannot start a frame (:func:`_plausible`) is
    passed over at once; at most MAX_BAD_MARKERS failed frames and MAX_MARKERS markers are
    looked at in a datagram, the rest is dropped (``resync_limit``). A message of an id the
    dialect lacks has no CRC to check it by, so it is not taken (``unknown_dropped``; nothing
    here uses one): random bytes after a stray 0xFD would pass as one. The bytes between good
    frames come back as one BAD_DATA ("Bad prefix") per run, as from pymavlink; a frame cut
    off at the end counts ``truncated`` (once a datagram)."""
    out: list = []
    buf = bytes(data)
    pos = good_end = tries = looked = 0
    cut = False
    while True:
        i = _next_marker(buf, pos)
        if i < 0:
            break
        looked += 1
        if looked > MAX_MARKERS or tries >= MAX_BAD_MARKERS:
            stats["resync_limit"] += 1
            break
        pos = i + 1
        if not _plausible(buf, i):
            continue
        m, end = _frame(mav, buf, i, stats)
        if m is None:
            tries += 1
            stats["resync"] += 1
            if end is None and not cut:
                stats["truncated"] += 1  # a frame running past the end of the datagram
                cut = True
            continue
        if i > good_end:
            out.append(mavlink.MAVLink_bad_data(bytearray(buf[good_end:i]), "Bad prefix"))
        out.append(m)
        pos = good_end = end
    if good_end < len(buf):
        out.append(mavlink.MAVLink_bad_data(bytearray(buf[good_end:]), "Bad prefix"))
    _reset_parser(mav)
    return out


def drain_messages(conn, max_messages: int = 1000, stats: Counter | None = None, on_datagram=None) -> list:
    """Everything pending on a pymavlink connection, without blocking: a list of decoded
    messages (including BAD_DATA ones). Never raises; problems are counted in ``stats``.

    For UDP each datagram is parsed on its own (:func:`_parse_datagram`: a truncated message
    at the end of a datagram is dropped, ``truncated``, instead of being glued to the next
    datagram; good messages after a damaged one are still found, ``resync``), and reading
    goes on past datagrams that hold no message (pymavlink's recv_match would stop there).
    The sender of each datagram becomes a client of a ``udpin`` connection, as with
    pymavlink's own reader, so replies go to it. With ``on_datagram`` (UDP), each datagram's
    messages go to ``on_datagram(msgs) -> bool`` instead of the returned list, and only a
    sender with a datagram it answers True for becomes a client (else ``client_refused``):
    garbage or wrong messages from a stray port get no replies and cannot multiply every
    reply by the number of ports they come from. Other links use recv_match."""
    stats = Counter() if stats is None else stats
    out: list = []
    if not isinstance(conn, mavutil.mavudp):
        for _ in range(int(max_messages)):
            try:
                m = conn.recv_match(blocking=False)
            except Exception:  # noqa: BLE001
                stats["recv_error"] += 1
                break
            if m is None:
                break
            out.append(m)
        return out
    n = 0
    for _ in range(int(max_messages)):
        try:
            data, addr = conn.port.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            break
        except OSError:  # e.g. ICMP port unreachable reported on a later recv (Linux)
            stats["recv_error"] += 1
            continue
        if not data:
            stats["empty"] += 1
        msgs = _parse_datagram(conn.mav, data, stats) if data else []
        n += len(msgs)
        keep = True
        if on_datagram is None:
            out.extend(msgs)
        else:
            keep = bool(on_datagram(msgs))
        if conn.udp_server:
            if keep or addr in conn.clients:
                conn.clients.add(addr)
                conn.clients_last_alive[addr] = time.time()
            else:
                stats["client_refused"] += 1
        if n >= max_messages:
            break
    return out
