"""The PX4 parameters the runtime relies on (:data:`REQUIRED_PARAMS`, each with why), their
MAVLink encoding, and :class:`ParamSetter`, which sets and confirms them without blocking.

PX4 (MAVLink parameter protocol, "bytewise" encoding: MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
sends an INT32 parameter as the int32's four bytes reinterpreted as the float32 ``param_value``;
REAL32 ones as the float. A PARAM_SET is answered with a PARAM_VALUE carrying the value now
in force (the old one when refused); an unknown name gets no answer.

Why these values (measured on PX4 main 752ecd3, SITL SIH; the same on a real vehicle):

- ``COM_OBL_RC_ACT = 4`` (Land): what PX4 does when the setpoint stream stops in OFFBOARD (a
  crashed runtime). The default 0 (Position mode) without an RC transmitter lost 1.7 m of
  altitude in 3 s; Hold (5) needs a global position (GPS), which an indoor VIO vehicle lacks,
  and PX4 then falls back to Land anyway. Land only needs the altitude and descends slowly.
- ``COM_OF_LOSS_T = 1.0`` s: the age of the last setpoint at which OFFBOARD is lost (PX4's
  default, set explicitly): 10 missed periods of the 10 Hz loop.
- ``COM_RC_IN_MODE = 4``: no stick input (no RC, no MAVLink joystick) is expected, so PX4
  never waits for one and no RC-loss failsafe can fire in OFFBOARD.
- ``NAV_DLL_ACT = 0``: no action on a ground-station data-link loss; the companion link is
  watched by COM_OF_LOSS_T, and a swarm flies without a ground station.
- ``COM_DISARM_LAND = 2.0`` s: disarm 2 s after landing is detected (after a failsafe Land the
  motors stop by themselves).
- ``COM_DISARM_PRFLT = 10.0`` s: armed but not taking off, PX4 disarms after COM_SPOOLUP_TIME +
  this (about 11 s); the runtime asks to climb as soon as it is armed, so it never gets there.
"""

from __future__ import annotations

import math
import struct

from .mavlink_io import mavlink

__all__ = ["REQUIRED_PARAMS", "PARAM_REASONS", "encode_param", "decode_param", "ParamSetter"]

INT32, REAL32 = mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_REAL32

#: name -> (value, MAVLink type)
REQUIRED_PARAMS: dict[str, tuple[float, int]] = {
    "COM_OBL_RC_ACT": (4, INT32),
    "COM_OF_LOSS_T": (1.0, REAL32),
    "COM_RC_IN_MODE": (4, INT32),
    "NAV_DLL_ACT": (0, INT32),
    "COM_DISARM_LAND": (2.0, REAL32),
    "COM_DISARM_PRFLT": (10.0, REAL32),
}

PARAM_REASONS = {
    "COM_OBL_RC_ACT": "offboard loss -> Land (Position mode loses altitude without RC; Hold needs GPS)",
    "COM_OF_LOSS_T": "offboard lost 1.0 s after the last setpoint",
    "COM_RC_IN_MODE": "no stick input expected: no RC-loss failsafe",
    "NAV_DLL_ACT": "no action on a ground-station link loss",
    "COM_DISARM_LAND": "disarm 2 s after landing",
    "COM_DISARM_PRFLT": "disarm 10 s after arming without takeoff (the runtime climbs at once)",
}


def encode_param(value, ptype: int) -> float:
    """The float32 ``param_value`` for a value of this MAVLink type (bytewise for INT32)."""
    if ptype == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_param(param_value: float, ptype: int):
    """The value of a PARAM_VALUE (int for INT32, float otherwise)."""
    if ptype == INT32:
        return struct.unpack("<i", struct.pack("<f", float(param_value)))[0]
    return float(param_value)


def _same(a, b, ptype) -> bool:
    if ptype == INT32:
        return int(a) == int(b)
    return math.isclose(float(a), float(b), rel_tol=1e-6, abs_tol=1e-6)


class ParamSetter:
    """Sets ``params`` {name: (value, type)} on the autopilot and confirms each from its
    PARAM_VALUE; call :meth:`step` every tick. ``state``: "setting" -> "done", or "failed"
    (``reason``: the names not confirmed after ``timeout_s``, with the values PX4 reported).
    Each unconfirmed PARAM_SET is resent every ``retry_s``."""

    def __init__(self, link, params: dict | None = None, *, retry_s: float = 0.5, timeout_s: float = 10.0):
        self.link = link
        self.params = dict(REQUIRED_PARAMS if params is None else params)
        self.retry_s, self.timeout_s = float(retry_s), float(timeout_s)
        self.state = "setting" if self.params else "done"
        self.reason: str | None = None
        self.confirmed: dict[str, object] = {}
        self._t_begin = None
        self._t_sent = -math.inf

    def step(self, now: float) -> str:
        if self.state != "setting":
            return self.state
        if self._t_begin is None:
            self._t_begin = now
        for name, (value, ptype) in self.params.items():
            got = self.link.params.get(name)
            if got is not None and got[2] >= self._t_begin and _same(got[0], value, ptype):
                self.confirmed[name] = got[0]
        todo = [n for n in self.params if n not in self.confirmed]
        if not todo:
            self.state = "done"
            return self.state
        if now - self._t_begin > self.timeout_s:
            seen = {n: self.link.params.get(n, (None,))[0] for n in todo}
            self.state, self.reason = "failed", f"PX4 parameters not confirmed after {self.timeout_s:g} s: {seen}"
            return self.state
        if now - self._t_sent >= self.retry_s:
            for n in todo:
                value, ptype = self.params[n]
                self.link.set_param(n, value, ptype, now=now)
            self._t_sent = now
        return self.state
