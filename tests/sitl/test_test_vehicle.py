"""The SITL test vehicle's PX4 rules (circumnav_jax/sitl/test_vehicle.py, vehicle_rules.py,
vehicle_dynamics.py), one test per rule, as measured on a PX4 SITL SIH build.

Deterministic: a fake clock drives a Px4Link (the companion, udpin on loopback) and the
vehicle (serviced and integrated at 200 Hz); the link sends at 10 Hz. The parameter test
talks raw MAVLink to the vehicle.
"""

import importlib
import math
import os
import select
import struct
import sys

import numpy as np
import pytest

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard
# imported after the path is set (importlib: no import statement below module code)
P = importlib.import_module("circumnav_onboard.px4")
TestVehicle = importlib.import_module("circumnav_jax.sitl.test_vehicle").TestVehicle
PARAMS = importlib.import_module("circumnav_jax.sitl.vehicle_rules").PARAMS
drain_messages, mavlink, mavutil = P.drain_messages, P.mavlink, P.mavutil

TICK_HZ, PHYS_HZ = 10, 200
SUB = PHYS_HZ // TICK_HZ
PHYS_DT = 1.0 / PHYS_HZ
R = mavlink
OK, TEMP, UNSUP = R.MAV_RESULT_ACCEPTED, R.MAV_RESULT_TEMPORARILY_REJECTED, R.MAV_RESULT_UNSUPPORTED
SET_MODE, ARM = R.MAV_CMD_DO_SET_MODE, R.MAV_CMD_COMPONENT_ARM_DISARM


class Rig:
    """A Px4Link and a TestVehicle on loopback sharing a fake clock (k physics steps)."""

    def __init__(self, **vehicle_kw):
        self.k = 0
        self.link = P.Px4Link("udpin:127.0.0.1:0", clock=self.clock)
        self.veh = TestVehicle(1, self.link.address, clock=self.clock, **vehicle_kw)
        self.z_log = []  # (t, true z_ned) after every physics step

    @property
    def t(self):
        return self.k * PHYS_DT

    def clock(self):
        return self.t

    def tick(self, cmd=None):
        now = self.t
        self.link.heartbeat_if_due(now)
        if cmd is not None:
            cmd(self.link, now)
        for _ in range(SUB):
            self.veh.service(self.t)
            self.veh.physics_step(PHYS_DT, now=self.t)
            self.k += 1
            self.z_log.append((self.t, float(self.veh.p[2])))
        select.select([self.link.fileno()], [], [], 0.002)
        self.link.poll(self.t)

    def run(self, seconds, cmd=None, until=None):
        for _ in range(round(seconds * TICK_HZ)):
            self.tick(cmd)
            if until is not None and until():
                return True
        return until() if until is not None else None

    def ack(self, command):
        return self.link.acks.get(command, (None,))[0]

    def do(self, send, command):
        """Send a command now, run one tick, return its ACK result."""
        self.link.acks.pop(command, None)
        assert send()
        self.tick()
        return self.ack(command)

    def fly(self, z_enu=2.0, seconds=8.0):
        """Stream hold setpoints at z_enu, OFFBOARD, arm, climb for ``seconds``."""
        self.run(0.3, hold(z_enu))
        assert self.do(lambda: self.link.request_mode(P.PX4_MAIN_MODE_OFFBOARD), SET_MODE) == OK
        self.link.hold_setpoint(z_enu=z_enu)
        assert self.do(self.link.arm, ARM) == OK
        self.run(seconds, hold(z_enu))
        assert self.veh.armed and self.veh.mode == "OFFBOARD"

    def events(self, text):
        return [(t, x) for t, x in self.veh.events if text in x]

    def close(self):
        self.link.close()
        self.veh.close()


def hold(z_enu=2.0, psi_enu=None):
    return lambda link, now: link.hold_setpoint(now, z_enu=z_enu, psi_enu=psi_enu)


@pytest.fixture
def rig():
    r = Rig()
    yield r
    r.close()


@pytest.fixture
def rig_gps():
    r = Rig(global_position=True)
    yield r
    r.close()


# -- 1. the offboard-loss action -----------------------------------------------------------------------
@pytest.mark.parametrize("act,gps,mode", [(0, False, "POSCTL"), (4, False, "LAND"), (5, False, "LAND"),
                                          (5, True, "HOLD"), (3, False, "LAND")])
def test_offboard_loss_runs_com_obl_rc_act(act, gps, mode):
    r = Rig(params={"COM_OBL_RC_ACT": act}, global_position=gps)
    try:
        r.fly(z_enu=2.0)
        assert -r.veh.p[2] == pytest.approx(2.0, abs=0.05)
        t_last = r.link.last_setpoint_t
        r.run(0.9)
        assert r.veh.mode == "OFFBOARD"  # not yet: the last setpoint is 0.9 s old
        r.run(0.2)
        assert r.veh.mode == mode
        ev = r.events("offboard loss")
        assert len(ev) == 1 and 1.0 - 1e-9 <= ev[0][0] - t_last <= 1.0 + 0.01, r.veh.events
        assert f"COM_OBL_RC_ACT {act}" in ev[0][1]
        z0 = r.veh.p[2]
        r.run(3.0)
        sink = r.veh.p[2] - z0
        if mode == "POSCTL":  # Position mode without RC: holds x, y, sinks 0.6 m/s (PX4: 1.7 m in 3 s)
            assert 1.4 < sink < 1.8 and r.veh.v[2] == pytest.approx(0.6, abs=0.01)
        elif mode == "LAND":
            assert sink == pytest.approx(2.0, abs=0.2)  # 0.7 m/s, on the ground by now
        else:
            assert abs(sink) < 0.05
        np.testing.assert_allclose(r.veh.p[:2], [0.0, 0.0], atol=0.05)
        r.run(1.2)
        assert r.link.vehicle_mode == mode
    finally:
        r.close()


# -- 2. the return to OFFBOARD --------------------------------------------------------------------------
def test_offboard_resumes_after_failsafe_but_not_after_a_command(rig_gps):
    r = rig_gps
    r.fly(z_enu=2.0)
    r.run(1.3)  # loss: default action 0, Position mode
    assert r.veh.mode == "POSCTL"
    r.tick(hold(2.0))
    t_back = r.link.last_setpoint_t
    r.run(0.1, hold(2.0))
    assert r.veh.mode == "POSCTL"  # not within 0.2 s of the stream coming back
    r.run(0.2, hold(2.0))
    assert r.veh.mode == "OFFBOARD" and r.veh.armed
    ev = r.events("offboard resumed by the autopilot")
    assert ev and 0.2 - 1e-9 <= ev[-1][0] - t_back <= 0.2 + 0.01, r.veh.events
    # a commanded mode change cancels the return
    r.run(1.3)
    assert r.veh.mode == "POSCTL"
    assert r.do(r.link.request_hold, SET_MODE) == OK and r.veh.mode == "HOLD"
    r.run(2.0, hold(2.0))
    assert r.veh.mode == "HOLD" and len(r.events("offboard resumed")) == 1
    # and a commanded Land during the failsafe, too
    assert r.do(lambda: r.link.request_mode(P.PX4_MAIN_MODE_OFFBOARD), SET_MODE) == OK
    r.run(1.3)
    assert r.veh.mode == "POSCTL"
    assert r.do(r.link.request_land, SET_MODE) == OK
    r.run(1.0, hold(2.0))
    assert r.veh.mode == "LAND"


# -- 3. the replies -------------------------------------------------------------------------------------
def test_replies_temporarily_rejected_never_denied(rig_gps):
    r, link = rig_gps, rig_gps.link
    r.run(0.3)
    assert r.veh.mode == "HOLD"
    # disarmed: OFFBOARD accepted without any setpoint
    assert r.do(lambda: link.request_mode(P.PX4_MAIN_MODE_OFFBOARD), SET_MODE) == OK
    assert r.veh.mode == "OFFBOARD" and r.veh.setpoints_received == 0
    assert r.do(link.arm, ARM) == TEMP and not r.veh.armed  # nothing to fly on
    assert r.do(lambda: link.request_mode(P.PX4_MAIN_MODE_MANUAL), SET_MODE) == TEMP
    assert r.do(lambda: link.request_mode(9, 0), SET_MODE) == TEMP  # no such mode
    assert r.do(lambda: link.request_mode(P.PX4_MAIN_MODE_AUTO, P.PX4_AUTO_SUB_MISSION), SET_MODE) == TEMP
    assert r.do(lambda: link.send_command(SET_MODE, (0, P.PX4_MAIN_MODE_OFFBOARD)), SET_MODE) == UNSUP
    # armed (in Hold, no setpoints): OFFBOARD only while offboard is available
    assert r.do(link.request_hold, SET_MODE) == OK
    assert r.do(link.arm, ARM) == OK and r.veh.armed and r.veh.mode == "HOLD"
    assert r.do(lambda: link.request_mode(P.PX4_MAIN_MODE_OFFBOARD), SET_MODE) == TEMP
    assert r.veh.mode == "HOLD"
    r.run(0.3, hold(0.0))
    link.hold_setpoint(z_enu=0.0)
    assert r.do(lambda: link.request_mode(P.PX4_MAIN_MODE_OFFBOARD), SET_MODE) == OK
    assert r.veh.mode == "OFFBOARD"
    results = {res for _, _, res in r.veh.acks_sent}
    assert R.MAV_RESULT_DENIED not in results and TEMP in results


# -- 4. availability: a fresh setpoint and the estimates it needs ----------------------------------------
def test_offboard_availability_needs_fresh_setpoints_and_valid_estimates(rig):
    r, veh, link = rig, rig.veh, rig.link
    r.run(0.3)
    assert not veh.offboard_available()
    r.tick(hold(2.0))  # z position, x/y velocity
    assert veh.offboard_available()
    r.run(0.8)
    assert veh.offboard_available()  # 0.9 s old
    r.run(0.2)
    assert not veh.offboard_available()  # 1.1 s: older than COM_OF_LOSS_T
    r.tick(hold(2.0))
    veh.set_estimate_valid(position=False)
    assert not veh.offboard_available()  # needs the position
    n_pos = link.received["LOCAL_POSITION_NED"]
    r.run(1.0, lambda lk, now: lk.send_setpoint([0.0, 0.0, 0.0], now=now))  # velocity only
    assert veh.offboard_available()
    assert link.received["LOCAL_POSITION_NED"] == n_pos  # no position sent while invalid
    veh.set_estimate_valid(position=False, velocity=False)
    assert not veh.offboard_available()
    veh.set_estimate_valid()
    r.run(0.3, hold(2.0))
    assert link.received["LOCAL_POSITION_NED"] > n_pos
    # arming in OFFBOARD needs availability
    assert r.do(lambda: link.request_mode(P.PX4_MAIN_MODE_OFFBOARD), SET_MODE) == OK
    veh.set_estimate_valid(position=False)
    link.hold_setpoint(z_enu=2.0)
    assert r.do(link.arm, ARM) == TEMP and not veh.armed
    veh.set_estimate_valid()
    link.hold_setpoint(z_enu=2.0)
    assert r.do(link.arm, ARM) == OK
    r.run(8.0, hold(2.0))
    # in flight: an invalid position estimate is an offboard loss at once, the stream still live
    t0 = r.t
    veh.set_estimate_valid(position=False)
    r.tick(hold(2.0))
    assert veh.mode == "POSCTL"
    ev = r.events("offboard loss")
    assert len(ev) == 1 and ev[0][0] - t0 <= 0.01 and "position estimate" in ev[0][1], veh.events


# -- 5. auto-disarm -------------------------------------------------------------------------------------
def test_auto_disarm_preflight_and_after_landing(rig):
    r, veh, link = rig, rig.veh, rig.link
    # armed on the ground, never asked to climb: disarmed after 1 + 10 s
    r.run(0.3, hold(0.0))
    assert r.do(lambda: link.request_mode(P.PX4_MAIN_MODE_OFFBOARD), SET_MODE) == OK
    link.hold_setpoint(z_enu=0.0)
    assert r.do(link.arm, ARM) == OK
    t_arm = veh.armed_t
    r.run(10.0 - (r.t - t_arm), hold(0.0))
    assert veh.armed and veh.landed
    r.run(1.1, hold(0.0))
    assert not veh.armed
    ev = r.events("auto-disarm")
    assert len(ev) == 1 and ev[0][0] - t_arm == pytest.approx(11.0, abs=0.01), veh.events
    # a flight, then a Land: disarmed COM_DISARM_LAND = 2 s after touchdown, not at it
    r.run(0.3, hold(2.0))
    link.hold_setpoint(z_enu=2.0)
    assert r.do(link.arm, ARM) == OK
    r.run(8.0, hold(2.0))
    assert veh.took_off and not veh.landed
    assert r.do(link.request_land, SET_MODE) == OK
    assert r.run(5.0, hold(2.0), until=lambda: veh.landed)
    t_td = veh.touchdown_t
    assert veh.armed
    r.run(1.8, hold(2.0))
    assert veh.armed and veh.mode == "LAND"
    r.run(0.3, hold(2.0))
    assert not veh.armed and veh.mode == "LAND"
    ev = r.events("landed: disarmed")
    assert len(ev) == 1 and ev[0][0] - t_td == pytest.approx(2.0, abs=0.01), veh.events


def test_touchdown_in_offboard_disarms_after_com_disarm_land():
    r = Rig(params={"COM_DISARM_LAND": 1.0})
    try:
        r.fly(z_enu=1.0, seconds=6.0)
        r.run(6.0, hold(-1.0), until=lambda: r.veh.landed)  # a setpoint below the ground
        assert r.veh.landed and r.veh.armed and r.veh.mode == "OFFBOARD"
        r.run(1.2, hold(-1.0))
        assert not r.veh.armed and r.events("landed: disarmed")
    finally:
        r.close()


# -- 6. Hold needs a global position ------------------------------------------------------------------
def test_hold_needs_global_position(rig, rig_gps):
    rig.run(1.2)
    assert rig.veh.mode == "POSCTL" and rig.link.vehicle_mode == "POSCTL"
    assert rig.link.vehicle_main_mode == P.PX4_MAIN_MODE_POSCTL == 3
    assert rig.do(rig.link.request_hold, SET_MODE) == TEMP and rig.veh.mode == "POSCTL"
    assert rig.do(rig.link.request_land, SET_MODE) == OK and rig.veh.mode == "LAND"
    rig_gps.run(1.2)
    assert rig_gps.veh.mode == "HOLD" and rig_gps.link.vehicle_mode == "HOLD"
    assert rig_gps.do(rig_gps.link.request_land, SET_MODE) == OK
    assert rig_gps.do(rig_gps.link.request_hold, SET_MODE) == OK and rig_gps.veh.mode == "HOLD"


# -- 7. takeoff: no thrust until asked to climb, spool-up, ramp ---------------------------------------------
def test_takeoff_spoolup_and_ramp(rig):
    r, veh, link = rig, rig.veh, rig.link
    r.run(0.3, hold(0.0))
    assert r.do(lambda: link.request_mode(P.PX4_MAIN_MODE_OFFBOARD), SET_MODE) == OK
    link.hold_setpoint(z_enu=0.0)
    assert r.do(link.arm, ARM) == OK
    r.run(2.0, hold(0.05))  # within 0.1 m of the ground: no takeoff
    assert veh.landed and veh.takeoff_state == "idle" and veh.p[2] == 0.0
    r.z_log.clear()
    r.tick(hold(10.0))
    t_climb = link.last_setpoint_t
    r.run(6.0, hold(10.0))
    t = np.array([a for a, _ in r.z_log])
    z = np.array([b for _, b in r.z_log])
    tau = t - t_climb
    assert np.all(z[tau <= 1.0] == 0.0)  # spool-up: no motion for 1 s
    assert z[tau > 1.3].max() < 0.0  # then it leaves the ground
    assert not veh.landed and veh.took_off
    vz_up = -np.diff(z) / PHYS_DT
    tau_v = tau[1:]
    ramp = (tau_v > 1.0) & (tau_v < 4.0)
    limit = 1.5 * (tau_v[ramp] - 1.0) / 3.0
    assert np.all(vz_up[ramp] <= limit + 0.01)  # the climb-rate limit ramps 0 -> 1.5 m/s over 3 s
    assert vz_up[ramp & (tau_v > 3.0)].max() > 1.0
    after = tau_v > 4.0
    assert vz_up[after].max() == pytest.approx(1.5, abs=0.02) and vz_up.max() <= 1.5 + 1e-6


# -- 8. yaw ignored: hold the latched yaw -------------------------------------------------------------------
def test_yaw_ignored_holds_the_latched_yaw(rig):
    r, veh = rig, rig.veh
    psi_enu = 1.0  # commanded yaw (ENU) -> NED pi/2 - 1
    r.fly(z_enu=2.0, seconds=2.0)
    r.run(6.0, hold(2.0, psi_enu))
    assert veh.yaw == pytest.approx(P.yaw_enu_to_ned(psi_enu), abs=1e-3) and math.isnan(veh.yaw_hold)
    r.run(0.5, hold(2.0, psi_enu + 1.5))  # turning ...
    turning_yaw = veh.yaw
    r.tick(hold(2.0))  # ... yaw ignored: latched here
    latched = veh.yaw_hold
    assert math.isfinite(latched) and abs(latched - turning_yaw) < 0.2
    r.run(1.0, hold(2.0))
    assert veh.yaw == pytest.approx(latched, abs=1e-3) and veh.yaw_hold == latched  # not re-latched
    veh.yaw = latched + 0.4  # a yaw disturbance: corrected back to the latched yaw
    r.run(2.0, hold(2.0))
    assert veh.yaw == pytest.approx(latched, abs=2e-3)
    r.run(0.3, hold(2.0, 0.0))  # a commanded yaw clears the latch; ignoring again re-latches
    assert math.isnan(veh.yaw_hold)
    r.tick(hold(2.0))
    assert veh.yaw_hold != latched and math.isfinite(veh.yaw_hold)


# -- 9. forced arming runs the same checks -------------------------------------------------------------------
def test_forced_arming_checks_like_normal_arming(rig):
    r, veh, link = rig, rig.veh, rig.link

    def force_arm():
        return link.arm(force=True)

    r.run(0.3)
    assert r.do(force_arm, ARM) == TEMP and not veh.armed  # POSCTL without RC
    assert r.do(lambda: link.request_mode(P.PX4_MAIN_MODE_OFFBOARD), SET_MODE) == OK
    assert r.do(force_arm, ARM) == TEMP and not veh.armed  # OFFBOARD without setpoints
    assert r.do(link.request_land, SET_MODE) == OK
    link.hold_setpoint(z_enu=2.0)
    assert r.do(force_arm, ARM) == TEMP and not veh.armed  # Land prevents arming
    assert r.do(lambda: link.request_mode(P.PX4_MAIN_MODE_OFFBOARD), SET_MODE) == OK
    link.hold_setpoint(z_enu=2.0)
    assert r.do(force_arm, ARM) == OK and veh.armed
    assert r.events("armed in OFFBOARD (forced)") and len(r.events("arming rejected")) == 3
    r.run(8.0, hold(2.0))
    link.hold_setpoint(z_enu=2.0)
    assert r.do(link.disarm, ARM) == TEMP and veh.armed  # in the air: only forced
    link.hold_setpoint(z_enu=2.0)
    assert r.do(lambda: link.disarm(force=True), ARM) == OK and not veh.armed


# -- 10. parameters over MAVLink -------------------------------------------------------------------------
def _as_int(f):
    return struct.unpack("<i", struct.pack("<f", f))[0]


def _as_float(i):
    return struct.unpack("<f", struct.pack("<i", i))[0]


def test_parameters_over_mavlink():
    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    gcs.mav = mavlink.MAVLink(gcs, srcSystem=255, srcComponent=190)
    t = [0.0]
    veh = TestVehicle(1, gcs.port.getsockname()[:2], clock=lambda: t[0], com_of_loss_t=0.8,
                      params={"COM_DISARM_PRFLT": 5.0})
    try:
        def exchange(send=None):
            if send is not None:
                send()
            t[0] += 0.01
            select.select([veh.fileno()], [], [], 0.05)
            veh.service(t[0])
            select.select([gcs.port.fileno()], [], [], 0.05)
            return [m for m in drain_messages(gcs) if m.get_type() == "PARAM_VALUE"]

        exchange()  # the vehicle's HEARTBEAT tells gcs where it is
        n = len(PARAMS)
        (m,) = exchange(lambda: gcs.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1))
        assert (m.param_id, m.param_type, m.param_count, m.param_index) == ("COM_OBL_RC_ACT", R.MAV_PARAM_TYPE_INT32,
                                                                          n, 0)
        assert _as_int(m.param_value) == 0
        # INT32 set bytewise: 4 travels as the float with the int's bits (a denormal), not 4.0
        (m,) = exchange(lambda: gcs.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", _as_float(4), R.MAV_PARAM_TYPE_INT32))
        assert _as_int(m.param_value) == 4 and m.param_value != 4.0 and veh.params["COM_OBL_RC_ACT"] == 4
        # the wrong type: answered with the unchanged value
        (m,) = exchange(lambda: gcs.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", 5.0, R.MAV_PARAM_TYPE_REAL32))
        assert _as_int(m.param_value) == 4 and m.param_type == R.MAV_PARAM_TYPE_INT32
        (m,) = exchange(lambda: gcs.mav.param_set_send(1, 0, b"COM_DISARM_LAND", 3.5, R.MAV_PARAM_TYPE_REAL32))
        assert m.param_id == "COM_DISARM_LAND" and m.param_value == 3.5 and veh.params["COM_DISARM_LAND"] == 3.5
        assert m.param_index == list(PARAMS).index("COM_DISARM_LAND")
        # by index; the constructor's overrides
        (m,) = exchange(lambda: gcs.mav.param_request_read_send(1, 1, b"", 1))
        assert m.param_id == "COM_OF_LOSS_T" and m.param_value == pytest.approx(0.8)
        (m,) = exchange(lambda: gcs.mav.param_request_read_send(1, 0, b"COM_DISARM_PRFLT", -1))
        assert m.param_value == 5.0
        for name, (ptype, default) in PARAMS.items():
            if name not in ("COM_OBL_RC_ACT", "COM_DISARM_LAND", "COM_OF_LOSS_T", "COM_DISARM_PRFLT"):
                (m,) = exchange(lambda n=name: gcs.mav.param_request_read_send(1, 1, n.encode(), -1))
                got = _as_int(m.param_value) if ptype == R.MAV_PARAM_TYPE_INT32 else m.param_value
                assert m.param_type == ptype and got == default, name
        assert veh.params["COM_RC_IN_MODE"] == 1 and veh.params["NAV_RCL_ACT"] == 2
        # silence: an unknown name, another system
        assert exchange(lambda: gcs.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)) == []
        assert exchange(lambda: gcs.mav.param_set_send(1, 1, b"NO_SUCH_PARAM", 1.0, R.MAV_PARAM_TYPE_REAL32)) == []
        assert exchange(lambda: gcs.mav.param_request_read_send(2, 1, b"COM_OBL_RC_ACT", -1)) == []
        assert exchange(lambda: gcs.mav.param_request_read_send(0, 0, b"COM_OBL_RC_ACT", -1)) == []  # as PX4
        # the values are used: COM_OF_LOSS_T = 0.8 s
        exchange(lambda: gcs.mav.set_position_target_local_ned_send(
            0, 1, 1, R.MAV_FRAME_LOCAL_NED, P.TYPE_MASK_VEL_XY_VEL_Z_NO_ACC | P.TYPE_MASK_YAW_IGNORE,
            0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
        assert veh.setpoints_received == 1
        assert veh.offboard_available(t[0] + 0.79) and not veh.offboard_available(t[0] + 0.81)
    finally:
        veh.close()
        gcs.close()
    with pytest.raises(ValueError):
        TestVehicle(1, ("127.0.0.1", 9), params={"NO_SUCH_PARAM": 1}).close()


# -- the response lag (accel_tau) ----------------------------------------------------------------------------
@pytest.mark.parametrize("tau", [0.0, 0.2])
def test_acceleration_response_lag(tau):
    """With accel_tau the realised horizontal acceleration follows the command as a first-order
    lag: after a step in the feed-forward the velocity gained in the first 0.2 s is well short
    of the lag-free 0.2 a; without it the step acts at once."""
    r = Rig(accel_tau=tau)
    try:
        r.fly(z_enu=2.0, seconds=8.0)
        a = 1.0  # m/s^2 east (ENU)
        v0 = r.veh.v.copy()
        vsp = [float(r.link.telemetry.vel_enu[0])]

        def step(link, now):  # integrated velocity setpoint with the feed-forward, as the runtime sends
            vsp[0] += a * 0.1
            link.send_setpoint([vsp[0], 0.0, 0.0], [a, 0.0], z_enu=2.0, now=now)

        r.run(0.2, step)
        dv_east = float(r.veh.v[1] - v0[1])  # NED: east is index 1
        if tau == 0.0:
            assert dv_east == pytest.approx(0.2 * a, rel=0.1), dv_east
        else:
            # first-order lag over T = 0.2 s: a pure feed-forward step would give
            # dv = a (T - tau (1 - exp(-T / tau))) = 0.126 a (0.091 a measured: the lag acts on
            # the whole command, velocity loop included): well short of the lag-free 0.2 a
            assert 0.06 * a < dv_east < 0.15 * a, dv_east
            assert r.veh.a_real[1] < r.veh.a_cmd[1]  # still behind the command
    finally:
        r.close()
