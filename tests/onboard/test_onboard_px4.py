"""Tests of the companion's PX4 link (onboard/circumnav_onboard/px4.py) against the simulated
test vehicle (circumnav_jax/sitl/test_vehicle.py), over real loopback UDP sockets.

Most tests drive both ends with a fake clock (deterministic): a 10 Hz control tick (the
runtime's dt = 0.1 s) sends this tick's setpoint, then the vehicle is serviced and integrated
at 200 Hz for the tick, then the link polls and the handshake steps. One test runs the demo
CLI in real time for a few seconds.
"""

import math
import os
import select
import signal
import socket
import subprocess
import sys
import time

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from circumnav_onboard import px4 as P  # noqa: E402
from circumnav_onboard.px4 import mavlink  # noqa: E402
from circumnav_jax.sitl.test_vehicle import TestVehicle  # noqa: E402

TICK_HZ = 10
PHYS_HZ = 200
SUB = PHYS_HZ // TICK_HZ
PHYS_DT = 1.0 / PHYS_HZ


class Rig:
    """A Px4Link and a TestVehicle on loopback sharing a fake clock."""

    def __init__(self, **vehicle_kw):
        self.k = 0  # physics steps so far; the time is k * PHYS_DT (no float drift)
        self.link = P.Px4Link("udpin:127.0.0.1:0", clock=self.clock)
        self.veh = TestVehicle(1, self.link.address, clock=self.clock, **vehicle_kw)
        self.hs = None

    @property
    def t(self):
        return self.k * PHYS_DT

    def clock(self):
        return self.t

    def tick(self, cmd=None, disturbance=(0.0, 0.0, 0.0)):
        """One 0.1 s control period: cmd(link, now), vehicle at 200 Hz, poll, handshake step."""
        now = self.t
        self.link.heartbeat_if_due(now)
        if cmd is not None:
            cmd(self.link, now)
        for _ in range(SUB):
            self.veh.service(self.t)
            self.veh.physics_step(PHYS_DT, disturbance, now=self.t)
            self.k += 1
        select.select([self.link.fileno()], [], [], 0.002)  # loopback is immediate; be safe
        self.link.poll(self.t)
        if self.hs is not None:
            self.hs.step(self.t)

    def run(self, seconds, cmd=None, until=None, **kw):
        for _ in range(int(round(seconds * TICK_HZ))):
            self.tick(cmd, **kw)
            if until is not None and until():
                return True
        return until() if until is not None else None

    def activate(self, z_enu=2.0, **hs_kw):
        """Stream hold setpoints and run the handshake (parameters, OFFBOARD, arming, takeoff) to "active"."""
        hs_kw.setdefault("takeoff_alt_m", z_enu)
        self.hs = P.OffboardHandshake(self.link, **hs_kw)
        ok = self.run(20.0, hold(z_enu), until=lambda: self.hs.state in P.OffboardHandshake.TERMINAL)
        assert ok and self.hs.state == "active", (self.hs.state, self.hs.reason, self.hs.events)

    def close(self):
        self.link.close()
        self.veh.close()


def hold(z_enu=2.0):
    return lambda link, now: link.hold_setpoint(now, z_enu=z_enu)


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


# -- frames, modes, masks ------------------------------------------------------------------------
def test_frames_round_trip():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 3))
    np.testing.assert_array_equal(P.enu_to_ned(P.ned_to_enu(v)), v)
    np.testing.assert_array_equal(P.ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])  # N, E, D -> E, N, U
    np.testing.assert_array_equal(P.ned_to_enu([1.0, 2.0]), [2.0, 1.0])
    y = rng.uniform(-10, 10, size=200)
    back = P.yaw_enu_to_ned(P.yaw_ned_to_enu(y))
    np.testing.assert_allclose(np.cos(back - y), 1.0, atol=1e-12)
    assert np.all((back >= -math.pi) & (back < math.pi))
    assert P.yaw_ned_to_enu(0.0) == pytest.approx(math.pi / 2)  # facing north = 90 deg from east
    assert P.yaw_ned_to_enu(math.pi / 2) == pytest.approx(0.0)  # facing east
    assert P.yaw_ned_to_enu(-math.pi / 2) == pytest.approx(-math.pi)  # facing west, wrapped
    assert P.yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)
    for yaw in y[:20]:
        assert math.cos(P.yaw_enu_to_ned(P.yaw_ned_to_enu(float(yaw))) - yaw) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        P.ned_to_enu([1.0, 2.0, 3.0, 4.0])


def test_custom_mode_encode_decode():
    assert P.encode_custom_mode(P.PX4_MAIN_MODE_OFFBOARD, 0) == 6 << 16 == 393216
    assert P.encode_custom_mode(P.PX4_MAIN_MODE_AUTO, P.PX4_AUTO_SUB_LOITER) == 0x03040000
    for main in range(1, 8):
        for sub in range(0, 7):
            assert P.decode_custom_mode(P.encode_custom_mode(main, sub)) == (main, sub)
    assert P.mode_name(*P.decode_custom_mode(0x03040000)) == "HOLD"
    assert P.mode_name(4, 6) == "LAND" and P.mode_name(6, 0) == "OFFBOARD" and P.mode_name(3) == "POSCTL"
    assert P.mode_name(None) == "UNKNOWN"


def test_type_masks_follow_px4_rules(rig):
    """The masks ignore x, y position, az, the yaw rate and never set FORCE; z is either a
    position or a velocity; x/y come in pairs (PositionControl::_inputValid)."""
    X, Y, Z = 1, 2, 4
    VX, VY, VZ = 8, 16, 32
    AX, AY, AZ = 64, 128, 256
    FORCE, YAW, YAW_RATE = 512, 1024, 2048
    assert P.TYPE_MASK_VEL_ACC_XY_POS_Z == X | Y | VZ | AZ | YAW_RATE == 2339
    assert P.TYPE_MASK_VEL_ACC_XY_VEL_Z == X | Y | Z | AZ | YAW_RATE == 2311
    for zp in (True, False):
        for acc in (True, False):
            for yaw in (True, False):
                m = P.type_mask_for(z_position=zp, acceleration=acc, yaw=yaw)
                assert m & X and m & Y and m & AZ and m & YAW_RATE and not m & FORCE
                assert not m & VX and not m & VY
                assert bool(m & AX) == bool(m & AY) == (not acc)
                assert bool(m & Z) == (not zp) and bool(m & VZ) == zp  # exactly one z input
                assert bool(m & YAW) == (not yaw)
    # on the wire: ENU -> NED conversion and the mask the vehicle receives
    rig.run(0.3)  # the link learns the vehicle's address from its first HEARTBEAT
    assert rig.link.send_setpoint([1.0, 2.0, 0.5], [0.3, -0.4], psi_enu=0.0, z_enu=3.0)
    rig.tick()
    veh = rig.veh
    assert veh.last_setpoint_type_mask == P.TYPE_MASK_VEL_ACC_XY_POS_Z
    np.testing.assert_allclose(veh.sp_vel[:2], [2.0, 1.0])  # vn = vy_enu, ve = vx_enu
    assert math.isnan(veh.sp_vel[2]) and math.isnan(veh.sp_acc[2])
    np.testing.assert_allclose(veh.sp_acc[:2], [-0.4, 0.3], rtol=1e-6)
    assert veh.sp_pos[2] == pytest.approx(-3.0) and np.isnan(veh.sp_pos[:2]).all()
    assert veh.sp_yaw == pytest.approx(math.pi / 2)  # facing east
    assert rig.link.send_setpoint([1.0, 2.0, 0.5])
    rig.tick()
    assert veh.last_setpoint_type_mask == P.TYPE_MASK_VEL_XY_VEL_Z_NO_ACC | P.TYPE_MASK_YAW_IGNORE
    assert veh.sp_vel[2] == pytest.approx(-0.5) and np.isnan(veh.sp_pos).all() and np.isnan(veh.sp_acc).all()


# -- the offboard handshake ----------------------------------------------------------------------
def test_offboard_handshake_in_order(rig):
    rig.activate(z_enu=2.0)
    ev = rig.hs.events
    names = [n for _, n in ev]
    order = ["params_set", "params_confirmed", "request_offboard", "offboard_confirmed", "arm_sent", "arm_ack",
             "armed", "takeoff_done", "active"]
    idx = [names.index(n) for n in order]
    assert idx == sorted(idx), ev
    times = [rig.hs.event_time(n) for n in order]
    assert times == sorted(times), ev
    t_req = rig.hs.event_time("request_offboard")
    assert t_req - rig.hs.event_time("first_setpoint") >= 1.5 - 1e-9, ev  # >= stream_s = 1.5 s before asking
    # the takeoff: PX4's 1 s spool-up and 3 s ramp come before the altitude is reached
    assert rig.hs.event_time("takeoff_done") - rig.hs.event_time("armed") > 1.0, ev
    assert rig.veh.params["COM_OBL_RC_ACT"] == 4  # the parameters the runtime relies on, set
    assert rig.veh.mode == "OFFBOARD" and rig.veh.armed
    assert rig.link.vehicle_mode == "OFFBOARD" and rig.link.armed
    assert rig.link.acks[mavlink.MAV_CMD_COMPONENT_ARM_DISARM][0] == mavlink.MAV_RESULT_ACCEPTED
    assert rig.link.acks[mavlink.MAV_CMD_DO_SET_MODE][0] == mavlink.MAV_RESULT_ACCEPTED
    # the vehicle's own log agrees: OFFBOARD first, then armed
    vtexts = [x for _, x in rig.veh.events]
    assert vtexts.index("mode POSCTL -> OFFBOARD (commanded)") < vtexts.index("armed in OFFBOARD")
    # and it flies to the commanded altitude (z position mask honoured)
    rig.run(4.0, hold(2.0))
    p, v, _ = rig.veh.truth
    assert -p[2] == pytest.approx(2.0, abs=0.05) and np.abs(v).max() < 0.05
    np.testing.assert_allclose(rig.link.telemetry.pos_enu, P.ned_to_enu(p), atol=0.05)
    a_pos, a_att = rig.link.telemetry_age()
    assert 0 <= a_pos <= 0.1 and 0 <= a_att <= 0.1


def test_offboard_and_arming_answers_as_px4(rig):
    """PX4's answers (measured on SITL SIH): OFFBOARD while disarmed is ACCEPTED even without
    setpoints; arming without a live setpoint stream is TEMPORARILY_REJECTED (never DENIED);
    with the stream it is ACCEPTED."""
    link, veh = rig.link, rig.veh
    rig.run(0.5)
    assert link.request_mode(P.PX4_MAIN_MODE_OFFBOARD)
    rig.tick()
    assert link.acks[mavlink.MAV_CMD_DO_SET_MODE][0] == mavlink.MAV_RESULT_ACCEPTED and veh.mode == "OFFBOARD"
    link.arm()
    rig.tick()
    assert link.acks[mavlink.MAV_CMD_COMPONENT_ARM_DISARM][0] == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    assert not veh.armed
    link.arm(force=True)  # forcing does not skip the checks
    rig.tick()
    assert link.acks[mavlink.MAV_CMD_COMPONENT_ARM_DISARM][0] == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    rig.run(1.2, hold(2.0))
    link.arm()
    rig.tick(hold(2.0))
    assert link.acks[mavlink.MAV_CMD_COMPONENT_ARM_DISARM][0] == mavlink.MAV_RESULT_ACCEPTED and veh.armed
    assert all(r != mavlink.MAV_RESULT_DENIED for _, _, r in link.ack_log)


class _FakeLink:
    """Just enough of a Px4Link for the handshake: it answers every command with ``result``."""

    def __init__(self, result):
        self.result, self.acks, self.params = result, {}, {}
        self.vehicle_main_mode, self.vehicle_mode, self.armed, self.t_heartbeat = 3, "POSCTL", False, 0.0
        self.stream_start_t = self.first_setpoint_t = 0.0
        self.sent = []

    def _now(self, now):
        return now

    def stream_live(self, now):
        return True

    def request_mode(self, main, sub, now, confirmation=0):
        self.sent.append(("mode", now))
        self.acks[mavlink.MAV_CMD_DO_SET_MODE] = (self.result, now)

    def arm(self, now, confirmation=0):
        self.acks[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = (self.result, now)


@pytest.mark.parametrize("result,final", [(mavlink.MAV_RESULT_DENIED, True), (mavlink.MAV_RESULT_FAILED, True),
                                          (mavlink.MAV_RESULT_TEMPORARILY_REJECTED, False)])
def test_handshake_final_refusals_and_retries(result, final):
    """DENIED/FAILED (other autopilots, older PX4) end the handshake at once; PX4's own
    TEMPORARILY_REJECTED is retried every retry_s until the timeout."""
    link = _FakeLink(result)
    hs = P.OffboardHandshake(link, params={}, timeout_s=5.0)
    t = 0.0
    while hs.state not in hs.TERMINAL and t < 10.0:
        t += 0.1
        hs.step(t)
    assert hs.state == "failed"
    if final:
        assert "refused" in hs.reason and t < 2.0, (hs.reason, t)
        assert len(link.sent) == 1
    else:
        assert "timeout" in hs.reason and t > 5.0, (hs.reason, t)
        assert len(link.sent) >= 6  # resent every 0.5 s


def test_handshake_times_out_without_vehicle():
    """Nobody answers (the vehicle crashed before the request): failed after timeout_s."""
    r = Rig()
    try:
        r.hs = P.OffboardHandshake(r.link, timeout_s=3.0)
        r.run(0.5, hold(2.0))
        r.veh.fail()
        assert r.run(4.0, hold(2.0), until=lambda: r.hs.state == "failed")
        assert "timeout" in r.hs.reason and r.hs.events[-1][1] == "failed"
        assert sum(n == "request_offboard_retry" for _, n in r.hs.events) >= 2  # resent every 0.5 s
    finally:
        r.close()


def test_setpoints_ignored_outside_offboard():
    rig = Rig(global_position=True)  # Hold (and arming in it) needs a global position
    rig_close = rig.close
    link, veh = rig.link, rig.veh
    p0 = veh.truth[0]
    go = lambda link, now: link.send_setpoint([1.0, 0.0, 0.0], [0.5, 0.0], z_enu=2.0, now=now)  # noqa: E731
    rig.run(1.5, go)
    link.arm()  # allowed in HOLD while a setpoint stream exists
    rig.tick(go)
    assert veh.armed and veh.mode == "HOLD"
    n0 = veh.setpoints_received
    rig.run(2.0, go)
    assert veh.setpoints_received >= n0 + 19  # stored ...
    p, v, _ = veh.truth
    np.testing.assert_array_equal(p, p0)  # ... but not acted on: it stays on the ground
    assert np.all(v == 0) and veh.mode == "HOLD" and link.vehicle_mode == "HOLD"
    rig_close()


def test_offboard_loss_failsafe_lands_and_px4_would_re_engage(rig):
    link, veh = rig.link, rig.veh
    rig.activate(z_enu=2.0)
    rig.run(3.0, hold(2.0))
    t_last = link.last_setpoint_t
    rig.run(1.6)  # no setpoints for > COM_OF_LOSS_T = 1 s
    assert veh.mode == "LAND"  # COM_OBL_RC_ACT = 4, set by the handshake
    ev = [(t, x) for t, x in veh.events if "offboard loss" in x]
    assert len(ev) == 1 and 1.0 - 1e-9 <= ev[0][0] - t_last <= 1.0 + 0.01, veh.events
    rig.run(1.2)  # the next HEARTBEAT carries the new mode
    assert link.vehicle_mode == "LAND" and link.vehicle_main_mode == P.PX4_MAIN_MODE_AUTO
    assert link.vehicle_sub_mode == P.PX4_AUTO_SUB_LAND and link.t_heartbeat > ev[0][0]
    assert rig.hs.state == "failed" and "left OFFBOARD" in rig.hs.reason and rig.hs.failsafe_mode == "LAND"
    assert [n for _, n in rig.hs.events][-2:] == ["offboard_lost", "failed"]
    p, v, _ = veh.truth
    assert -p[2] < 2.0 - 0.3 and v[2] > 0.3  # coming down (NED z velocity positive)
    # setpoints coming back: PX4 (and so the test vehicle) re-enters OFFBOARD by itself; this is
    # why the runtime stops streaming for good after an offboard loss
    rig.run(1.0, hold(2.0))
    assert veh.mode == "OFFBOARD" and any("resumed" in x for _, x in veh.events)


def test_non_finite_setpoint_refused(rig):
    link, veh = rig.link, rig.veh
    rig.run(0.3)
    bad = [dict(v_enu=[math.nan, 0.0, 0.0]), dict(v_enu=[0.0, math.inf]),
           dict(v_enu=[0.0, 0.0], a_enu=[0.0, -math.inf]), dict(v_enu=[0.0, 0.0], psi_enu=math.nan),
           dict(v_enu=[0.0, 0.0], z_enu=math.inf), dict(v_enu=[1e39, 0.0])]  # 1e39 overflows float32
    for kw in bad:
        assert link.send_setpoint(**kw) is False
    assert link.refused_non_finite == len(bad)
    for kw in (dict(v_enu=[0.0]), dict(v_enu="fast"), dict(v_enu=[0, 0], a_enu=np.zeros(4))):
        assert link.send_setpoint(**kw) is False
    assert link.refused_bad_input == 3
    assert link.setpoints_sent == 0 and link.first_setpoint_t is None
    rig.run(0.5)
    assert veh.setpoints_received == 0  # nothing reached the vehicle
    assert link.send_setpoint([0.0, 0.0], z_enu=1.0)
    rig.tick()
    assert veh.setpoints_received == 1 and link.setpoints_sent == 1
    assert link.send_command(mavlink.MAV_CMD_DO_SET_MODE, (1, math.nan)) is False


def test_set_message_interval_changes_rate(rig):
    link = rig.link
    rig.run(1.0)
    n0 = link.received["LOCAL_POSITION_NED"]
    rig.run(2.0)
    n_default = link.received["LOCAL_POSITION_NED"] - n0
    assert abs(n_default - 100) <= 2  # 50 Hz by default
    assert link.request_message_intervals(10.0)
    rig.tick()
    acks = [(c, r) for _, c, r in link.ack_log if c == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL]
    assert acks == [(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_ACCEPTED)] * 2
    n1, a1 = link.received["LOCAL_POSITION_NED"], link.received["ATTITUDE"]
    rig.run(2.0)
    assert abs(link.received["LOCAL_POSITION_NED"] - n1 - 20) <= 1  # 10 Hz now
    assert abs(link.received["ATTITUDE"] - a1 - 20) <= 1
    assert link.request_message_intervals(10.0, messages=(mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,))
    rig.tick()
    assert link.acks[mavlink.MAV_CMD_SET_MESSAGE_INTERVAL][0] == mavlink.MAV_RESULT_UNSUPPORTED
    assert link.request_message_intervals(0.0) is False and link.request_message_intervals(math.nan) is False


def _accelerate(use_feed_forward):
    """Hover, then 2 s of the runtime's plan: v_sp = v_now + u dt, a_ff = u (or no a_ff)."""
    r = Rig()
    try:
        r.activate(z_enu=2.0)
        r.run(3.0, hold(2.0))
        u = np.array([1.0, -0.5])  # ENU: east and south

        def cmd(link, now):
            v_sp = link.telemetry.vel_enu[:2] + u * 0.1
            link.send_setpoint(np.r_[v_sp, 0.0], u if use_feed_forward else None, z_enu=2.0, now=now)

        v0 = r.veh.truth[1]
        r.run(2.0, cmd)
        p, v1, _ = r.veh.truth
        return P.ned_to_enu((v1 - v0) / 2.0), u, p
    finally:
        r.close()


def test_velocity_acceleration_setpoint_accelerates_as_commanded():
    """The mean acceleration over 2 s matches u: the feed-forward gives u; the velocity loop
    adds kv (v_sp - v), which is kv u dt = 0.2 u right after each 10 Hz update and decays as v
    catches up, so the mean lies in [u, 1.2 u] (1.06 u here); allow [0.95, 1.25] u. Without
    the feed-forward only the velocity loop acts (< 0.3 u): the a_ff field is honoured."""
    a, u, p = _accelerate(True)
    ratio = a[:2] / u
    assert np.all((ratio > 0.95) & (ratio < 1.25)), ratio
    assert abs(a[2]) < 0.1 and -p[2] == pytest.approx(2.0, abs=0.1)  # altitude held
    a_no_ff, _, _ = _accelerate(False)
    assert np.all(a_no_ff[:2] / u < 0.3), a_no_ff


# -- robustness, landing, crash, drift ---------------------------------------------------------------
def test_poll_never_raises_on_bad_input(rig):
    link = rig.link
    rig.run(0.5)
    pos_before = link.telemetry.pos_enu.copy()
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    other = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    nan_pos = mavlink.MAVLink_local_position_ned_message(0, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0).pack(enc)
    good = mavlink.MAVLink_local_position_ned_message(0, 5.0, 6.0, -7.0, 0.0, 0.0, 0.0).pack(other)
    ack_other = mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 7, 7).pack(enc)
    unknown = mavlink.MAVLink_gps_raw_int_message(0, 3, 0, 0, 0, 0, 0, 0, 0, 0).pack(enc)
    rng = np.random.default_rng(1)
    payloads = [b"", b"\xfd", bytes(rng.integers(0, 256, 300, dtype=np.uint8)), nan_pos, good,
                ack_other, unknown, nan_pos[:-3], b"\xfd" * 40]
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for p in payloads:
            s.sendto(p, link.address)
        select.select([link.fileno()], [], [], 0.05)
        link.poll()
        link.poll()
    finally:
        s.close()
    np.testing.assert_array_equal(link.telemetry.pos_enu, pos_before)  # nothing bad got in
    assert link.dropped["non_finite"] == 1 and link.dropped["other_source"] == 1
    assert link.dropped["ack_not_for_us"] == 1 and link.ignored["GPS_RAW_INT"] == 1
    assert link.dropped["bad_data"] >= 1 and link.dropped["truncated"] >= 3 and link.dropped["empty"] == 1
    assert link.handle_message(object()) is False and link.dropped["malformed"] == 1
    rig.run(0.3)  # still works
    assert link.telemetry_age()[0] <= 0.1


def test_odometry_body_velocity_rotated(rig):
    """ODOMETRY (frame LOCAL_NED, velocity in BODY_FRD) facing east, moving forward at 1 m/s."""
    link = rig.link
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    c = math.cos(math.pi / 4)
    q = [c, 0.0, 0.0, c]  # yaw +90 deg NED: nose east
    odo = mavlink.MAVLink_odometry_message(
        123_000_000, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD, 1.0, 2.0, -3.0, q,
        1.0, 0.0, 0.0, 0.0, 0.0, 0.0, [math.nan] * 21, [math.nan] * 21, 0, 0).pack(enc)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.sendto(odo, link.address)
        select.select([link.fileno()], [], [], 0.05)
        assert link.poll(now=5.0) == 1
    finally:
        s.close()
    np.testing.assert_allclose(link.telemetry.pos_enu, [2.0, 1.0, 3.0])
    np.testing.assert_allclose(link.telemetry.vel_enu, [1.0, 0.0, 0.0], atol=1e-6)  # east
    assert link.telemetry.t_pos == 5.0 and link.telemetry.time_boot_ms_pos == 123_000
    assert link.telemetry_age(6.0)[0] == pytest.approx(1.0)


def test_land_and_crash(rig):
    link, veh = rig.link, rig.veh
    rig.activate(z_enu=2.0)
    rig.run(3.0, hold(2.0))
    assert link.request_land()
    z, t = [], []
    rig.run(9.0, hold(2.0), until=lambda: z.append(veh.truth[0][2]) or t.append(rig.t) or not veh.armed)
    assert veh.mode == "LAND" and not veh.armed and veh.truth[0][2] == 0.0
    z = np.array(z)
    rates = np.diff(z) * TICK_HZ
    air = np.flatnonzero(z[1:] < -0.05)
    assert np.all(rates[air[-8:]] == pytest.approx(0.7, abs=0.02)), rates  # descends at 0.7 m/s
    assert rates.max() < 0.72
    # disarmed COM_DISARM_LAND = 2 s after the touchdown (PX4's auto-disarm), not at it
    t_touch = t[int(np.flatnonzero(z >= 0.0)[0])]
    assert t[-1] - t_touch == pytest.approx(2.0, abs=0.15), (t_touch, t[-1])
    assert any("landed: disarmed" in x for _, x in veh.events)
    rig.run(1.2)
    assert not link.armed and link.vehicle_mode == "LAND"
    # a crash: silent, deaf, motionless
    n_hb = link.received["HEARTBEAT"]
    veh.fail()
    link.arm()
    rig.run(2.0)
    assert link.received["HEARTBEAT"] == n_hb and not veh.armed
    assert link.telemetry_age()[0] > 1.9


def test_vio_drift_random_walk():
    """Reported position = truth + drift; the drift increments per 0.1 s have std vio_sigma."""
    r = Rig(vio_sigma=0.05, seed=3, position_ned=(10.0, -4.0, 0.0))
    try:
        d = []
        for _ in range(400):
            r.tick()
            d.append(r.veh.drift.copy())
        inc = np.diff(np.array(d), axis=0)
        assert np.std(inc) == pytest.approx(0.05, rel=0.1)
        p = r.veh.truth[0]
        np.testing.assert_array_equal(p, [10.0, -4.0, 0.0])  # the vehicle itself stays put
        for j in range(1, 6):  # telemetry with the final drift (no physics step in between)
            r.veh.service(r.t + 0.01 * j)
        select.select([r.link.fileno()], [], [], 0.01)
        r.link.poll(r.t + 0.05)
        rep = P.enu_to_ned(r.link.telemetry.pos_enu)
        np.testing.assert_allclose(rep[:2], p[:2] + r.veh.drift, atol=1e-4)  # float32 on the wire
        assert rep[2] == pytest.approx(0.0)
        r2 = TestVehicle(1, r.link.address, vio_sigma=0.05, seed=3, clock=r.clock)  # same seed ...
        for _ in range(400 * SUB):
            r2.physics_step(PHYS_DT)
        np.testing.assert_array_equal(r2.drift, r.veh.drift)  # ... same drift
        r2.close()
    finally:
        r.close()


# -- the demo in real time, and the import boundary -------------------------------------------------
def test_demo_cli_real_time_handshake():
    """The demo vehicle (its own process, 200 Hz real time) and a 10 Hz real-time handshake:
    the handshake ends "active" with the vehicle armed in OFFBOARD, telemetry keeps coming
    after it, and the demo's own log agrees. The deadlines (the handshake's 60 s timeout, the
    demo's 300 s) are for a hang only: the handshake takes about 5 s."""
    link = P.Px4Link("udpin:127.0.0.1:0")
    env = dict(os.environ, PYTHONPATH=_ONBOARD + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "circumnav_jax.sitl.test_vehicle", "--port",
                             str(link.address[1]), "--duration", "300"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        hs = P.OffboardHandshake(link, timeout_s=60.0)
        t_next = time.monotonic()
        while hs.state not in P.OffboardHandshake.TERMINAL:
            link.heartbeat_if_due()
            link.hold_setpoint(z_enu=1.0)
            link.poll()
            hs.step()
            t_next += 0.1
            time.sleep(max(0.0, t_next - time.monotonic()))
        assert hs.state == "active", (hs.reason, hs.events)
        assert link.vehicle_mode == "OFFBOARD" and link.armed
        n = link.received["LOCAL_POSITION_NED"]
        deadline = time.monotonic() + 60.0
        while link.received["LOCAL_POSITION_NED"] == n and time.monotonic() < deadline:
            link.heartbeat_if_due()
            link.hold_setpoint(z_enu=1.0)  # the stream goes on (a gap of 1 s: offboard loss)
            select.select([link.fileno()], [], [], 0.05)
            link.poll()
        assert link.received["LOCAL_POSITION_NED"] > n  # still streaming after the handshake
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        link.close()
    assert "armed in OFFBOARD" in out and "final: mode OFFBOARD armed True" in out, out


@pytest.mark.parametrize("module,banned", [
    ("circumnav_onboard.px4", ("circumnav_jax", "jax")),  # the flight package: nothing of the library
    ("circumnav_jax.sitl.test_vehicle", ("jax",)),  # the test vehicle (in the library's sitl/): no JAX
])
def test_px4_modules_do_not_import_circumnav_jax(module, banned):
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import " + module + "; "
            f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {banned!r}); "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code, _ONBOARD], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr


def test_parameters_set_and_confirmed_or_named_when_not(rig):
    """The handshake sets the runtime's PX4 parameters and confirms each from PARAM_VALUE; a
    parameter the autopilot does not know (no reply) fails the handshake, naming it."""
    from circumnav_onboard.runtime_config import RuntimeConfig

    link, veh = rig.link, rig.veh
    params = dict(P.REQUIRED_PARAMS, NOT_A_PARAM=(1.0, mavlink.MAV_PARAM_TYPE_REAL32))
    rig.hs = P.OffboardHandshake(link, params=params, timeout_s=30.0)
    rig.run(12.0, hold(2.0), until=lambda: rig.hs.state != "params")
    assert rig.hs.state == "failed" and "NOT_A_PARAM" in rig.hs.reason, rig.hs.reason
    for name, (value, _) in P.REQUIRED_PARAMS.items():
        assert veh.params[name] == value and link.params[name][0] == value, name
    assert not veh.armed and veh.mode != "OFFBOARD"
    base = {"agent_id": 0, "artifacts": "a", "initial_positions": [[0, 0], [1, 0]]}
    with pytest.raises(ValueError, match="px4_params_extra"):
        RuntimeConfig.from_dict(dict(base, px4_params_extra={"MPC_XY_VEL_P_ACC": "fast"}))
    assert RuntimeConfig.from_dict(dict(base, px4_params_extra={"MPC_XY_VEL_P_ACC": 4.0})).px4_params_extra
