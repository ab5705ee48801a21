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
  the runtime sends v_sp = v_sp,prev + u dt (integrated) with a_ff = u. This module sends what it is given.)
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

Offboard entry (:class:`OffboardHandshake`), as measured on PX4 main (SITL SIH): the
parameters the runtime relies on are set and confirmed first (:mod:`.px4_params`); OFFBOARD
is available while the last setpoint is younger than COM_OF_LOSS_T and the estimate the
setpoint's fields need is valid (a z position field needs a valid horizontal position too);
DO_SET_MODE OFFBOARD while disarmed is ACCEPTED even without setpoints, and a refused mode
or arming request gets TEMPORARILY_REJECTED (retried), never DENIED. The caller streams
setpoints at its loop rate; the handshake waits stream_s (1.5 s), requests OFFBOARD until
the HEARTBEAT shows it, arms (never forced: PX4 keeps its pre-arm checks for MAVLink arming
even with 21196) until the ACK and the armed flag, then waits for the takeoff (no thrust
until the setpoint climbs, 1 s spool-up, 3 s ramp). Leaving OFFBOARD (:class:`ModeExit`):
Hold, and Land if Hold is refused (no global position); the caller stops streaming only
once the vehicle is out of OFFBOARD, and never streams again after an offboard loss (PX4
would re-enter OFFBOARD by itself).

Robustness: :meth:`Px4Link.poll` never raises on malformed or unexpected input; what it
ignores is counted in ``link.dropped`` (by reason: bad_data, truncated, empty,
other_source, non_finite, ack_not_for_us, malformed, recv_error, ...) and
``link.ignored`` (well-formed messages it does not use, by type). Over UDP each datagram
is parsed on its own (:func:`drain_messages`). :meth:`Px4Link.send_setpoint` never sends
a non-finite (or float32-overflowing) value: it returns False and counts
``refused_non_finite``.

Time is injectable: every method that needs the time takes ``now`` (seconds), defaulting
to the link's ``clock()`` (``time.monotonic`` unless given), so tests are deterministic.

The code lives in these modules, all re-exported here (``circumnav_onboard.px4.<name>``
keeps working): :mod:`.mavlink_io` (pymavlink in MAVLink 2, :func:`drain_messages`),
:mod:`.px4_modes` (custom modes, constants), :mod:`.px4_frames` (ENU/NED),
:mod:`.px4_setpoint` (type masks), :mod:`.px4_link` (:class:`Px4Link`, :class:`Telemetry`),
:mod:`.px4_params` (the parameters set, :class:`ParamSetter`) and :mod:`.px4_handshake`
(:class:`OffboardHandshake`, :class:`ModeExit`).
"""

from __future__ import annotations

# what this module imported before the split, still importable from here
import math  # noqa: F401
import os  # noqa: F401
import time  # noqa: F401
from collections import Counter, deque  # noqa: F401
from dataclasses import dataclass, field  # noqa: F401
from typing import Callable  # noqa: F401

import numpy as np  # noqa: F401

from .mavlink_io import _reset_parser, drain_messages, mavlink, mavutil  # noqa: F401
from .px4_frames import _quat_to_dcm, enu_to_ned, ned_to_enu, wrap_pi, yaw_enu_to_ned, yaw_ned_to_enu  # noqa: F401
from .px4_handshake import _BAD_ACK, ModeExit, OffboardHandshake  # noqa: F401
from .px4_params import PARAM_REASONS, REQUIRED_PARAMS, ParamSetter, decode_param, encode_param  # noqa: F401
from .px4_link import _F32_MAX, Px4Link, Telemetry, _finite_f32, _nan3  # noqa: F401
from .px4_modes import (_AUTO_NAMES, _MAIN_NAMES, ARM_FORCE_MAGIC, PX4_AUTO_SUB_LAND,  # noqa: F401
                        PX4_AUTO_SUB_LOITER, PX4_AUTO_SUB_MISSION, PX4_AUTO_SUB_READY, PX4_AUTO_SUB_RTL,
                        PX4_AUTO_SUB_TAKEOFF, PX4_MAIN_MODE_ACRO, PX4_MAIN_MODE_ALTCTL, PX4_MAIN_MODE_AUTO,
                        PX4_MAIN_MODE_MANUAL, PX4_MAIN_MODE_OFFBOARD, PX4_MAIN_MODE_POSCTL,
                        PX4_MAIN_MODE_STABILIZED, STREAM_GAP_S, decode_custom_mode, encode_custom_mode,
                        mode_name)
from .px4_setpoint import (_AX, _AY, _AZ, _VZ, _X, _Y, _YAW_RATE, _Z, TYPE_MASK_VEL_ACC_XY_POS_Z,  # noqa: F401
                           TYPE_MASK_VEL_ACC_XY_VEL_Z, TYPE_MASK_VEL_XY_POS_Z_NO_ACC,
                           TYPE_MASK_VEL_XY_VEL_Z_NO_ACC, TYPE_MASK_YAW_IGNORE, type_mask_for)

__all__ = [
    "mavlink", "ned_to_enu", "enu_to_ned", "yaw_ned_to_enu", "yaw_enu_to_ned", "wrap_pi",
    "encode_custom_mode", "decode_custom_mode", "mode_name",
    "PX4_MAIN_MODE_MANUAL", "PX4_MAIN_MODE_ALTCTL", "PX4_MAIN_MODE_POSCTL", "PX4_MAIN_MODE_AUTO",
    "PX4_MAIN_MODE_ACRO", "PX4_MAIN_MODE_OFFBOARD", "PX4_MAIN_MODE_STABILIZED",
    "PX4_AUTO_SUB_READY", "PX4_AUTO_SUB_TAKEOFF", "PX4_AUTO_SUB_LOITER", "PX4_AUTO_SUB_MISSION",
    "PX4_AUTO_SUB_RTL", "PX4_AUTO_SUB_LAND",
    "TYPE_MASK_VEL_ACC_XY_POS_Z", "TYPE_MASK_VEL_ACC_XY_VEL_Z", "TYPE_MASK_VEL_XY_POS_Z_NO_ACC",
    "TYPE_MASK_VEL_XY_VEL_Z_NO_ACC", "TYPE_MASK_YAW_IGNORE", "type_mask_for",
    "ARM_FORCE_MAGIC", "STREAM_GAP_S", "Telemetry", "Px4Link", "OffboardHandshake", "ModeExit", "drain_messages",
    "REQUIRED_PARAMS", "PARAM_REASONS", "ParamSetter", "encode_param", "decode_param",
]
