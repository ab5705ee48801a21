"""The companion computer's MAVLink 2 link to its PX4 autopilot (common dialect), over UDP/serial.

Standard library + numpy + pymavlink only; never imports ``circumnav_jax``.

Frames. The runtime works in ENU (x east, y north, z up; yaw psi measured from east,
counter-clockwise); PX4 works in NED (x north, y east, z down; yaw measured from north,
clockwise). This module is the only place that converts (:func:`ned_to_enu`,
:func:`enu_to_ned`, :func:`yaw_ned_to_enu`, :func:`yaw_enu_to_ned`)::

    x_enu = y_ned,  y_enu = x_ned,  z_enu = -z_ned,  psi_enu = wrap(pi/2 - yaw_ned)

(the position map is its own inverse; so is the yaw map, up to the wrap to [-pi, pi)).

What is exchanged (:class:`Px4Link`):

- received: HEARTBEAT of the autopilot (PX4 custom mode, armed flag), LOCAL_POSITION_NED
  (or ODOMETRY) and ATTITUDE -> ``link.telemetry`` (ENU), COMMAND_ACK -> ``link.acks``.
  Only messages from the autopilot (``target_system``/``target_component``) are used.
- sent: our HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID),
  SET_POSITION_TARGET_LOCAL_NED setpoints (MAV_FRAME_LOCAL_NED, see below), and
  COMMAND_LONG: MAV_CMD_SET_MESSAGE_INTERVAL (param1 message id, param2 interval in us),
  MAV_CMD_DO_SET_MODE (param1 MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 PX4 main mode,
  param3 PX4 sub mode) and MAV_CMD_COMPONENT_ARM_DISARM (param1 1 arm / 0 disarm,
  param2 21196 to force).

PX4 custom modes. PX4 packs its mode into HEARTBEAT.custom_mode as
``(main << 16) | (sub << 24)`` (:func:`encode_custom_mode`, :func:`decode_custom_mode`);
the main modes are MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4, ACRO 5, OFFBOARD 6, STABILIZED 7
and the AUTO sub modes READY 1, TAKEOFF 2, LOITER 3 ("Hold"), MISSION 4, RTL 5, LAND 6.

Setpoint type_mask. A set bit means "ignore this field"; the masks used here
(``TYPE_MASK_*``) command, per axis:

- x, y (north, east): velocity (vx, vy) plus acceleration feed-forward (afx, afy), never
  position. (The formation controller outputs an acceleration u over its 0.1 s period;
  the runtime sends v_sp = v_now + u dt with a_ff = u. This module sends what it is given.)
- z: a position setpoint when ``z_enu`` is given (``TYPE_MASK_VEL_ACC_XY_POS_Z``), else
  a vertical velocity vz (``TYPE_MASK_VEL_ACC_XY_VEL_Z``); afz is always ignored.
- yaw: the yaw angle when ``psi_enu`` is given, else ignored (``TYPE_MASK_YAW_IGNORE``
  added); the yaw rate is always ignored; FORCE_SET is never set (PX4 rejects it).
- without an acceleration, the afx/afy bits are set as well (``*_NO_ACC`` masks).

Why per-axis masks (z position with x, y velocity) are safe on PX4 v1.14+ (checked in
PX4-Autopilot's source): ``MavlinkReceiver::handle_message_set_position_target_local_ned``
(src/modules/mavlink/mavlink_receiver.cpp) maps every field independently for
MAV_FRAME_LOCAL_NED, ``position[i] = (type_mask & X/Y/Z_IGNORE) ? NAN : value`` (the same
for velocity and acceleration), into ``trajectory_setpoint``; ``offboard_control_mode``
gets position/velocity/acceleration = "not all NaN" and only FORCE_SET is rejected. The
multicopter ``PositionControl`` (src/modules/mc_pos_control/PositionControl/
PositionControl.cpp) then works per axis: ``_inputValid()`` needs every axis to have some
setpoint (position, velocity or acceleration) and the x/y components of each to come in
pairs (both set or both NaN), which these masks satisfy, and ``_positionControl`` /
``_velocityControl`` add the P terms with ``ControlMath::addIfNotNanVector3f`` so the z
position loop feeds the z velocity loop while x, y track the velocity setpoint with the
acceleration as feed-forward. So no fallback (velocity-only with an altitude P term in
the caller) is needed; it remains available: leave ``z_enu`` None and pass vz in v_enu.

Offboard entry (:class:`OffboardHandshake`). PX4 (docs "Offboard Mode", v1.14) only
switches to OFFBOARD after a setpoint stream of >= 2 Hz has been received for more than
a second, and leaves it (failsafe after COM_OF_LOSS_T) when the stream stops. The
caller therefore streams setpoints at its loop rate all the time; the handshake waits
stream_s (1.5 s by default: a margin over PX4's 1 s), requests OFFBOARD until the
HEARTBEAT shows it, then arms until COMMAND_ACK ACCEPTED and the armed flag in the
HEARTBEAT.

Robustness: :meth:`Px4Link.poll` never raises on malformed or unexpected input; what it
ignores is counted in ``link.dropped`` (by reason: bad_data, truncated, empty,
other_source, non_finite, ack_not_for_us, malformed, recv_error, ...) and
``link.ignored`` (well-formed messages it does not use, by type). Over UDP each datagram
is parsed on its own (:func:`drain_messages`). :meth:`Px4Link.send_setpoint` never sends
a non-finite (or float32-overflowing) value: it returns False and counts
``refused_non_finite``.

Time is injectable: every method that needs the time takes ``now`` (seconds), defaulting
to the link's ``clock()`` (``time.monotonic`` unless given), so tests are deterministic.
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Callable

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 framing

import numpy as np  # noqa: E402
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

__all__ = [
    "mavlink", "ned_to_enu", "enu_to_ned", "yaw_ned_to_enu", "yaw_enu_to_ned", "wrap_pi",
    "encode_custom_mode", "decode_custom_mode", "mode_name",
    "PX4_MAIN_MODE_MANUAL", "PX4_MAIN_MODE_ALTCTL", "PX4_MAIN_MODE_POSCTL", "PX4_MAIN_MODE_AUTO",
    "PX4_MAIN_MODE_ACRO", "PX4_MAIN_MODE_OFFBOARD", "PX4_MAIN_MODE_STABILIZED",
    "PX4_AUTO_SUB_READY", "PX4_AUTO_SUB_TAKEOFF", "PX4_AUTO_SUB_LOITER", "PX4_AUTO_SUB_MISSION",
    "PX4_AUTO_SUB_RTL", "PX4_AUTO_SUB_LAND",
    "TYPE_MASK_VEL_ACC_XY_POS_Z", "TYPE_MASK_VEL_ACC_XY_VEL_Z", "TYPE_MASK_VEL_XY_POS_Z_NO_ACC",
    "TYPE_MASK_VEL_XY_VEL_Z_NO_ACC", "TYPE_MASK_YAW_IGNORE", "type_mask_for",
    "ARM_FORCE_MAGIC", "STREAM_GAP_S", "Telemetry", "Px4Link", "OffboardHandshake", "drain_messages",
]

# -- PX4 custom modes (src/modules/commander/px4_custom_mode.h) ---------------------------
PX4_MAIN_MODE_MANUAL = 1
PX4_MAIN_MODE_ALTCTL = 2
PX4_MAIN_MODE_POSCTL = 3
PX4_MAIN_MODE_AUTO = 4
PX4_MAIN_MODE_ACRO = 5
PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODE_STABILIZED = 7

PX4_AUTO_SUB_READY = 1
PX4_AUTO_SUB_TAKEOFF = 2
PX4_AUTO_SUB_LOITER = 3  # "Hold"
PX4_AUTO_SUB_MISSION = 4
PX4_AUTO_SUB_RTL = 5
PX4_AUTO_SUB_LAND = 6

_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
_AUTO_NAMES = {1: "READY", 2: "TAKEOFF", 3: "HOLD", 4: "MISSION", 5: "RTL", 6: "LAND"}

ARM_FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: force (skip checks)
STREAM_GAP_S = 0.5  # a setpoint gap longer than this restarts the stream (PX4 needs >= 2 Hz)

# -- type masks (bit set = field ignored) ---------------------------------------------------
_X, _Y, _Z = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE,
              mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_VZ = mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
_AX, _AY, _AZ = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE,
                 mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
TYPE_MASK_YAW_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
_YAW_RATE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

#: vx, vy + afx, afy feed-forward, z position, yaw angle (2339); add TYPE_MASK_YAW_IGNORE
#: when no yaw is commanded.
TYPE_MASK_VEL_ACC_XY_POS_Z = _X | _Y | _VZ | _AZ | _YAW_RATE
#: vx, vy + afx, afy feed-forward, vz, yaw angle (2311).
TYPE_MASK_VEL_ACC_XY_VEL_Z = _X | _Y | _Z | _AZ | _YAW_RATE
#: as above without the acceleration feed-forward.
TYPE_MASK_VEL_XY_POS_Z_NO_ACC = TYPE_MASK_VEL_ACC_XY_POS_Z | _AX | _AY
TYPE_MASK_VEL_XY_VEL_Z_NO_ACC = TYPE_MASK_VEL_ACC_XY_VEL_Z | _AX | _AY


def type_mask_for(*, z_position: bool, acceleration: bool, yaw: bool) -> int:
    """The type_mask :meth:`Px4Link.send_setpoint` uses for this combination."""
    if z_position:
        m = TYPE_MASK_VEL_ACC_XY_POS_Z if acceleration else TYPE_MASK_VEL_XY_POS_Z_NO_ACC
    else:
        m = TYPE_MASK_VEL_ACC_XY_VEL_Z if acceleration else TYPE_MASK_VEL_XY_VEL_Z_NO_ACC
    return m if yaw else m | TYPE_MASK_YAW_IGNORE


# -- frames -----------------------------------------------------------------------------------
def wrap_pi(a):
    """Angle(s) wrapped to [-pi, pi)."""
    if np.ndim(a):
        return (np.asarray(a, dtype=np.float64) + math.pi) % (2.0 * math.pi) - math.pi
    return (float(a) + math.pi) % (2.0 * math.pi) - math.pi


def ned_to_enu(v) -> np.ndarray:
    """(..., 3) NED -> ENU: (y, x, -z); a (..., 2) horizontal vector is just swapped."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1] == 3:
        return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)
    if v.shape[-1] == 2:
        return v[..., ::-1].copy()
    raise ValueError(f"expected a last dimension of 2 or 3, got shape {v.shape}")


def enu_to_ned(v) -> np.ndarray:
    """(..., 3) ENU -> NED: (y, x, -z) (the same map: it is its own inverse)."""
    return ned_to_enu(v)


def yaw_ned_to_enu(y):
    """PX4 yaw (from north, clockwise) -> psi (from east, counter-clockwise), in [-pi, pi)."""
    return wrap_pi(math.pi / 2 - (np.asarray(y, dtype=np.float64) if np.ndim(y) else float(y)))


def yaw_enu_to_ned(p):
    """psi (from east, counter-clockwise) -> PX4 yaw (from north, clockwise), in [-pi, pi)."""
    return yaw_ned_to_enu(p)


# -- custom mode ------------------------------------------------------------------------------
def encode_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: (main << 16) | (sub << 24)."""
    return ((int(main) & 0xFF) << 16) | ((int(sub) & 0xFF) << 24)


def decode_custom_mode(cm: int) -> tuple[int, int]:
    """(main, sub) from PX4's HEARTBEAT custom_mode."""
    cm = int(cm) & 0xFFFFFFFF
    return (cm >> 16) & 0xFF, (cm >> 24) & 0xFF


def mode_name(main: int | None, sub: int | None = 0) -> str:
    """A readable name: "OFFBOARD", "HOLD" (AUTO/LOITER), "LAND", "POSCTL", ...; "UNKNOWN"."""
    if main == PX4_MAIN_MODE_AUTO:
        return _AUTO_NAMES.get(sub, f"AUTO_{sub}")
    return _MAIN_NAMES.get(main, "UNKNOWN" if main is None else f"MODE_{main}")


# -- telemetry --------------------------------------------------------------------------------
def _nan3():
    return np.full(3, np.nan)


@dataclass
class Telemetry:
    """The latest vehicle state, in ENU. Times are local receive times (the link's clock);
    -inf until the first message."""

    pos_enu: np.ndarray = field(default_factory=_nan3)
    vel_enu: np.ndarray = field(default_factory=_nan3)
    psi_enu: float = math.nan
    yaw_rate: float = math.nan  # d psi_enu / dt (rad/s, counter-clockwise positive)
    t_pos: float = -math.inf  # last LOCAL_POSITION_NED or ODOMETRY
    t_att: float = -math.inf  # last ATTITUDE
    time_boot_ms_pos: int = 0  # the autopilot's timestamp of the last position
    time_boot_ms_att: int = 0


_F32_MAX = float(np.finfo(np.float32).max)


def _finite_f32(x: float) -> bool:
    return math.isfinite(x) and abs(x) <= _F32_MAX


def _quat_to_dcm(q) -> np.ndarray:
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 0 and math.isfinite(n)):
        raise ValueError("bad quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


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


_BAD_ACK = (mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_FAILED, mavlink.MAV_RESULT_UNSUPPORTED)


class Px4Link:
    """The companion computer's end of the MAVLink link to PX4.

    Args:
      url: a pymavlink connection string; the default listens on UDP 14540 as PX4's
        offboard MAVLink instance sends to (``udpin:127.0.0.1:0`` picks a free port, see
        ``address``). Replies go to whoever sent to us.
      sysid, compid: our own ids (companions use the vehicle's system id and
        MAV_COMP_ID_ONBOARD_COMPUTER).
      target_system, target_component: the autopilot's ids; only its messages are used.
      clock: the local clock (seconds), used when ``now`` is not passed.
    """

    def __init__(self, url: str = "udpin:127.0.0.1:14540", *, sysid: int = 1,
                 compid: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER, target_system: int = 1,
                 target_component: int = 1, clock: Callable[[], float] = time.monotonic):
        self.url = url
        self.sysid, self.compid = int(sysid), int(compid)
        self.target_system, self.target_component = int(target_system), int(target_component)
        self.clock = clock
        self.conn = mavutil.mavlink_connection(url, source_system=self.sysid,
                                               source_component=self.compid)
        # Use the common MAVLink 2 dialect whatever pymavlink's global dialect is (it is a
        # process-wide setting other code may change); never auto-switch protocol versions.
        self.conn.mav = mavlink.MAVLink(self.conn, srcSystem=self.sysid, srcComponent=self.compid)
        self.conn.mav.robust_parsing = True
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        self.conn.first_byte = False
        self._t0 = float(self.clock())  # time_boot_ms origin of what we send

        self.telemetry = Telemetry()
        self.vehicle_custom_mode: int | None = None
        self.vehicle_main_mode: int | None = None
        self.vehicle_sub_mode: int | None = None
        self.vehicle_base_mode: int | None = None
        self.vehicle_system_status: int | None = None
        self.armed = False
        self.t_heartbeat = -math.inf
        self.acks: dict[int, tuple[int, float]] = {}  # command id -> (result, receive time)
        self.ack_log: deque[tuple[float, int, int]] = deque(maxlen=256)  # (t, command, result)
        self.received: Counter[str] = Counter()  # accepted messages by type
        self.ignored: Counter[str] = Counter()  # well-formed but unused, by type
        self.dropped: Counter[str] = Counter()  # rejected, by reason
        self.refused_non_finite = 0
        self.refused_bad_input = 0
        self.send_errors = 0
        self.no_peer = 0
        self.setpoints_sent = 0
        self.commands_sent: Counter[int] = Counter()
        self.first_setpoint_t: float | None = None
        self.last_setpoint_t: float | None = None
        self.stream_start_t: float | None = None  # start of the current unbroken stream
        self._last_hb_sent = -math.inf

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def address(self) -> tuple[str, int] | None:
        """The local (host, port) of a UDP connection, else None."""
        port = getattr(self.conn, "port", None)
        try:
            return port.getsockname()[:2]
        except Exception:  # noqa: BLE001 - a serial port or a closed socket
            return None

    def fileno(self) -> int:
        port = getattr(self.conn, "port", None)
        return port.fileno() if hasattr(port, "fileno") else int(self.conn.fd)

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # noqa: BLE001 - closing twice
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _now(self, now):
        return float(self.clock() if now is None else now)

    def _boot_ms(self, now: float) -> int:
        return int(max(0.0, now - self._t0) * 1000.0) & 0xFFFFFFFF

    def _has_peer(self) -> bool:
        if getattr(self.conn, "udp_server", False) and not getattr(self.conn, "clients", None):
            self.no_peer += 1  # udpin: nobody has spoken to us yet, so nowhere to send
            return False
        return True

    def _send(self, fn, *args) -> bool:
        if not self._has_peer():
            return False
        try:
            fn(*args)
        except Exception:  # noqa: BLE001 - socket or encoding trouble: count, never raise
            self.send_errors += 1
            return False
        return True

    # -- receiving -------------------------------------------------------------------------
    def poll(self, now: float | None = None, max_messages: int = 1000) -> int:
        """Read everything pending without blocking and update the state; the number of
        messages used. Never raises."""
        now = self._now(now)
        used = 0
        for m in drain_messages(self.conn, max_messages, self.dropped):
            try:
                used += self._handle(m, now)
            except Exception:  # noqa: BLE001 - a message with unexpected contents
                self.dropped["malformed"] += 1
        return used

    def handle_message(self, m, now: float | None = None) -> bool:
        """Apply one decoded pymavlink message (as poll does); True if it was used."""
        try:
            return bool(self._handle(m, self._now(now)))
        except Exception:  # noqa: BLE001
            self.dropped["malformed"] += 1
            return False

    def _handle(self, m, now: float) -> int:
        mtype = m.get_type()
        if mtype == "BAD_DATA":
            self.dropped["bad_data"] += 1
            return 0
        if (m.get_srcSystem(), m.get_srcComponent()) != (self.target_system, self.target_component):
            self.dropped["other_source"] += 1
            return 0
        if mtype == "HEARTBEAT":
            base, cm = int(m.base_mode), int(m.custom_mode)
            self.vehicle_base_mode = base
            self.vehicle_custom_mode = cm
            if base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                self.vehicle_main_mode, self.vehicle_sub_mode = decode_custom_mode(cm)
            else:
                self.vehicle_main_mode, self.vehicle_sub_mode = None, None
            self.armed = bool(base & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.vehicle_system_status = int(m.system_status)
            self.t_heartbeat = now
        elif mtype == "LOCAL_POSITION_NED":
            p = (float(m.x), float(m.y), float(m.z))
            v = (float(m.vx), float(m.vy), float(m.vz))
            if not all(math.isfinite(c) for c in p + v):
                self.dropped["non_finite"] += 1
                return 0
            self.telemetry.pos_enu = ned_to_enu(p)
            self.telemetry.vel_enu = ned_to_enu(v)
            self.telemetry.t_pos = now
            self.telemetry.time_boot_ms_pos = int(m.time_boot_ms)
        elif mtype == "ODOMETRY":
            return self._handle_odometry(m, now)
        elif mtype == "ATTITUDE":
            yaw, r = float(m.yaw), float(m.yawspeed)
            if not (math.isfinite(yaw) and math.isfinite(r)):
                self.dropped["non_finite"] += 1
                return 0
            self.telemetry.psi_enu = yaw_ned_to_enu(yaw)
            self.telemetry.yaw_rate = -r  # clockwise about down -> counter-clockwise about up
            self.telemetry.t_att = now
            self.telemetry.time_boot_ms_att = int(m.time_boot_ms)
        elif mtype == "COMMAND_ACK":
            ts, tc = int(getattr(m, "target_system", 0)), int(getattr(m, "target_component", 0))
            if ts not in (0, self.sysid) or tc not in (0, self.compid):
                self.dropped["ack_not_for_us"] += 1
                return 0
            cmd, res = int(m.command), int(m.result)
            self.acks[cmd] = (res, now)
            self.ack_log.append((now, cmd, res))
        else:
            self.ignored[mtype] += 1
            return 0
        self.received[mtype] += 1
        return 1

    def _handle_odometry(self, m, now: float) -> int:
        if int(m.frame_id) != mavlink.MAV_FRAME_LOCAL_NED:
            self.dropped["odometry_frame"] += 1
            return 0
        p = np.array([m.x, m.y, m.z], dtype=np.float64)
        v = np.array([m.vx, m.vy, m.vz], dtype=np.float64)
        child = int(m.child_frame_id)
        if child in (mavlink.MAV_FRAME_BODY_FRD, mavlink.MAV_FRAME_BODY_NED):
            v = _quat_to_dcm(m.q) @ v  # body -> NED
        elif child != mavlink.MAV_FRAME_LOCAL_NED:
            self.dropped["odometry_frame"] += 1
            return 0
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            self.dropped["non_finite"] += 1
            return 0
        self.telemetry.pos_enu = ned_to_enu(p)
        self.telemetry.vel_enu = ned_to_enu(v)
        self.telemetry.t_pos = now
        self.telemetry.time_boot_ms_pos = int(m.time_usec // 1000) & 0xFFFFFFFF
        self.received["ODOMETRY"] += 1
        return 1

    def telemetry_age(self, now: float | None = None) -> tuple[float, float]:
        """(age of the position, age of the attitude) in seconds; inf before the first."""
        now = self._now(now)
        return now - self.telemetry.t_pos, now - self.telemetry.t_att

    @property
    def vehicle_mode(self) -> str:
        """The autopilot's mode from its last HEARTBEAT ("OFFBOARD", "HOLD", ...)."""
        return mode_name(self.vehicle_main_mode, self.vehicle_sub_mode)

    # -- sending ---------------------------------------------------------------------------
    def heartbeat_if_due(self, now: float | None = None) -> bool:
        """Send our HEARTBEAT if 1 s has passed since the last one; True if sent."""
        now = self._now(now)
        if now - self._last_hb_sent < 1.0:
            return False
        ok = self._send(self.conn.mav.heartbeat_send, mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                        mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE)
        if ok:
            self._last_hb_sent = now
        return ok

    def send_command(self, command: int, params=(), *, confirmation: int = 0,
                     now: float | None = None) -> bool:
        """COMMAND_LONG to the autopilot (up to 7 params, the rest 0). False (not sent) if a
        param is not finite or nobody is connected."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7 or not all(_finite_f32(x) for x in p):
            self.refused_bad_input += 1
            return False
        ok = self._send(self.conn.mav.command_long_send, self.target_system, self.target_component,
                        int(command), int(confirmation) & 0xFF, *p)
        if ok:
            self.commands_sent[int(command)] += 1
        return ok

    def request_message_intervals(self, rate_hz: float = 50.0, now: float | None = None,
                                  messages=(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                                            mavlink.MAVLINK_MSG_ID_ATTITUDE)) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL for each message (LOCAL_POSITION_NED, ATTITUDE);
        True if all were sent. The ACKs arrive in ``acks`` / ``ack_log``."""
        rate_hz = float(rate_hz)
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            self.refused_bad_input += 1
            return False
        interval_us = 1e6 / rate_hz
        return all([self.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (int(mid), interval_us),
                                      now=now) for mid in messages])

    def request_mode(self, main: int, sub: int = 0, now: float | None = None, *,
                     confirmation: int = 0) -> bool:
        """MAV_CMD_DO_SET_MODE to a PX4 custom mode (main, sub)."""
        return self.send_command(mavlink.MAV_CMD_DO_SET_MODE,
                                 (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(main), int(sub)),
                                 confirmation=confirmation, now=now)

    def request_hold(self, now: float | None = None) -> bool:
        """Switch to Hold (AUTO/LOITER)."""
        return self.request_mode(PX4_MAIN_MODE_AUTO, PX4_AUTO_SUB_LOITER, now)

    def request_land(self, now: float | None = None) -> bool:
        """Switch to Land (AUTO/LAND)."""
        return self.request_mode(PX4_MAIN_MODE_AUTO, PX4_AUTO_SUB_LAND, now)

    def arm(self, now: float | None = None, *, force: bool = False, confirmation: int = 0) -> bool:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 1 (param2 = 21196 with force)."""
        return self.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                 (1.0, ARM_FORCE_MAGIC if force else 0.0),
                                 confirmation=confirmation, now=now)

    def disarm(self, now: float | None = None, *, force: bool = False, confirmation: int = 0) -> bool:
        """MAV_CMD_COMPONENT_ARM_DISARM param1 = 0 (param2 = 21196 with force: in the air too)."""
        return self.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                 (0.0, ARM_FORCE_MAGIC if force else 0.0),
                                 confirmation=confirmation, now=now)

    def note_setpoint_sent(self, now: float | None = None) -> None:
        """Record that a setpoint went out at ``now`` (send_setpoint calls it; call it when
        setpoints are sent some other way). A gap > STREAM_GAP_S restarts the stream."""
        now = self._now(now)
        if self.last_setpoint_t is None or now - self.last_setpoint_t > STREAM_GAP_S:
            self.stream_start_t = now
        if self.first_setpoint_t is None:
            self.first_setpoint_t = now
        self.last_setpoint_t = now
        self.setpoints_sent += 1

    def stream_live(self, now: float | None = None) -> bool:
        """True if the last setpoint went out within STREAM_GAP_S."""
        now = self._now(now)
        return self.last_setpoint_t is not None and now - self.last_setpoint_t <= STREAM_GAP_S

    def send_setpoint(self, v_enu, a_enu=None, psi_enu=None, z_enu=None,
                      now: float | None = None) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) with the mask from
        :func:`type_mask_for`: horizontal velocity v_enu[:2] (+ acceleration feed-forward
        a_enu[:2] if given); z position z_enu (m, up) if given, else the vertical velocity
        v_enu[2] (0 if v_enu has 2 components); the yaw angle psi_enu (ENU) if given.

        Returns False, sending nothing, if any given value is not finite (counted in
        ``refused_non_finite``), has a wrong shape (``refused_bad_input``), or there is
        nobody to send to; True when it went out."""
        now = self._now(now)
        try:
            v = np.asarray(v_enu, dtype=np.float64).reshape(-1)
            a = None if a_enu is None else np.asarray(a_enu, dtype=np.float64).reshape(-1)
            psi = None if psi_enu is None else float(psi_enu)
            z = None if z_enu is None else float(z_enu)
        except (TypeError, ValueError):
            self.refused_bad_input += 1
            return False
        if v.size not in (2, 3) or (a is not None and a.size not in (2, 3)):
            self.refused_bad_input += 1
            return False
        values = list(v) + ([] if a is None else list(a)) + [x for x in (psi, z) if x is not None]
        if not all(_finite_f32(float(x)) for x in values):
            self.refused_non_finite += 1
            return False
        vz_enu = float(v[2]) if v.size == 3 else 0.0
        # ENU -> NED: north = y_enu, east = x_enu, down = -z_enu
        vn, ve, vd = float(v[1]), float(v[0]), -vz_enu
        an, ae = (0.0, 0.0) if a is None else (float(a[1]), float(a[0]))
        zd = 0.0 if z is None else -z
        yaw = 0.0 if psi is None else float(yaw_enu_to_ned(psi))
        mask = type_mask_for(z_position=z is not None, acceleration=a is not None, yaw=psi is not None)
        if z is not None:
            vd = 0.0  # ignored by the mask
        ok = self._send(self.conn.mav.set_position_target_local_ned_send, self._boot_ms(now),
                        self.target_system, self.target_component, mavlink.MAV_FRAME_LOCAL_NED, mask,
                        0.0, 0.0, zd, vn, ve, vd, an, ae, 0.0, yaw, 0.0)
        if ok:
            self.note_setpoint_sent(now)
        return ok

    def hold_setpoint(self, now: float | None = None, z_enu: float | None = None,
                      psi_enu: float | None = None) -> bool:
        """Zero horizontal velocity and acceleration; z position z_enu if given, else vz = 0."""
        return self.send_setpoint(np.zeros(3), np.zeros(2), psi_enu=psi_enu, z_enu=z_enu, now=now)


class OffboardHandshake:
    """Non-blocking entry into OFFBOARD and arming; call :meth:`step` every control tick
    *after* this tick's setpoint was sent (keep streaming setpoints at the loop rate).

    stream_s defaults to 1.5 s, not PX4's bare 1 s: PX4 counts the second from its own
    receipt of the first setpoint, so asking at exactly 1.0 s races with link and
    scheduling latency (seen in the real-time test: DENIED) and a DENIED ends the handshake.

    States: "streaming" (waiting for stream_s of unbroken setpoint stream) ->
    "request_offboard" (DO_SET_MODE OFFBOARD, resent every retry_s until the HEARTBEAT
    shows OFFBOARD; a TEMPORARILY_REJECTED ACK just means "retry") -> "arming" (ARM, resent
    every retry_s until COMMAND_ACK ACCEPTED, then waiting for the armed flag in the
    HEARTBEAT) -> "active". "failed" (``reason`` set) after timeout_s without reaching
    "active", on an ACK DENIED/FAILED/UNSUPPORTED, or when the HEARTBEAT shows the vehicle
    left OFFBOARD or disarmed after the mode was confirmed (e.g. the offboard-loss
    failsafe). ``events`` lists (time, name) in order: first_setpoint, request_offboard
    (request_offboard_retry, offboard_ack), offboard_confirmed, arm_sent (arm_retry),
    arm_ack, active; and offboard_lost / failed."""

    TERMINAL = ("active", "failed")

    def __init__(self, link: Px4Link, *, stream_s: float = 1.5, retry_s: float = 0.5,
                 timeout_s: float = 10.0):
        self.link = link
        self.stream_s, self.retry_s, self.timeout_s = float(stream_s), float(retry_s), float(timeout_s)
        self.state = "streaming"
        self.reason: str | None = None
        self.events: list[tuple[float, str]] = []
        self._t_begin: float | None = None
        self._first_logged = False
        self._mode_first_t = self._mode_last_t = None
        self._mode_tries = 0
        self._mode_acked = False
        self._arm_first_t = self._arm_last_t = None
        self._arm_tries = 0
        self._arm_ack_t: float | None = None
        self._active_t: float | None = None

    def _event(self, t, name):
        self.events.append((float(t), name))

    def _fail(self, now, reason):
        self.state, self.reason = "failed", reason
        self._event(now, "failed")

    def event_time(self, name: str) -> float | None:
        """The time of the first event called name, or None."""
        return next((t for t, n in self.events if n == name), None)

    def _ack_since(self, command: int, t0: float):
        a = self.link.acks.get(command)
        return a if a is not None and a[1] >= t0 else None

    def step(self, now: float | None = None) -> str:
        link = self.link
        now = link._now(now)
        if self.state == "failed":
            return self.state
        if self.state == "active":
            if link.t_heartbeat > self._active_t and (
                    link.vehicle_main_mode != PX4_MAIN_MODE_OFFBOARD or not link.armed):
                self._event(now, "offboard_lost")
                self._fail(now, f"vehicle left OFFBOARD/armed: mode {link.vehicle_mode}, armed {link.armed}")
            return self.state
        if self._t_begin is None:
            self._t_begin = now
        if now - self._t_begin > self.timeout_s:
            self._fail(now, f"timeout ({self.timeout_s:g} s) in state {self.state}")
            return self.state

        if self.state == "streaming":
            if link.stream_start_t is None:
                return self.state
            if not self._first_logged:
                self._first_logged = True
                self._event(link.first_setpoint_t, "first_setpoint")
            if link.stream_live(now) and now - link.stream_start_t >= self.stream_s:
                self.state = "request_offboard"
                self._mode_first_t = self._mode_last_t = now
                self._mode_tries = 1
                link.request_mode(PX4_MAIN_MODE_OFFBOARD, 0, now)
                self._event(now, "request_offboard")
            return self.state

        if self.state == "request_offboard":
            ack = self._ack_since(mavlink.MAV_CMD_DO_SET_MODE, self._mode_first_t)
            if ack is not None:
                if ack[0] in _BAD_ACK:
                    self._fail(now, f"OFFBOARD refused (MAV_RESULT {ack[0]})")
                    return self.state
                if ack[0] == mavlink.MAV_RESULT_ACCEPTED and not self._mode_acked:
                    self._mode_acked = True
                    self._event(ack[1], "offboard_ack")
            if link.vehicle_main_mode == PX4_MAIN_MODE_OFFBOARD and link.t_heartbeat >= self._mode_first_t:
                self._event(now, "offboard_confirmed")
                self.state = "arming"
                self._arm_first_t = self._arm_last_t = now
                self._arm_tries = 1
                link.arm(now)
                self._event(now, "arm_sent")
            elif not self._mode_acked and now - self._mode_last_t >= self.retry_s:
                link.request_mode(PX4_MAIN_MODE_OFFBOARD, 0, now, confirmation=min(self._mode_tries, 255))
                self._mode_tries += 1
                self._mode_last_t = now
                self._event(now, "request_offboard_retry")
            return self.state

        if self.state == "arming":
            if link.t_heartbeat >= self._arm_first_t and link.vehicle_main_mode != PX4_MAIN_MODE_OFFBOARD:
                self._fail(now, f"vehicle left OFFBOARD while arming (mode {link.vehicle_mode})")
                return self.state
            ack = self._ack_since(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, self._arm_first_t)
            if ack is not None and self._arm_ack_t is None:
                if ack[0] in _BAD_ACK:
                    self._fail(now, f"arming refused (MAV_RESULT {ack[0]})")
                    return self.state
                if ack[0] == mavlink.MAV_RESULT_ACCEPTED:
                    self._arm_ack_t = ack[1]
                    self._event(ack[1], "arm_ack")
            if self._arm_ack_t is not None:
                if link.armed and link.t_heartbeat >= self._arm_ack_t:
                    self.state = "active"
                    self._active_t = now
                    self._event(now, "active")
            elif now - self._arm_last_t >= self.retry_s:
                link.arm(now, confirmation=min(self._arm_tries, 255))
                self._arm_tries += 1
                self._arm_last_t = now
                self._event(now, "arm_retry")
            return self.state
        return self.state
