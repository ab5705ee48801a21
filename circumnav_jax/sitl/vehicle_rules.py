"""PX4's commander rules for the SITL test vehicle (:class:`circumnav_jax.sitl.test_vehicle.TestVehicle`),
as measured on a PX4 SITL SIH build: parameters, offboard availability, the offboard-loss
action and the return to OFFBOARD, mode and arming requests, auto-disarm. No I/O here: the
MAVLink side decodes the messages, calls these rules and sends the replies.

Parameters (:data:`PARAMS`, in index order; name: MAVLink type, default): COM_OBL_RC_ACT INT32 0,
COM_OF_LOSS_T REAL32 1.0, COM_DISARM_LAND REAL32 2.0, COM_DISARM_PRFLT REAL32 10.0,
COM_SPOOLUP_TIME REAL32 1.0, MPC_TKO_RAMP_T REAL32 3.0, COM_RC_IN_MODE INT32 1, NAV_DLL_ACT INT32
0, NAV_RCL_ACT INT32 2, COM_RCL_EXCEPT INT32 0. The last four are stored and reported only (no
RC and no ground-station link are modelled). On the wire INT32 values are encoded "bytewise"
(:func:`encode_param`: the int32's bytes read as the float32 param_value), as PX4 does.

Rules:

- Offboard availability (:meth:`Px4Rules.offboard_available`): the last setpoint is younger
  than COM_OF_LOSS_T and the estimate its fields need is valid: a position field (x, y or z
  not ignored) needs a valid position estimate, a velocity field a valid velocity estimate
  (:meth:`Px4Rules.set_estimate_valid`, e.g. a VIO dropout).
- Offboard loss: armed in OFFBOARD and offboard unavailable (a stale stream, or at once an
  estimate the setpoint needs going invalid) -> the COM_OBL_RC_ACT action: 0 Position mode
  ("POSCTL": without RC it holds the horizontal position and sinks at 0.6 m/s), 4 Land, 5
  Hold (Land without a global position or a valid position estimate), any other value Land;
  an event "offboard loss: ..." names the action. Disarmed in OFFBOARD nothing happens.
- Return to OFFBOARD: after that failsafe (not after a commanded mode change), once offboard
  has been available again for 0.2 s the vehicle goes back to OFFBOARD by itself (event
  "offboard resumed by the autopilot"). An accepted mode command cancels the return.
- DO_SET_MODE (custom mode flag required, else UNSUPPORTED): OFFBOARD is ACCEPTED while
  disarmed (even without setpoints) and, armed, while offboard is available; Hold
  (AUTO/LOITER) only with a global position (constructor ``global_position``) and a valid
  position estimate; Land (AUTO/LAND, also MAV_CMD_NAV_LAND) any time; Position mode
  (POSCTL) only while disarmed (no RC sticks to fly it). Every refusal, and any other
  custom mode, is TEMPORARILY_REJECTED (PX4 never answers DENIED).
- Arming (MAV_CMD_COMPONENT_ARM_DISARM param1 = 1; forced arming, param2 = 21196, checks the
  same): in OFFBOARD while offboard is available, in Hold with a global position and a valid
  position estimate; never in POSCTL (no RC) or LAND (Land prevents arming); else
  TEMPORARILY_REJECTED. Disarming: ACCEPTED when landed, or forced anywhere; else
  TEMPORARILY_REJECTED.
- Auto-disarm: armed and landed without having taken off since arming, disarmed
  COM_SPOOLUP_TIME + COM_DISARM_PRFLT (11 s) after arming; landed after a flight (touchdown
  in any mode), disarmed COM_DISARM_LAND (2 s) after the touchdown ("landed: disarmed ...").
  A value <= 0 of COM_DISARM_PRFLT / COM_DISARM_LAND disables that rule.
"""

from __future__ import annotations

import math
import struct

from circumnav_jax.sitl.vehicle_dynamics import PointMassVehicle
from circumnav_onboard.px4 import (
    ARM_FORCE_MAGIC,
    PX4_AUTO_SUB_LAND,
    PX4_AUTO_SUB_LOITER,
    PX4_MAIN_MODE_AUTO,
    PX4_MAIN_MODE_OFFBOARD,
    PX4_MAIN_MODE_POSCTL,
    decode_param,  # the companion's own bytewise encoding, so both ends agree by construction
    encode_param,
    mavlink,
)

__all__ = ["INT32", "PARAMS", "REAL32", "Px4Rules", "decode_param", "encode_param"]

INT32, REAL32 = mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32

#: name -> (MAVLink type, default), in PARAM_VALUE index order
PARAMS: dict[str, tuple[int, float]] = {
    "COM_OBL_RC_ACT": (INT32, 0),
    "COM_OF_LOSS_T": (REAL32, 1.0),
    "COM_DISARM_LAND": (REAL32, 2.0),
    "COM_DISARM_PRFLT": (REAL32, 10.0),
    "COM_SPOOLUP_TIME": (REAL32, 1.0),
    "MPC_TKO_RAMP_T": (REAL32, 3.0),
    "COM_RC_IN_MODE": (INT32, 1),
    "NAV_DLL_ACT": (INT32, 0),
    "NAV_RCL_ACT": (INT32, 2),
    "COM_RCL_EXCEPT": (INT32, 0),
}
_NAMES = list(PARAMS)
RESUME_S = 0.2  # offboard available this long after a failsafe: back to OFFBOARD
_OBL_NAMES = {0: "Position mode", 1: "Altitude mode", 2: "Manual", 3: "Return", 4: "Land", 5: "Hold",
              6: "Terminate", 7: "Disarm"}


def _checked(name: str, value):
    ptype = PARAMS[name][0]
    if ptype == INT32:
        if isinstance(value, float) and not value.is_integer():
            raise ValueError(f"{name} is INT32: {value!r}")
        v = int(value)
        if not -2 ** 31 <= v < 2 ** 31:
            raise ValueError(f"{name} out of the int32 range: {value!r}")
        return v
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite: {value!r}")
    return v


class Px4Rules(PointMassVehicle):
    """The point-mass vehicle with PX4's commander rules (see the module docstring).
    :meth:`_init_rules` must run after ``PointMassVehicle.__init__``."""

    def _init_rules(self, *, global_position: bool, params: dict | None, com_of_loss_t: float) -> None:
        self.global_position = bool(global_position)
        self.params: dict[str, float] = {n: d for n, (_, d) in PARAMS.items()}
        self.params["COM_OF_LOSS_T"] = _checked("COM_OF_LOSS_T", com_of_loss_t)
        for name, value in (params or {}).items():
            if name not in PARAMS:
                raise ValueError(f"unknown parameter {name!r} (known: {', '.join(PARAMS)})")
            self.params[name] = _checked(name, value)
        self.position_valid = True
        self.velocity_valid = True
        self.mode = "HOLD" if self.global_position else "POSCTL"
        self.armed_t: float | None = None
        self._sp_last_t: float | None = None
        self._resume_pending = False  # OFFBOARD left by the failsafe: return when available
        self._avail_since: float | None = None

    def _now(self, now):
        return float(self._t_last if now is None else now)

    # -- parameters ------------------------------------------------------------------------
    def _param(self, name: str) -> float:
        return self.params[name]

    @property
    def com_of_loss_t(self) -> float:
        return float(self.params["COM_OF_LOSS_T"])

    @com_of_loss_t.setter
    def com_of_loss_t(self, value: float) -> None:
        self.params["COM_OF_LOSS_T"] = _checked("COM_OF_LOSS_T", value)

    def param_value_args(self, name: str) -> tuple[bytes, float, int, int, int]:
        """(param_id, param_value, param_type, param_count, param_index) of PARAM_VALUE."""
        ptype = PARAMS[name][0]
        return name.encode("ascii"), encode_param(self.params[name], ptype), ptype, len(_NAMES), _NAMES.index(name)

    def param_set(self, name: str, param_value: float, ptype: int, now: float) -> str | None:
        """A PARAM_SET: the name to answer with PARAM_VALUE (its value unchanged on a wrong
        type or a bad value), None for an unknown name (PX4 stays silent)."""
        if name not in PARAMS:
            return None
        if int(ptype) != PARAMS[name][0]:
            self._event(now, f"param {name}: wrong type {int(ptype)}, unchanged")
            return name
        try:
            value = _checked(name, decode_param(param_value, int(ptype)))
        except (ValueError, OverflowError, struct.error):
            self._event(now, f"param {name}: bad value, unchanged")
            return name
        if value != self.params[name]:
            self._event(now, f"param {name} = {value:g}")
        self.params[name] = value
        return name

    def param_read(self, name: str, index: int) -> str | None:
        """A PARAM_REQUEST_READ: by index when index >= 0, else by name; None if unknown."""
        if index >= 0:
            return _NAMES[index] if index < len(_NAMES) else None
        return name if name in PARAMS else None

    # -- estimates and availability --------------------------------------------------------
    def set_estimate_valid(self, position: bool = True, velocity: bool = True) -> None:
        """Mark the vehicle's position / velocity estimate valid or not (e.g. a VIO dropout):
        offboard setpoints that need an invalid estimate make OFFBOARD unavailable, and no
        LOCAL_POSITION_NED is sent while the position is invalid."""
        self.position_valid, self.velocity_valid = bool(position), bool(velocity)

    def _estimate_ok(self) -> bool:
        if any(math.isfinite(x) for x in self.sp_pos) and not self.position_valid:
            return False
        return self.velocity_valid or not any(math.isfinite(x) for x in self.sp_vel)

    def _stream_fresh(self, now: float) -> bool:
        return self._sp_last_t is not None and now - self._sp_last_t < self.com_of_loss_t

    def offboard_available(self, now: float | None = None) -> bool:
        """OFFBOARD can run: a setpoint younger than COM_OF_LOSS_T whose fields' estimates are valid."""
        now = self._now(now)
        return self._stream_fresh(now) and self._estimate_ok()

    def _hold_ok(self) -> bool:
        return self.global_position and self.position_valid

    # -- the commander: failsafe, return to OFFBOARD, auto-disarm ----------------------------
    def _commander(self, now: float) -> None:
        avail = self.offboard_available(now)
        if not avail:
            self._avail_since = None
        elif self._avail_since is None:
            self._avail_since = now
        if self.mode == "OFFBOARD":
            if self.armed and not avail:
                self._offboard_loss(now)
        elif self._resume_pending and avail and now - self._avail_since >= RESUME_S - 1e-9:
            self._resume_pending = False
            self._set_mode("OFFBOARD", now, "offboard resumed by the autopilot")
        self._auto_disarm(now)

    def _offboard_loss(self, now: float) -> None:
        if not self._stream_fresh(now):
            why = ("no setpoint" if self._sp_last_t is None else
                   f"no setpoint for {now - self._sp_last_t:.2f} s") + f" >= COM_OF_LOSS_T {self.com_of_loss_t:g} s"
        else:
            bad = "position" if not self.position_valid else "velocity"
            why = f"the setpoint needs an invalid {bad} estimate"
        act = int(self.params["COM_OBL_RC_ACT"])
        name = _OBL_NAMES.get(act, f"action {act}")
        if act == 0:
            mode, how = "POSCTL", "Position mode (no RC: holds position, sinks 0.6 m/s)"
        elif act == 5 and self._hold_ok():
            mode, how = "HOLD", "Hold"
        elif act == 5:
            mode, how = "LAND", "Hold needs a global position: Land"
        else:
            mode, how = "LAND", "Land" + ("" if act == 4 else f" ({name} modelled as Land)")
        self._event(now, f"offboard loss: {why}; failsafe COM_OBL_RC_ACT {act} ({name}): {how}")
        self._set_mode(mode, now, "failsafe")
        self._resume_pending = True

    def _auto_disarm(self, now: float) -> None:
        if not (self.armed and self.landed):
            return
        if not self.took_off:
            limit = self.params["COM_SPOOLUP_TIME"] + self.params["COM_DISARM_PRFLT"]
            if self.params["COM_DISARM_PRFLT"] > 0 and self.armed_t is not None and now - self.armed_t >= limit - 1e-9:
                self._disarm(now, f"auto-disarm: armed {now - self.armed_t:.2f} s without takeoff "
                                  f"(COM_SPOOLUP_TIME + COM_DISARM_PRFLT = {limit:g} s)")
        elif self.touchdown_t is not None:
            limit = self.params["COM_DISARM_LAND"]
            if limit > 0 and now - self.touchdown_t >= limit - 1e-9:
                self._disarm(now, f"landed: disarmed {now - self.touchdown_t:.2f} s after touchdown "
                                  f"(COM_DISARM_LAND {limit:g} s)")

    def _disarm(self, now: float, text: str) -> None:
        self._set_armed(False)
        self.armed_t = None
        self._event(now, text)

    # -- commands --------------------------------------------------------------------------
    def _commanded_mode(self, mode: str, now: float) -> int:
        self._resume_pending = False
        self._set_mode(mode, now, "commanded")
        return mavlink.MAV_RESULT_ACCEPTED

    def _reject(self, now: float, text: str) -> int:
        self._event(now, text)
        return mavlink.MAV_RESULT_TEMPORARILY_REJECTED

    def _set_mode_command(self, m, now: float) -> int:
        R = mavlink
        if not int(m.param1) & R.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return R.MAV_RESULT_UNSUPPORTED
        main, sub = round(m.param2), round(m.param3)
        if main == PX4_MAIN_MODE_OFFBOARD:
            if self.armed and not self.offboard_available(now):
                return self._reject(now, "OFFBOARD rejected: offboard not available (setpoint stream "
                                         "older than COM_OF_LOSS_T, or its estimate invalid)")
            return self._commanded_mode("OFFBOARD", now)
        if main == PX4_MAIN_MODE_AUTO and sub == PX4_AUTO_SUB_LOITER:
            if not self._hold_ok():
                return self._reject(now, "Hold rejected: no global position" if not self.global_position
                                    else "Hold rejected: no valid position estimate")
            return self._commanded_mode("HOLD", now)
        if main == PX4_MAIN_MODE_AUTO and sub == PX4_AUTO_SUB_LAND:
            return self._commanded_mode("LAND", now)
        if main == PX4_MAIN_MODE_POSCTL and not self.armed:
            return self._commanded_mode("POSCTL", now)
        return self._reject(now, f"mode {main}/{sub} rejected (no manual control here)")

    def _arm_command(self, m, now: float) -> int:
        R = mavlink
        force = round(m.param2) == ARM_FORCE_MAGIC
        if round(m.param1) == 1:
            if self.armed:
                return R.MAV_RESULT_ACCEPTED
            if self.mode == "OFFBOARD":
                ok, why = self.offboard_available(now), "offboard not available"
            elif self.mode == "HOLD":
                ok, why = self._hold_ok(), "Hold needs a global position and a valid position estimate"
            elif self.mode == "POSCTL":
                ok, why = False, "Position mode needs manual control (no RC)"
            else:
                ok, why = False, f"{self.mode} prevents arming"
            if not ok:
                return self._reject(now, f"arming rejected in {self.mode}" + (" (forced)" if force else "")
                                    + f": {why}")
            self._set_armed(True)
            self.armed_t = now
            self._event(now, f"armed in {self.mode}" + (" (forced)" if force else ""))
            return R.MAV_RESULT_ACCEPTED
        if self.landed or force:
            if self.armed:
                self._disarm(now, "disarmed" + (" (forced)" if force else ""))
            return R.MAV_RESULT_ACCEPTED
        return self._reject(now, "disarming rejected: in the air (not forced)")

    def _rules_command(self, m, now: float) -> int | None:
        """The result of a mode or arming command, None for other commands."""
        cmd = int(m.command)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            return self._set_mode_command(m, now)
        if cmd == mavlink.MAV_CMD_NAV_LAND:
            return self._commanded_mode("LAND", now)
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm_command(m, now)
        return None
