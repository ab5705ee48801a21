"""The companion computer's end of the MAVLink link to PX4 (:class:`Px4Link`): the
connection, telemetry in ENU (:class:`Telemetry`), setpoints and commands.

What is exchanged, and the robustness and time rules: see :mod:`.px4`. Telemetry is taken
only from the autopilot (target system and component), finite, within physical bounds
(:data:`MAX_POSITION_M`, :data:`MAX_SPEED_MPS`: else ``out_of_range``) and newer than the
last accepted message of its stream (LOCAL_POSITION_NED, ODOMETRY and ATTITUDE each by its
autopilot timestamp): an older or equal one (out of order, duplicated, replayed; also when it
arrives after the telemetry has aged) is dropped as ``stale`` and changes nothing. A reboot
of the autopilot restarts its clock: :data:`REBASE_AFTER` consecutive older messages of a
stream, in order among themselves, are taken as the new time base (counted in ``rebased``).
Over UDP, replies (setpoints, commands, our HEARTBEAT) go only to the addresses that sent a
datagram with a message the link used (:func:`.mavlink_io.drain_messages`, ``on_datagram``):
garbage or wrong messages from another port get none and cannot multiply them.
"""

from __future__ import annotations

import math
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .mavlink_io import drain_messages, mavlink, mavutil
from .px4_frames import _quat_to_dcm, ned_to_enu, yaw_enu_to_ned, yaw_ned_to_enu
from .px4_modes import (ARM_FORCE_MAGIC, PX4_AUTO_SUB_LAND, PX4_AUTO_SUB_LOITER, PX4_MAIN_MODE_AUTO,
                        STREAM_GAP_S, decode_custom_mode, mode_name)
from .px4_params import decode_param, encode_param
from .px4_setpoint import type_mask_for

__all__ = ["Telemetry", "Px4Link", "MAX_POSITION_M", "MAX_SPEED_MPS", "REBASE_AFTER"]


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
MAX_POSITION_M = 1.0e6  # |x|, |y|, |z| of the local position beyond this: not a position
MAX_SPEED_MPS = 1.0e3  # |v| per axis beyond this: not a velocity
REBASE_AFTER = 5  # consecutive in-order messages behind a stream's newest: the autopilot's clock restarted


def _finite_f32(x: float) -> bool:
    return math.isfinite(x) and abs(x) <= _F32_MAX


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
        self.params: dict[str, tuple[object, int, float]] = {}  # name -> (value, MAVLink type, receive time)
        self.ack_log: deque[tuple[float, int, int]] = deque(maxlen=256)  # (t, command, result)
        self.received: Counter[str] = Counter()  # accepted messages by type
        self.ignored: Counter[str] = Counter()  # well-formed but unused, by type
        self.dropped: Counter[str] = Counter()  # rejected, by reason
        self.rebased: Counter[str] = Counter()  # streams whose time base restarted (a reboot), by type
        self._newest: dict[str, int] = {}  # stream -> newest accepted autopilot timestamp (ms)
        self._behind: dict[str, tuple[int, int]] = {}  # stream -> (newest of the run behind it, its length)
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
        used = [0]

        def use(msgs) -> bool:  # one datagram: its sender gets our replies if it gave us a message we used
            n = 0
            for m in msgs:
                try:
                    n += self._handle(m, now)
                except Exception:  # noqa: BLE001 - a message with unexpected contents
                    self.dropped["malformed"] += 1
            used[0] += n
            return n > 0

        use(drain_messages(self.conn, max_messages, self.dropped, on_datagram=use))  # (a list: serial links)
        return used[0]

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
            if not self._plausible(p, v) or not self._newer("LOCAL_POSITION_NED", int(m.time_boot_ms)):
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
            if not self._newer("ATTITUDE", int(m.time_boot_ms)):
                return 0
            self.telemetry.psi_enu = yaw_ned_to_enu(yaw)
            self.telemetry.yaw_rate = -r  # clockwise about down -> counter-clockwise about up
            self.telemetry.t_att = now
            self.telemetry.time_boot_ms_att = int(m.time_boot_ms)
        elif mtype == "PARAM_VALUE":
            name = m.param_id.decode("ascii", "replace") if isinstance(m.param_id, bytes) else str(m.param_id)
            name = name.rstrip("\x00")
            ptype = int(m.param_type)
            self.params[name] = (decode_param(m.param_value, ptype), ptype, now)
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
        if not self._plausible(p, v) or not self._newer("ODOMETRY", int(m.time_usec) // 1000):
            return 0
        self.telemetry.pos_enu = ned_to_enu(p)
        self.telemetry.vel_enu = ned_to_enu(v)
        self.telemetry.t_pos = now
        self.telemetry.time_boot_ms_pos = int(m.time_usec // 1000) & 0xFFFFFFFF
        self.received["ODOMETRY"] += 1
        return 1

    def _plausible(self, p, v) -> bool:
        if max(abs(float(c)) for c in p) > MAX_POSITION_M or max(abs(float(c)) for c in v) > MAX_SPEED_MPS:
            self.dropped["out_of_range"] += 1
            return False
        return True

    def _newer(self, stream: str, t_ms: int) -> bool:
        """True (and t_ms the stream's newest) if t_ms is after the stream's newest accepted
        timestamp, or ends a run of REBASE_AFTER older, in-order ones (a restarted clock);
        else counted as ``stale``."""
        newest = self._newest.get(stream)
        if newest is None or t_ms > newest:
            self._newest[stream] = t_ms
            self._behind.pop(stream, None)
            return True
        last, n = self._behind.get(stream, (None, 0))
        n = n + 1 if last is not None and t_ms > last else 1
        if n >= REBASE_AFTER:
            self._newest[stream] = t_ms
            self._behind.pop(stream, None)
            self.rebased[stream] += 1
            return True
        self._behind[stream] = (t_ms, n)
        self.dropped["stale"] += 1
        return False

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

    def set_param(self, name: str, value, ptype: int, now: float | None = None) -> bool:
        """PARAM_SET of one parameter (INT32 values encoded bytewise, as PX4 expects); PX4
        answers with PARAM_VALUE, which lands in ``params``."""
        if len(name) > 16:
            self.refused_bad_input += 1
            return False
        return self._send(self.conn.mav.param_set_send, self.target_system, self.target_component,
                          name.encode("ascii"), encode_param(value, ptype), int(ptype))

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
                      now: float | None = None, xy_enu=None) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) with the mask from
        :func:`type_mask_for`: horizontal velocity v_enu[:2] (+ acceleration feed-forward
        a_enu[:2] if given); z position z_enu (m, up) if given, else the vertical velocity
        v_enu[2] (0 if v_enu has 2 components); the yaw angle psi_enu (ENU) if given; the
        horizontal position xy_enu (m, ENU, the autopilot's local frame) if given.

        Returns False, sending nothing, if any given value is not finite (counted in
        ``refused_non_finite``), has a wrong shape (``refused_bad_input``), or there is
        nobody to send to; True when it went out."""
        now = self._now(now)
        try:
            v = np.asarray(v_enu, dtype=np.float64).reshape(-1)
            a = None if a_enu is None else np.asarray(a_enu, dtype=np.float64).reshape(-1)
            psi = None if psi_enu is None else float(psi_enu)
            z = None if z_enu is None else float(z_enu)
            xy = None if xy_enu is None else np.asarray(xy_enu, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            self.refused_bad_input += 1
            return False
        if v.size not in (2, 3) or (a is not None and a.size not in (2, 3)) or (xy is not None and xy.size != 2):
            self.refused_bad_input += 1
            return False
        values = list(v) + ([] if a is None else list(a)) + ([] if xy is None else list(xy))
        values += [x for x in (psi, z) if x is not None]
        if not all(_finite_f32(float(x)) for x in values):
            self.refused_non_finite += 1
            return False
        vz_enu = float(v[2]) if v.size == 3 else 0.0
        # ENU -> NED: north = y_enu, east = x_enu, down = -z_enu
        vn, ve, vd = float(v[1]), float(v[0]), -vz_enu
        an, ae = (0.0, 0.0) if a is None else (float(a[1]), float(a[0]))
        zd = 0.0 if z is None else -z
        yaw = 0.0 if psi is None else float(yaw_enu_to_ned(psi))
        mask = type_mask_for(z_position=z is not None, acceleration=a is not None, yaw=psi is not None,
                             xy_position=xy is not None)
        xn, xe = (0.0, 0.0) if xy is None else (float(xy[1]), float(xy[0]))
        if z is not None:
            vd = 0.0  # ignored by the mask
        ok = self._send(self.conn.mav.set_position_target_local_ned_send, self._boot_ms(now),
                        self.target_system, self.target_component, mavlink.MAV_FRAME_LOCAL_NED, mask,
                        xn, xe, zd, vn, ve, vd, an, ae, 0.0, yaw, 0.0)
        if ok:
            self.note_setpoint_sent(now)
        return ok

    def hold_setpoint(self, now: float | None = None, z_enu: float | None = None,
                      psi_enu: float | None = None, xy_enu=None) -> bool:
        """Zero horizontal velocity and acceleration; z position z_enu if given, else vz = 0; the
        horizontal position xy_enu too if given."""
        return self.send_setpoint(np.zeros(3), np.zeros(2), psi_enu=psi_enu, z_enu=z_enu, now=now, xy_enu=xy_enu)
