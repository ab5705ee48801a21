"""Tests of the onboard neighbour link (onboard/circumnav_onboard/link.py)."""

import os
import socket
import subprocess
import sys
import time

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import HealthCheck, given, settings, strategies as st  # noqa: E402

from circumnav_onboard import link as L  # noqa: E402

KEY = b"test-key-0123456789abcdef"
M = 3


def make_fields(rng, schema):
    f = {name: rng.normal(size=shape) for name, shape in schema.fields}
    f["q_visible"] = np.float64(1.0)
    f["rel_ids"] = np.array([2.0, 3.0, -1.0])
    return f


@pytest.fixture
def schema():
    return L.default_schema(M)


class FakeClock:
    def __init__(self, t=1000.0):
        self.t = t

    def __call__(self):
        return self.t


def fake_link(schema, own_id=1, key=KEY, clock=None, **kw):
    """A link with a real (unused) socket; packets are fed with handle_packet."""
    return L.NeighbourLink(own_id, schema, bind=("127.0.0.1", 0), key=key,
                           clock=clock or FakeClock(), **kw)


# -- encoding -------------------------------------------------------------------------------

def test_header_layout():
    assert L.HEADER.size == 28


@pytest.mark.parametrize("key", [None, KEY])
def test_round_trip_exact(schema, key):
    rng = np.random.default_rng(0)
    f = make_fields(rng, schema)
    f["theta_i"] = np.float64(-0.0)
    f["u_i"] = np.array([5e-324, 1.7976931348623157e308])
    pkt = L.encode(schema, 7, 123456, 1700000000.123456789, f, key=key)
    assert len(pkt) == schema.packet_size(key is not None)
    msg, reason = L.decode(pkt, schema, key=key)
    assert reason is None
    assert (msg.sender, msg.seq, msg.timestamp) == (7, 123456, 1700000000.123456789)
    assert list(msg.fields) == [n for n, _ in schema.fields]
    for name, shape in schema.fields:
        assert msg.fields[name].shape == shape
        assert msg.fields[name].tobytes() == np.asarray(f[name], np.float64).tobytes()


def test_encode_rejects_bad_input(schema):
    f = make_fields(np.random.default_rng(1), schema)
    with pytest.raises(ValueError):
        L.encode(schema, 1, 0, 0.0, {**f, "q_i0": np.array([np.nan, 0.0])})
    with pytest.raises(ValueError):
        L.encode(schema, 1, 0, 0.0, {**f, "u_i": np.zeros(3)})
    with pytest.raises(ValueError):
        L.encode(schema, 1, 0, 0.0, {k: v for k, v in f.items() if k != "u_i"})
    with pytest.raises(ValueError):
        L.encode(schema, 1, 0, 0.0, {**f, "extra": 1.0})
    with pytest.raises(ValueError):
        L.encode(schema, 70000, 0, 0.0, f)


def test_hmac_required_and_tamper_rejected(schema):
    f = make_fields(np.random.default_rng(2), schema)
    signed = L.encode(schema, 2, 5, 10.0, f, key=KEY)
    unsigned = L.encode(schema, 2, 5, 10.0, f)
    assert L.decode(unsigned, schema, key=KEY) == (None, "auth_mode")  # key configured: tag required
    # a forged tag on an unsigned body with the flag set
    forged = bytearray(unsigned)
    forged[5] |= L.FLAG_HMAC
    assert L.decode(bytes(forged) + bytes(32), schema, key=KEY) == (None, "hmac")
    # any single flipped byte in the header, payload or tag is rejected
    rng = np.random.default_rng(3)
    for pos in sorted({8, 12, 20, 28, len(signed) - 33, len(signed) - 1, *rng.integers(0, len(signed), 20)}):
        bad = bytearray(signed)
        bad[pos] ^= 0x01
        msg, reason = L.decode(bytes(bad), schema, key=KEY)
        assert msg is None and reason is not None, pos
    tampered = bytearray(signed)
    tampered[40] ^= 0x80  # a payload byte
    assert L.decode(bytes(tampered), schema, key=KEY) == (None, "hmac")
    assert L.decode(signed, schema, key=KEY)[1] is None
    # a receiver without a key does not accept tagged packets unchecked
    assert L.decode(signed, schema) == (None, "auth_mode")


def test_wrong_key_rejected(schema):
    f = make_fields(np.random.default_rng(4), schema)
    pkt = L.encode(schema, 2, 5, 10.0, f, key=KEY)
    assert L.decode(pkt, schema, key=b"another key") == (None, "hmac")
    assert L.decode(pkt, schema, key=KEY.decode())[1] is None  # str and bytes keys agree


def test_schema_mismatch_rejected(schema):
    f = make_fields(np.random.default_rng(5), schema)
    pkt = L.encode(schema, 2, 5, 10.0, f, key=KEY)
    other = L.default_schema(M + 1)
    assert L.decode(pkt, other, key=KEY) == (None, "schema")
    # same sizes, different names or order: still a different hash
    a = L.Schema([("a", (2,)), ("b", ())])
    b = L.Schema([("b", ()), ("a", (2,))])
    c = L.Schema([("a", (1, 2)), ("b", ())])
    assert len({a.hash, b.hash, c.hash}) == 3
    pa = L.encode(a, 1, 0, 0.0, {"a": [1.0, 2.0], "b": 3.0})
    assert L.decode(pa, b) == (None, "schema")
    assert L.decode(pa, c) == (None, "schema")
    assert L.decode(pa, L.Schema([("a", (2,)), ("b", ())]))[1] is None


def test_malformed_reasons(schema):
    f = make_fields(np.random.default_rng(6), schema)
    pkt = L.encode(schema, 2, 5, 10.0, f, key=KEY)
    assert L.decode(pkt[:10], schema, key=KEY) == (None, "short")
    assert L.decode(b"XXXX" + pkt[4:], schema, key=KEY) == (None, "magic")
    assert L.decode(pkt[:4] + bytes([2]) + pkt[5:], schema, key=KEY) == (None, "version")
    assert L.decode(pkt[:-1], schema, key=KEY) == (None, "length")
    assert L.decode(pkt + b"\0", schema, key=KEY) == (None, "length")
    # a NaN in the payload (e.g. an unpatched sender) with a valid tag
    body = bytearray(L.encode(schema, 2, 5, 10.0, f))
    body[28:36] = np.float64(np.nan).tobytes()
    assert L.decode(bytes(body), schema) == (None, "non_finite")
    body[5] |= L.FLAG_HMAC
    import hashlib
    import hmac
    signed = bytes(body) + hmac.new(KEY, bytes(body), hashlib.sha256).digest()
    assert L.decode(signed, schema, key=KEY) == (None, "non_finite")


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=2000), cut=st.integers(min_value=0, max_value=2000),
       use_key=st.booleans())
def test_random_and_truncated_bytes_never_raise(data, cut, use_key):
    schema = L.default_schema(M)
    key = KEY if use_key else None
    msg, reason = L.decode(data, schema, key=key)
    assert (msg is None) == (reason is not None)
    assert reason is None or reason in L.DROP_REASONS
    f = make_fields(np.random.default_rng(cut), schema)
    pkt = L.encode(schema, 2, 5, 10.0, f, key=key)
    truncated = pkt[:cut % len(pkt)]
    assert L.decode(truncated, schema, key=key)[0] is None
    # random bytes after a valid header
    mixed = pkt[:28] + data
    msg, reason = L.decode(mixed, schema, key=key)
    assert reason is None or reason in L.DROP_REASONS
    # and through a link: counted, never raised
    with fake_link(schema, key=key) as link:
        link.handle_packet(data)
        assert link.handle_packet(truncated) is None
        assert sum(link.dropped_counts.values()) + link.accepted == 2


# -- receiver-side rules --------------------------------------------------------------------

def test_duplicate_out_of_order_late(schema):
    clock = FakeClock(100.0)
    f = make_fields(np.random.default_rng(7), schema)
    with fake_link(schema, clock=clock, max_age_s=0.3) as link:
        enc = lambda seq, ts, sender=2: L.encode(schema, sender, seq, ts, f, key=KEY)  # noqa: E731
        assert link.handle_packet(enc(10, 100.0)).seq == 10
        assert link.handle_packet(enc(10, 100.0)) is None  # duplicate
        clock.t = 100.1
        assert link.handle_packet(enc(12, 100.1)).seq == 12
        assert link.handle_packet(enc(11, 100.05)) is None  # out of order: newest kept
        assert link.latest(2).seq == 12
        clock.t = 100.2
        assert link.handle_packet(enc(13, 99.8)) is None  # 0.4 s old: late
        assert link.handle_packet(enc(14, 100.6)) is None  # 0.4 s ahead: future
        assert link.handle_packet(enc(15, 100.0)).seq == 15  # 0.2 s old: fine
        assert link.handle_packet(enc(3, 100.2, sender=1)) is None  # our own id
        assert link.handle_packet(enc(0, 100.2, sender=3)).seq == 0  # per-sender tables
        assert link.handle_packet(L.encode(schema, 4, 0, 100.2, f, key=b"bad")) is None
        assert link.handle_packet(b"garbage") is None
        assert link.accepted == 4
        assert dict(link.dropped_counts) == {"duplicate": 1, "out_of_order": 1, "late": 1,
                                             "future": 1, "own": 1, "hmac": 1, "short": 1}
        assert link.live_neighbours() == [2, 3]


def test_timeout_drop_and_rejoin(schema):
    clock = FakeClock(0.0)
    f = make_fields(np.random.default_rng(8), schema)
    with fake_link(schema, clock=clock, timeout_s=1.0) as link:
        assert link.timeout_s == 1.0
        for s in (2, 3):
            link.handle_packet(L.encode(schema, s, 50, 0.0, f, key=KEY))
        assert link.live_neighbours(0.0) == [2, 3]
        link.handle_packet(L.encode(schema, 2, 51, 0.9, f, key=KEY), now=0.9)
        assert link.live_neighbours(1.0) == [2, 3]  # exactly timeout_s silent: still live
        assert link.live_neighbours(1.05) == [2]
        assert link.dropped_neighbours(1.05) == [3]
        assert link.live_neighbours(2.0) == []
        # 3 rejoins after a reboot with its seq restarted at 0: accepted
        assert link.handle_packet(L.encode(schema, 3, 0, 2.5, f, key=KEY), now=2.5).seq == 0
        assert link.live_neighbours(2.5) == [3]
        assert link.latest(2).seq == 51 and link.last_heard(2) == 0.9
        # the clock function is used when now is omitted
        clock.t = 2.6
        assert link.live_neighbours() == [3]


# -- real sockets ---------------------------------------------------------------------------

def _poll_until(link, n, timeout=60.0, done=None):
    """Poll until n messages (and ``done()``, if given); the deadline is only for a hang:
    loopback delivers at once."""
    got, end = [], time.monotonic() + timeout
    while (len(got) < n or (done is not None and not done())) and time.monotonic() < end:
        got += link.poll()
        if len(got) < n or (done is not None and not done()):
            time.sleep(0.005)
    return got


def test_udp_unicast_both_ways(schema):
    """Four messages each way between two links on loopback: all accepted, in order, exact;
    an unsigned packet and a short one on the same socket are counted by reason, not raised."""
    a = L.NeighbourLink(1, schema, bind=("127.0.0.1", 0), key=KEY)
    b = L.NeighbourLink(2, schema, bind=("127.0.0.1", 0), key=KEY)
    try:
        a.peers.append(b.address)
        b.peers.append(a.address)
        rng = np.random.default_rng(9)
        sent_a = [make_fields(rng, schema) for _ in range(4)]
        sent_b = [make_fields(rng, schema) for _ in range(4)]
        for fa, fb in zip(sent_a, sent_b):
            a.send(fa)
            b.send(fb)
        got_b = _poll_until(b, 4)
        got_a = _poll_until(a, 4)
        assert [m.seq for m in got_b] == [0, 1, 2, 3] and {m.sender for m in got_b} == {1}
        assert [m.seq for m in got_a] == [0, 1, 2, 3] and {m.sender for m in got_a} == {2}
        for m, f in zip(got_b, sent_a):
            np.testing.assert_array_equal(m.fields["P_prior"], f["P_prior"])
        assert a.live_neighbours() == [2] and b.live_neighbours() == [1]
        assert a.poll() == []  # drained, non-blocking
        # an unauthenticated sender on the same socket is counted, not raised
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(L.encode(schema, 9, 0, time.time(), sent_a[0]), a.address)
            s.sendto(b"\x00" * 3, a.address)
        assert _poll_until(a, 0, done=lambda: sum(a.dropped_counts.values()) >= 2) == []
        assert a.dropped_counts["auth_mode"] == 1 and a.dropped_counts["short"] == 1
    finally:
        a.close()
        b.close()


def test_udp_socket_multicast_options():
    """What udp_socket sets for a multicast link on loopback, read back from the kernel (no
    traffic): bound to the group's port on any address, SO_REUSEADDR (and SO_REUSEPORT: two
    links on one host), TTL 1, loopback on, 127.0.0.1 the sending interface, and the group
    joined on that interface (lo): joining it again there is refused (EADDRINUSE), dropping
    it there works once (a membership joined on "any" would be on the routed interface)."""
    import errno

    from circumnav_onboard.udp import udp_socket

    group = "239.255.77.13"
    sock = udp_socket(multicast=(group, 0), interface="127.0.0.1", ttl=1)
    try:
        assert sock.getsockname()[0] == "0.0.0.0" and sock.getsockname()[1] > 0
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR) == 1
        if hasattr(socket, "SO_REUSEPORT"):
            assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT) == 1
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 1
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == 1
        assert socket.inet_ntoa(sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)) == "127.0.0.1"
        lo = socket.inet_aton(group) + socket.inet_aton("127.0.0.1")
        with pytest.raises(OSError) as e:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, lo)
        assert e.value.errno == errno.EADDRINUSE  # already a member on 127.0.0.1
        sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, lo)  # raises unless a member on lo
        with pytest.raises(OSError) as e:
            sock.setsockopt(socket.IPPROTO_IP, socket.IP_DROP_MEMBERSHIP, lo)
        assert e.value.errno == errno.EADDRNOTAVAIL  # the one membership, dropped
    finally:
        sock.close()
    plain = udp_socket(("127.0.0.1", 0), rcvbuf=1 << 18, blocking=False)
    try:  # the other path: bound where asked, the receive buffer at least as asked, non-blocking
        assert plain.getsockname()[0] == "127.0.0.1" and not plain.getblocking()
        assert plain.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= min(1 << 18, _rmem_max())
        assert plain.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP) == 1  # the kernel's default
    finally:
        plain.close()


def _rmem_max():
    try:
        with open("/proc/sys/net/core/rmem_max") as f:
            return int(f.read())
    except OSError:
        return 0


def test_udp_multicast_loopback(schema):
    """Two links on one multicast group over loopback (membership and sending interface
    127.0.0.1, as udp_socket sets them: this needs no multicast route, so it is no skip): each
    gets the other's message, and its own, looped back, is dropped as "own"."""
    group = "239.255.77.12"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    links = []
    try:
        for i in (1, 2):
            links.append(L.NeighbourLink(i, schema, multicast=(group, port), interface="127.0.0.1", key=KEY))
        a, b = links
        f = make_fields(np.random.default_rng(10), schema)
        assert a.send(f) and b.send(f)
        got_b = _poll_until(b, 1, done=lambda: b.dropped_counts["own"] >= 1)
        got_a = _poll_until(a, 1, done=lambda: a.dropped_counts["own"] >= 1)
        assert [m.sender for m in got_b] == [1] and [m.sender for m in got_a] == [2]
        assert a.dropped_counts["own"] == 1 and b.dropped_counts["own"] == 1  # own packets looped back
        assert a.send_errors == b.send_errors == 0
    finally:
        for lk in links:
            lk.close()


# -- config and isolation -------------------------------------------------------------------

def test_example_config():
    path = os.path.join(_ONBOARD, "link_example.json")
    with pytest.raises(ValueError, match="placeholder"):
        L.link_from_config(path)
    link = L.link_from_config(path, allow_placeholder_key=True, bind=("127.0.0.1", 0))
    try:
        assert link.own_id == 1 and link.key is not None and link.timeout_s == 1.0
        assert link.schema == L.default_schema(7)
        assert link.schema.packet_size(True) <= L.MAX_DATAGRAM
    finally:
        link.close()


def test_link_does_not_import_circumnav_jax():
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import circumnav_onboard.link; "
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('circumnav_jax', 'jax')); "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code, _ONBOARD], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
