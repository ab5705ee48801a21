"""The MAVLink reader under garbage and wrong messages: the fault section on a short stream,
and regression tests of what it found (px4_link: stale, out-of-range and rebooted streams;
mavlink_io: good frames behind a stray start marker, unknown ids, bounded work, replies only
to the autopilot's address). Fake clock, loopback UDP, seeded."""

import os
import select
import socket
import sys

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

import math  # noqa: E402
from collections import Counter  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from circumnav_jax.faults.mavlink_faults import PLACEMENTS, WRONG_KINDS, figure, run_mavlink_faults  # noqa: E402
from circumnav_onboard.mavlink_io import MAX_BAD_MARKERS, _parse_datagram, mavlink  # noqa: E402
from circumnav_onboard.px4_link import REBASE_AFTER, Px4Link  # noqa: E402

ENC = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)


def lpn(tb, x=1.0, src=None):
    enc = ENC if src is None else mavlink.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    return mavlink.MAVLink_local_position_ned_message(tb, x, 2.0, -3.0, 0.1, 0.2, 0.0).pack(enc)


def att(tb, yaw=0.5):
    return mavlink.MAVLink_attitude_message(tb, 0.0, 0.0, yaw, 0.0, 0.0, 0.1).pack(ENC)


class Rig:
    """A Px4Link on a fake clock and senders on loopback."""

    def __init__(self):
        self.t = 100.0
        self.link = Px4Link("udpin:127.0.0.1:0", clock=lambda: self.t)
        self.socks = []

    def sock(self):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        self.socks.append(s)
        return s

    def feed(self, sock, *datagrams, dt=0.02):
        self.t += dt
        for d in datagrams:
            sock.sendto(d, self.link.address)
        select.select([self.link.fileno()], [], [], 0.05)
        return self.link.poll(self.t)

    def close(self):
        for s in self.socks:
            s.close()
        self.link.close()


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


def test_section_accepts_no_wrong_message_and_parses_every_genuine_one(tmp_path):
    r = run_mavlink_faults(tmp_path, seed=5, steps=500)
    assert all(r["wrong_by_kind"][k] > 0 for k in WRONG_KINDS) and r["mavlink_garbage_bytes"] > 100_000
    assert r["mavlink_wrong_accepted"] == 0 and r["wrong_changed_state"] == 0
    assert r["mavlink_good_sent"] > 1000 and r["mavlink_good_accepted_fraction"] == 1.0
    assert all(r["good_fraction_by_placement"][p] == 1.0 for p in PLACEMENTS)
    assert r["clients"] == 1 and r["client_refused"] > 0  # only the autopilot's address gets replies
    assert r["dropped"]["stale"] > 0 and r["dropped"]["other_source"] > 0 and r["dropped"]["out_of_range"] > 0
    assert r["reboot_accepted_at"] == REBASE_AFTER and r["rebased_in_campaign"] == 0
    fig = figure(r)
    assert len(fig.axes) == 2


def test_stale_position_and_attitude_change_nothing(rig):
    ap = rig.sock()
    assert rig.feed(ap, lpn(1000, x=1.0), att(1000)) == 2
    before = (rig.link.telemetry.pos_enu.copy(), rig.link.telemetry.t_pos, rig.link.telemetry.t_att)
    assert rig.feed(ap, lpn(980, x=9.0), lpn(1000, x=9.0), att(990, yaw=2.0)) == 0  # older, equal (a duplicate)
    tel = rig.link.telemetry
    np.testing.assert_array_equal(tel.pos_enu, before[0])
    assert (tel.t_pos, tel.t_att) == before[1:] and rig.link.dropped["stale"] == 3
    rig.t += 0.5  # the stream stops: the telemetry ages past the runtime's 0.3 s
    assert rig.feed(ap, lpn(990, x=9.0)) == 0
    assert rig.link.telemetry_age()[0] > 0.5  # a stale message arriving late does not refresh it
    assert rig.feed(ap, lpn(1020, x=4.0)) == 1 and rig.link.telemetry.pos_enu[1] == pytest.approx(4.0)


def test_a_rebooted_autopilot_is_followed_after_rebase_after_messages(rig):
    ap = rig.sock()
    rig.feed(ap, lpn(90_000))
    used = [rig.feed(ap, lpn(100 + 20 * n, x=5.0)) for n in range(REBASE_AFTER + 2)]
    assert used == [0] * (REBASE_AFTER - 1) + [1, 1, 1] and rig.link.rebased["LOCAL_POSITION_NED"] == 1
    # a few old messages out of order are not a reboot
    assert [rig.feed(ap, lpn(tb)) for tb in (150, 110, 130, 120)] == [0, 0, 0, 0]
    assert rig.link.rebased["LOCAL_POSITION_NED"] == 1


def test_out_of_range_and_odometry_frames_refused(rig):
    ap = rig.sock()
    rig.feed(ap, lpn(1000))
    big = mavlink.MAVLink_local_position_ned_message(1020, 3e9, 0.0, 0.0, 0.0, 0.0, 0.0).pack(ENC)
    fast = mavlink.MAVLink_local_position_ned_message(1040, 0.0, 0.0, 0.0, 0.0, 5e4, 0.0).pack(ENC)
    q = [1.0, 0.0, 0.0, 0.0]
    enu = mavlink.MAVLink_odometry_message(1_060_000, mavlink.MAV_FRAME_LOCAL_ENU, mavlink.MAV_FRAME_BODY_FRD, 1.0,
                                           1.0, 1.0, q, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [math.nan] * 21,
                                           [math.nan] * 21).pack(ENC)
    assert rig.feed(ap, big, fast, enu) == 0
    assert rig.link.dropped["out_of_range"] == 2 and rig.link.dropped["odometry_frame"] == 1
    assert rig.feed(ap, lpn(1060)) == 1  # the stream goes on: nothing refused moved its clock


def test_good_frames_behind_a_stray_start_marker_are_parsed():
    good = [lpn(1000 + 20 * i) for i in range(3)]
    fake = bytes([0xFD, 28, 0, 0, 0, 1, 1, 32, 0, 0])  # a LOCAL_POSITION_NED header: its 40 bytes cover good[0]
    data = fake + good[0] + b"\xfe\x30\x00" + good[1] + good[2]
    plain = mavlink.MAVLink(None)
    plain.robust_parsing = True
    lost = [m.get_type() for m in plain.parse_buffer(data) or []]
    assert lost.count("LOCAL_POSITION_NED") < 3  # pymavlink alone swallows what the marker claims
    st = Counter()
    ms = _parse_datagram(mavlink.MAVLink(None), data, st)
    assert [m.get_type() for m in ms].count("LOCAL_POSITION_NED") == 3 and st["resync"] >= 1


def test_unknown_ids_are_not_frames_and_the_work_is_bounded():
    rng = np.random.default_rng(2)
    st = Counter()
    good = lpn(500)
    # random v2 headers with unknown ids: each would swallow its claimed length as an UNKNOWN_ message
    junk = b"".join(bytes([0xFD, int(n), 0, 0, 0, 1, 1]) + bytes(rng.integers(0, 256, 3, dtype=np.uint8))
                    for n in rng.integers(30, 200, 20))
    ms = _parse_datagram(mavlink.MAVLink(None), junk + good, st)
    assert [m.get_type() for m in ms if m.get_type() != "BAD_DATA"] == ["LOCAL_POSITION_NED"]
    st = Counter()
    bad = bytes([0xFD, 28, 0, 0, 0, 1, 1, 32, 0, 0]) + bytes(30)  # plausible headers, bad CRCs
    ms = _parse_datagram(mavlink.MAVLink(None), bad * 200 + good, st)
    assert st["resync_limit"] == 1 and st["resync"] == MAX_BAD_MARKERS  # gave up after so many, and said so
    st = Counter()
    ms = _parse_datagram(mavlink.MAVLink(None), b"\xfd\x09\x00" * 20000 + good, st)  # no frame can start here
    assert st["resync_limit"] == 1 and st["resync"] == 0 and len(ms) == 1 and ms[0].get_type() == "BAD_DATA"


def test_replies_go_only_to_the_autopilots_address(rig):
    stranger, ap = rig.sock(), rig.sock()
    rng = np.random.default_rng(0)
    rig.feed(stranger, bytes(rng.integers(0, 256, 400, dtype=np.uint8)), lpn(5000, src=(2, 1)))
    rig.feed(stranger, lpn(5000, x=math.nan))  # right source, but not used
    assert rig.link.conn.clients == set() and rig.link.dropped["client_refused"] == 3
    assert not rig.link.heartbeat_if_due(rig.t)  # nobody to answer yet
    rig.feed(ap, lpn(1000))
    assert rig.link.conn.clients == {ap.getsockname()}
    assert rig.link.heartbeat_if_due(rig.t)
    ap.settimeout(1.0)
    assert ap.recvfrom(1000)[0][0] == 0xFD  # our HEARTBEAT came back to the autopilot
