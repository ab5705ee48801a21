"""A simulated test vehicle that speaks MAVLink 2 like a PX4 multicopter, for tests and demos.

It is a test fixture and a demo, not an autopilot: it imitates the behaviour the companion
link (:mod:`circumnav_onboard.px4`) meets on a real PX4 (measured on a PX4 SITL SIH build),
with a point-mass model (:mod:`circumnav_jax.sitl.vehicle_dynamics`) and PX4's commander rules
(:mod:`circumnav_jax.sitl.vehicle_rules`). Standard library + numpy + pymavlink +
:mod:`circumnav_onboard.px4` only; of ``circumnav_jax`` it imports only those two modules.

Connection: like a SITL autopilot it sends (``udpout``) to the companion's port, and the
companion (``Px4Link`` with ``udpin``) replies to the sender's address.

What it sends (from system ``sysid``, component 1): HEARTBEAT at 1 Hz (MAV_TYPE_QUADROTOR,
MAV_AUTOPILOT_PX4, base_mode MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | SAFETY_ARMED when armed,
custom_mode = (main << 16) | (sub << 24): POSCTL 3/0, HOLD 4/3, LAND 4/6, OFFBOARD 6/0);
LOCAL_POSITION_NED (not while the position estimate is invalid, see
:meth:`~circumnav_jax.sitl.vehicle_rules.Px4Rules.set_estimate_valid`) and ATTITUDE at
``telemetry_hz`` each, or at the interval set by MAV_CMD_SET_MESSAGE_INTERVAL; a
COMMAND_ACK for every COMMAND_LONG / COMMAND_INT addressed to it (target system = sysid,
target component 1 or 0; others are ignored and counted); PARAM_VALUE answers.

Modes and rules (PX4's; the details in :mod:`circumnav_jax.sitl.vehicle_rules`):

- It starts landed (at rest, on the ground z_ned = position_ned[2]), disarmed, in "HOLD"
  (AUTO/LOITER) with ``global_position`` (GPS), else in "POSCTL" (indoors, VIO only).
- SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED, addressed to it or broadcast, at
  least one of position/velocity/acceleration used, FORCE_SET clear) is stored and its
  arrival time noted in any mode, but only acted on in OFFBOARD. Ignored fields (type_mask
  bit set) and NaN fields are "not set". An ignored (or NaN) yaw means "hold the current
  yaw": the yaw when the first such setpoint arrives (after a yaw-commanding one, or at
  first) is latched (``yaw_hold``) and held.
- Offboard is available while the last setpoint is younger than COM_OF_LOSS_T and the
  estimates its fields need are valid. Armed in OFFBOARD, losing it runs the COM_OBL_RC_ACT
  action (0 Position mode "POSCTL", sinking 0.6 m/s without RC; 4 "LAND"; 5 "HOLD", or
  "LAND" without a global position; others "LAND"); when offboard is available again for
  0.2 s it returns to OFFBOARD by itself, unless a mode was commanded meanwhile.
- DO_SET_MODE / MAV_CMD_NAV_LAND / MAV_CMD_COMPONENT_ARM_DISARM: OFFBOARD accepted while
  disarmed, armed only while offboard is available; Hold only with a global position; Land
  any time; arming in OFFBOARD (available) or Hold; forced arming checks the same; refusals
  are TEMPORARILY_REJECTED (never DENIED), without the custom-mode flag UNSUPPORTED.
- Takeoff: armed on the ground there is no thrust until the setpoint asks to climb, then
  1 s spool-up and a 3 s ramp of the climb-rate limit (to 1.5 m/s).
- Auto-disarm: 11 s after arming without takeoff (COM_SPOOLUP_TIME + COM_DISARM_PRFLT),
  COM_DISARM_LAND (2 s) after a touchdown (in LAND or any mode; the mode stays).
- LAND descends at 0.7 m/s holding the horizontal position where it began.
- Parameters: PARAM_SET and PARAM_REQUEST_READ (by name, or by index >= 0) addressed to it
  (component 1 or 0) are answered with PARAM_VALUE (param_count = the number of known
  parameters, param_index its index; INT32 values bytewise) for the parameters of
  :data:`~circumnav_jax.sitl.vehicle_rules.PARAMS`, and PARAM_REQUEST_LIST with all of them;
  unknown names get no answer; a PARAM_SET of the wrong type gets the unchanged value.
  The constructor's ``params`` overrides defaults (``com_of_loss_t`` sets COM_OF_LOSS_T).
- MAV_CMD_SET_MESSAGE_INTERVAL for LOCAL_POSITION_NED / ATTITUDE / HEARTBEAT: param2 > 0
  the interval (us), 0 the default, -1 off; ACCEPTED; for other messages UNSUPPORTED.
  Other commands: UNSUPPORTED.
- :meth:`TestVehicle.streaming` (>= 2 Hz unbroken for >= 1 s, still live) is informational
  only; no rule uses it any more.

Physics (:meth:`TestVehicle.physics_step`), takeoff and VIO drift: the point-mass model of
:class:`circumnav_jax.sitl.vehicle_dynamics.PointMassVehicle` (its module docstring), which
:class:`TestVehicle` extends with the commander rules and the MAVLink side.

``fail()`` simulates a crash: from then on the vehicle sends nothing, discards its input
and stops moving.

Demo: ``python -m circumnav_jax.sitl.test_vehicle --port 14540 [--sysid 1] [--duration S]``
services and integrates at 200 Hz in real time, sending to 127.0.0.1:port.

Time is injectable: ``service(now)`` takes the time (seconds), defaulting to ``clock()``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import signal
import sys
import time
from collections import Counter
from collections.abc import Callable

import numpy as np

from circumnav_jax.sitl.vehicle_dynamics import GRAVITY
from circumnav_jax.sitl.vehicle_rules import Px4Rules
from circumnav_onboard.px4 import (
    PX4_AUTO_SUB_LAND,
    PX4_AUTO_SUB_LOITER,
    PX4_MAIN_MODE_AUTO,
    PX4_MAIN_MODE_OFFBOARD,
    PX4_MAIN_MODE_POSCTL,
    drain_messages,
    encode_custom_mode,
    mavlink,
    mavutil,
)

__all__ = ["TestVehicle", "main"]

_MODES = {"HOLD": (PX4_MAIN_MODE_AUTO, PX4_AUTO_SUB_LOITER), "LAND": (PX4_MAIN_MODE_AUTO, PX4_AUTO_SUB_LAND),
          "OFFBOARD": (PX4_MAIN_MODE_OFFBOARD, 0), "POSCTL": (PX4_MAIN_MODE_POSCTL, 0)}
STREAM_GAP_S = 0.5  # a gap longer than this breaks the (informational) proof-of-life stream
STREAM_MIN_S = 1.0  # ... which must have lasted this long

_TM = mavlink  # short alias for the type_mask bits
_POS_BITS = (_TM.POSITION_TARGET_TYPEMASK_X_IGNORE, _TM.POSITION_TARGET_TYPEMASK_Y_IGNORE,
             _TM.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_VEL_BITS = (_TM.POSITION_TARGET_TYPEMASK_VX_IGNORE, _TM.POSITION_TARGET_TYPEMASK_VY_IGNORE,
             _TM.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_ACC_BITS = (_TM.POSITION_TARGET_TYPEMASK_AX_IGNORE, _TM.POSITION_TARGET_TYPEMASK_AY_IGNORE,
             _TM.POSITION_TARGET_TYPEMASK_AZ_IGNORE)


def _field(value: float, ignored: bool) -> float:
    value = float(value)
    return math.nan if ignored or not math.isfinite(value) else value


def _param_id(m) -> str:
    pid = m.param_id
    pid = pid.decode("ascii", "replace") if isinstance(pid, (bytes, bytearray)) else str(pid)
    return pid.rstrip("\x00")


class TestVehicle(Px4Rules):
    """A point-mass multicopter speaking MAVLink 2 (see the module docstring).

    Args:
      sysid: its system id (component 1).
      remote: (host, port) of the companion to send to.
      position_ned: where it stands (m, NED); position_ned[2] is the ground height.
      yaw_ned: its initial heading (rad, NED).
      vio_sigma: std of the reported position's random-walk drift per 0.1 s (m, x and y).
      seed: seed of the drift's numpy Generator.
      com_of_loss_t: the parameter COM_OF_LOSS_T (s): the setpoint age at which offboard is lost.
      telemetry_hz: default rate of LOCAL_POSITION_NED and of ATTITUDE.
      kv, kp: velocity and position loop gains (1/s); a_max: acceleration limit (m/s^2).
      clock: the clock (s) used when ``now`` is not passed.
      global_position: a global position (GPS) exists: Hold can run (the initial mode is
        then "HOLD", else "POSCTL").
      params: {name: value} overriding the parameter defaults (names of
        :data:`circumnav_jax.sitl.vehicle_rules.PARAMS`; unknown names raise ValueError).
    """

    __test__ = False  # not a pytest test class, despite its name

    def __init__(self, sysid: int = 1, remote: tuple[str, int] = ("127.0.0.1", 14540), *,
                 position_ned=(0.0, 0.0, 0.0), yaw_ned: float = 0.0, vio_sigma: float = 0.0,
                 seed: int = 0, com_of_loss_t: float = 1.0, telemetry_hz: float = 50.0,
                 kv: float = 2.0, kp: float = 1.0, a_max: float = 5.0, accel_tau: float = 0.0,
                 clock: Callable[[], float] = time.monotonic, global_position: bool = False,
                 params: dict | None = None):
        self.sysid = int(sysid)
        self.compid = 1
        self.remote = (str(remote[0]), int(remote[1]))
        self.clock = clock
        super().__init__(position_ned, yaw_ned, vio_sigma, seed, kv, kp, a_max, accel_tau)
        self._init_rules(global_position=global_position, params=params, com_of_loss_t=com_of_loss_t)
        self.conn = mavutil.mavlink_connection(f"udpout:{self.remote[0]}:{self.remote[1]}",
                                               source_system=self.sysid, source_component=self.compid)
        self.conn.mav = mavlink.MAVLink(self.conn, srcSystem=self.sysid, srcComponent=self.compid)
        self.conn.mav.robust_parsing = True
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        self.conn.first_byte = False
        self.default_period = 1.0 / float(telemetry_hz)
        self.setpoints_received = 0
        self.last_setpoint_type_mask: int | None = None
        self._sp_stream_start: float | None = None
        self.params_sent: list[tuple[float, str]] = []  # (t, name) of each PARAM_VALUE

        self.acks_sent: list[tuple[float, int, int]] = []  # (t, command, result)
        self.sent: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        t0 = float(self.clock())
        self._t_boot = t0
        self._t_last = t0
        self._period = {"HEARTBEAT": 1.0, "LOCAL_POSITION_NED": self.default_period,
                        "ATTITUDE": self.default_period}
        self._next_due = {k: -math.inf for k in self._period}

    # -- lifecycle -------------------------------------------------------------------------
    def fileno(self) -> int:
        port = getattr(self.conn, "port", None)
        return port.fileno() if hasattr(port, "fileno") else int(self.conn.fd)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.conn.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _now(self, now):
        return float(self.clock() if now is None else now)

    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(*_MODES[self.mode])

    def fail(self, now: float | None = None) -> None:
        """Simulated crash: send nothing, ignore input, stop moving, from now on."""
        self.crashed = True
        self.v[:] = 0.0
        self._event(self._now(now), "crash (simulated failure): silent from now on")

    def streaming(self, now: float | None = None) -> bool:
        """Proof of life: an unbroken (gaps <= 0.5 s) setpoint stream for >= 1 s, still live."""
        now = self._now(now)
        return (self._sp_last_t is not None and now - self._sp_last_t <= STREAM_GAP_S
                and now - self._sp_stream_start >= STREAM_MIN_S)

    # -- service: receive, failsafes, send ---------------------------------------------------
    def service(self, now: float | None = None, max_messages: int = 1000) -> None:
        """Handle every received message, apply the failsafes, send what is due. Never raises."""
        now = self._now(now)
        self._t_last = now
        for m in drain_messages(self.conn, max_messages, self.ignored):
            if self.crashed:
                continue
            try:
                self._handle(m, now)
            except Exception:  # noqa: BLE001
                self.ignored["malformed"] += 1
        if self.crashed:
            return
        self._commander(now)
        for name in ("HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE"):
            period = self._period[name]
            if period is None or now < self._next_due[name]:
                continue
            nxt = self._next_due[name] + period
            self._next_due[name] = nxt if nxt > now else now + period
            if name == "LOCAL_POSITION_NED" and not self.position_valid:
                continue
            try:
                self._send_message(name, now)
                self.sent[name] += 1
            except Exception:  # noqa: BLE001
                self.ignored["send_error"] += 1

    def _boot_ms(self, now):
        return int(max(0.0, now - self._t_boot) * 1000.0) & 0xFFFFFFFF

    def _send_message(self, name, now):
        mav = self.conn.mav
        if name == "HEARTBEAT":
            base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if self.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
            mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, base,
                               self.custom_mode, status)
        elif name == "LOCAL_POSITION_NED":
            x, y, z = self.p[0] + self.drift[0], self.p[1] + self.drift[1], self.p[2]
            mav.local_position_ned_send(self._boot_ms(now), x, y, z, *self.v)
        elif name == "ATTITUDE":
            # small-angle tilt from the commanded horizontal acceleration, in the body frame
            c, s = math.cos(self.yaw), math.sin(self.yaw)
            a_fwd = c * self.a_cmd[0] + s * self.a_cmd[1]
            a_right = -s * self.a_cmd[0] + c * self.a_cmd[1]
            pitch, roll = math.atan2(-a_fwd, GRAVITY), math.atan2(a_right, GRAVITY)
            mav.attitude_send(self._boot_ms(now), roll, pitch, self.yaw, 0.0, 0.0, self.yaw_rate)

    def _ack(self, command, result, m, now):
        try:
            self.conn.mav.command_ack_send(int(command), int(result), 0, 0,
                                           m.get_srcSystem(), m.get_srcComponent())
            self.acks_sent.append((now, int(command), int(result)))
        except Exception:  # noqa: BLE001
            self.ignored["send_error"] += 1

    def _send_param(self, name, now):
        try:
            self.conn.mav.param_value_send(*self.param_value_args(name))
            self.params_sent.append((now, name))
        except Exception:  # noqa: BLE001
            self.ignored["send_error"] += 1

    def _handle_param(self, m, now):
        mtype = m.get_type()
        if int(m.target_system) != self.sysid or int(m.target_component) not in (0, self.compid):
            self.ignored["param_not_for_us"] += 1
            return
        if mtype == "PARAM_REQUEST_LIST":
            names = list(self.params)
        elif mtype == "PARAM_SET":
            names = [self.param_set(_param_id(m), float(m.param_value), int(m.param_type), now)]
        else:
            names = [self.param_read(_param_id(m), int(m.param_index))]
        for name in names:
            if name is None:
                self.ignored["param_unknown"] += 1
            else:
                self._send_param(name, now)

    def _handle(self, m, now):
        mtype = m.get_type()
        if mtype == "SET_POSITION_TARGET_LOCAL_NED":
            self._handle_setpoint(m, now)
        elif mtype in ("PARAM_SET", "PARAM_REQUEST_READ", "PARAM_REQUEST_LIST"):
            self._handle_param(m, now)
        elif mtype in ("COMMAND_LONG", "COMMAND_INT"):
            if int(m.target_system) != self.sysid or int(m.target_component) not in (0, self.compid):
                self.ignored["command_not_for_us"] += 1
                return
            self._ack(m.command, self._command(m, now), m, now)
        else:
            self.ignored[mtype] += 1

    def _handle_setpoint(self, m, now):
        if int(m.target_system) not in (0, self.sysid) or int(m.target_component) not in (0, self.compid):
            self.ignored["setpoint_not_for_us"] += 1
            return
        if int(m.coordinate_frame) != mavlink.MAV_FRAME_LOCAL_NED:
            self.ignored["setpoint_frame"] += 1
            return
        tm = int(m.type_mask)
        pos = np.array([_field(v, tm & b) for v, b in zip((m.x, m.y, m.z), _POS_BITS)])
        vel = np.array([_field(v, tm & b) for v, b in zip((m.vx, m.vy, m.vz), _VEL_BITS)])
        acc = np.array([_field(v, tm & b) for v, b in zip((m.afx, m.afy, m.afz), _ACC_BITS)])
        used = np.isfinite(pos).any() or np.isfinite(vel).any() or np.isfinite(acc).any()
        if not used or (np.isfinite(acc).any() and tm & mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET):
            self.ignored["setpoint_invalid"] += 1
            return
        self.sp_pos, self.sp_vel, self.sp_acc = pos, vel, acc
        self.sp_yaw = _field(m.yaw, tm & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
        if math.isfinite(self.sp_yaw):
            self.yaw_hold = math.nan
        elif not math.isfinite(self.yaw_hold):
            self.yaw_hold = self.yaw  # hold the yaw of this moment
        self.last_setpoint_type_mask = tm
        self.setpoints_received += 1
        if self._sp_last_t is None or now - self._sp_last_t > STREAM_GAP_S:
            self._sp_stream_start = now
        self._sp_last_t = now

    def _command(self, m, now) -> int:
        result = self._rules_command(m, now)
        if result is not None:
            return result
        cmd = int(m.command)
        R = mavlink
        if cmd == R.MAV_CMD_SET_MESSAGE_INTERVAL:
            names = {R.MAVLINK_MSG_ID_LOCAL_POSITION_NED: "LOCAL_POSITION_NED",
                     R.MAVLINK_MSG_ID_ATTITUDE: "ATTITUDE", R.MAVLINK_MSG_ID_HEARTBEAT: "HEARTBEAT"}
            name = names.get(round(m.param1))
            interval = float(m.param2)
            if name is None or not math.isfinite(interval):
                return R.MAV_RESULT_UNSUPPORTED
            if interval < 0:
                period = None
            elif interval == 0:
                period = 1.0 if name == "HEARTBEAT" else self.default_period
            else:
                period = interval * 1e-6
            self._period[name] = period
            self._next_due[name] = now if period is not None else math.inf
            return R.MAV_RESULT_ACCEPTED
        return R.MAV_RESULT_UNSUPPORTED


def main(argv=None) -> int:
    """The demo: a test vehicle sending to 127.0.0.1:port, serviced and integrated at 200 Hz."""
    ap = argparse.ArgumentParser(prog="python -m circumnav_jax.sitl.test_vehicle",
                                 description="A simulated MAVLink test vehicle (a test fixture and demo).")
    ap.add_argument("--port", type=int, default=14540, help="the companion's UDP port on 127.0.0.1")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--duration", type=float, default=None, help="seconds to run (default: until Ctrl-C)")
    ap.add_argument("--vio-sigma", type=float, default=0.0)
    ap.add_argument("--rate", type=float, default=200.0, help="service and physics rate (Hz)")
    args = ap.parse_args(argv)
    dt = 1.0 / args.rate
    veh = TestVehicle(args.sysid, (args.host, args.port), vio_sigma=args.vio_sigma)
    t0 = time.monotonic()
    t_next = t0
    shown = 0
    print(f"test vehicle sysid {args.sysid} -> {args.host}:{args.port} ({args.rate:g} Hz)", flush=True)

    def stop(signum, frame):  # SIGINT or SIGTERM: print the final state and exit
        raise KeyboardInterrupt

    # installed explicitly: a process started as a background job of a non-interactive shell
    # inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        while args.duration is None or time.monotonic() - t0 < args.duration:
            now = time.monotonic()
            veh.service(now)
            veh.physics_step(dt, now=now)
            for t, text in veh.events[shown:]:
                print(f"[{t - t0:7.3f}] {text}", flush=True)
            shown = len(veh.events)
            t_next += dt
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                t_next = time.monotonic()  # fell behind: do not try to catch up
    except KeyboardInterrupt:
        pass
    finally:
        p, _, yaw = veh.truth
        print(f"final: mode {veh.mode} armed {veh.armed} pos_ned {np.round(p, 3).tolist()} "
              f"yaw_ned {yaw:.3f}", flush=True)
        veh.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
