"""The package's one way to make a UDP socket (:func:`udp_socket`): IPv4 datagram, created,
configured and bound as the neighbour link (:mod:`.link`), the sensor feed (:mod:`.feed`)
and the detection input (:mod:`.detection`) need it. Standard library only.
"""

from __future__ import annotations

import socket

__all__ = ["udp_socket"]


def udp_socket(bind: tuple[str, int] | None = None, *, proto: int = socket.IPPROTO_UDP,
               rcvbuf: int | None = None, multicast: tuple[str, int] | None = None,
               interface: str = "0.0.0.0", ttl: int = 1, blocking: bool | None = None) -> socket.socket:
    """A new ``AF_INET``/``SOCK_DGRAM`` socket of protocol ``proto``, set up in this order:

    - ``rcvbuf``: if given (non-zero), ``SO_RCVBUF`` in bytes, before binding;
    - ``multicast`` = (group, port): ``SO_REUSEADDR`` (and ``SO_REUSEPORT`` where the system
      has it), bound to ("0.0.0.0", port) (``bind`` is then not used), the group joined on
      ``interface`` (``IP_ADD_MEMBERSHIP``), ``IP_MULTICAST_TTL`` = ``ttl``,
      ``IP_MULTICAST_LOOP`` on and ``interface`` as the sending interface (``IP_MULTICAST_IF``);
      on one host (tests, SITL) ``interface`` = "127.0.0.1" joins and sends on lo, which needs no
      multicast route (the default "0.0.0.0" leaves both to the routing table);
    - otherwise bound to ``bind`` = (host, port) when given (port 0: an ephemeral port); None
      leaves it unbound (a sender);
    - ``blocking``: None leaves the socket blocking, else ``setblocking(blocking)``.

    If any step fails the socket is closed and the error raised."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, proto)
    try:
        if rcvbuf:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, int(rcvbuf))
        if multicast is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if hasattr(socket, "SO_REUSEPORT"):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            sock.bind(("0.0.0.0", int(multicast[1])))
            mreq = socket.inet_aton(multicast[0]) + socket.inet_aton(interface)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, int(ttl))
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton(interface))
        elif bind is not None:
            sock.bind((bind[0], int(bind[1])))
        if blocking is not None:
            sock.setblocking(blocking)
    except BaseException:
        sock.close()
        raise
    return sock
