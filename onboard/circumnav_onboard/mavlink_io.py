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


def drain_messages(conn, max_messages: int = 1000, stats: Counter | None = None) -> list:
    """Everything pending on a pymavlink connection, without blocking: a list of decoded
    messages (including BAD_DATA ones). Never raises; problems are counted in ``stats``.

    For UDP each datagram is parsed on its own (a truncated message at the end of a
    datagram is dropped, ``truncated``, instead of being glued to the next datagram), and
    reading goes on past datagrams that hold no message (pymavlink's recv_match would stop
    there). The sender of each datagram becomes a client of a ``udpin`` connection, as
    with pymavlink's own reader, so replies go to it. Other links use recv_match."""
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
    for _ in range(int(max_messages)):
        try:
            data, addr = conn.port.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            break
        except OSError:  # e.g. ICMP port unreachable reported on a later recv (Linux)
            stats["recv_error"] += 1
            continue
        if conn.udp_server:
            conn.clients.add(addr)
            conn.clients_last_alive[addr] = time.time()
        if not data:
            stats["empty"] += 1
            continue
        try:
            msgs = conn.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - the parser choked: count it, start afresh
            msgs = []
            stats["parse_error"] += 1
        if conn.mav.buf_len() > 0:
            stats["truncated"] += 1
        _reset_parser(conn.mav)
        out.extend(msgs)
        if len(out) >= max_messages:
            break
    return out
