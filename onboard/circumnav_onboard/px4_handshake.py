"""PX4's offboard entry (parameters, setpoint stream, OFFBOARD, arming, takeoff) step by step
without blocking (:class:`OffboardHandshake`), and the way out of OFFBOARD when the runtime
gives up (:class:`ModeExit`: Hold, or Land when Hold is refused).

The sequence and why its timings are what they are: see :mod:`.px4`.
"""

from __future__ import annotations

import math

from .mavlink_io import mavlink
from .px4_link import Px4Link
from .px4_modes import PX4_AUTO_SUB_LAND, PX4_AUTO_SUB_LOITER, PX4_MAIN_MODE_AUTO, PX4_MAIN_MODE_OFFBOARD
from .px4_params import ParamSetter

__all__ = ["OffboardHandshake", "ModeExit"]


#: final refusals; PX4 itself answers TEMPORARILY_REJECTED (retried) to a refused mode or arming
#: request, and never DENIED, but other autopilots and older PX4 releases do
_BAD_ACK = (mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_FAILED, mavlink.MAV_RESULT_UNSUPPORTED)


class OffboardHandshake:
    """Non-blocking entry into OFFBOARD, arming and takeoff; call :meth:`step` every control
    tick *after* this tick's setpoint was sent (keep streaming setpoints at the loop rate).

    stream_s defaults to 1.5 s, not PX4's bare 1 s: PX4 counts the second from its own
    receipt of the first setpoint, so asking at exactly 1.0 s races with link latency.

    States: "params" (the parameters the runtime relies on, :data:`.px4_params.REQUIRED_PARAMS`,
    set and confirmed from PX4's PARAM_VALUE; skipped with ``params={}``) -> "streaming"
    (waiting for stream_s of unbroken setpoint stream) -> "request_offboard" (DO_SET_MODE
    OFFBOARD, resent every retry_s until the HEARTBEAT shows OFFBOARD; TEMPORARILY_REJECTED,
    PX4's answer to any refused request, just means "retry") -> "arming" (ARM, never forced:
    PX4 runs its pre-arm checks for MAVLink arming even with 21196; resent every retry_s until
    COMMAND_ACK ACCEPTED and the armed flag in the HEARTBEAT) -> "takeoff" (PX4 gives no
    thrust until the setpoint climbs, then 1 s spool-up and a 3 s ramp: wait until the
    altitude is within ``takeoff_tol_m`` of ``takeoff_alt_m``; None skips the wait) ->
    "active". "failed" (``reason`` set) after timeout_s without reaching "active", on an ACK
    DENIED/FAILED/UNSUPPORTED, when the vehicle disarms before "active" (PX4's auto-disarm:
    about 11 s armed without takeoff), or when the HEARTBEAT shows the vehicle left OFFBOARD
    or disarmed after the mode was confirmed (the offboard-loss failsafe, a pilot, PX4's
    disarm after landing). ``failsafe_mode`` is the mode PX4 was then in. "handed_over"
    (:meth:`hand_over`): the runtime itself sends the vehicle to Hold or Land.

    Once failed, the handshake never starts again: the caller must stop streaming setpoints,
    because PX4 re-enters OFFBOARD by itself (within 0.2 s) when setpoints come back after its
    offboard-loss failsafe, a re-engagement nobody asked for.

    ``events`` lists (time, name) in order: params_set (params_confirmed), first_setpoint,
    request_offboard (request_offboard_retry, offboard_ack), offboard_confirmed, arm_sent
    (arm_retry), arm_ack, armed, takeoff_done, active; and offboard_lost / failed."""

    TERMINAL = ("active", "failed", "handed_over")

    def __init__(self, link: Px4Link, *, stream_s: float = 1.5, retry_s: float = 0.5,
                 timeout_s: float = 30.0, params: dict | None = None, takeoff_alt_m: float | None = None,
                 takeoff_tol_m: float = 0.3):
        self.link = link
        self.stream_s, self.retry_s, self.timeout_s = float(stream_s), float(retry_s), float(timeout_s)
        self.param_setter = ParamSetter(link, params, retry_s=retry_s, timeout_s=min(10.0, timeout_s))
        self.takeoff_alt_m = None if takeoff_alt_m is None else float(takeoff_alt_m)
        self.takeoff_tol_m = float(takeoff_tol_m)
        self.state = "params" if self.param_setter.state == "setting" else "streaming"
        self.reason: str | None = None
        self.failsafe_mode: str | None = None
        self.events: list[tuple[float, str]] = []
        self._t_begin: float | None = None
        self._first_logged = False
        self._mode_first_t = self._mode_last_t = None
        self._mode_tries = 0
        self._mode_acked = False
        self._arm_first_t = self._arm_last_t = None
        self._arm_tries = 0
        self._arm_ack_t: float | None = None
        self._armed_t: float | None = None
        self._active_t: float | None = None

    def _event(self, t, name):
        self.events.append((float(t), name))

    def _fail(self, now, reason):
        self.state, self.reason = "failed", reason
        self._event(now, "failed")

    def event_time(self, name: str) -> float | None:
        """The time of the first event called name, or None."""
        return next((t for t, n in self.events if n == name), None)

    def seconds(self) -> float | None:
        """From the start (first step) to "active"; None if not active."""
        t = self.event_time("active")
        return None if t is None or self._t_begin is None else t - self._t_begin

    def _ack_since(self, command: int, t0: float):
        a = self.link.acks.get(command)
        return a if a is not None and a[1] >= t0 else None

    def hand_over(self, now: float) -> None:
        """The runtime itself takes the vehicle out of OFFBOARD (Hold/Land, :class:`ModeExit`):
        from now on leaving OFFBOARD is expected, not an offboard loss (state "handed_over")."""
        if self.state != "failed":
            self.state = "handed_over"
            self._event(now, "handed_over")

    def step(self, now: float | None = None) -> str:
        link = self.link
        now = link._now(now)
        if self.state in ("failed", "handed_over"):
            return self.state
        if self.state == "active":
            if link.t_heartbeat > self._active_t and (
                    link.vehicle_main_mode != PX4_MAIN_MODE_OFFBOARD or not link.armed):
                self.failsafe_mode = link.vehicle_mode
                self._event(now, "offboard_lost")
                self._fail(now, f"vehicle left OFFBOARD/armed: mode {link.vehicle_mode}, armed {link.armed}")
            return self.state
        if self._t_begin is None:
            self._t_begin = now
        if now - self._t_begin > self.timeout_s:
            self._fail(now, f"timeout ({self.timeout_s:g} s) in state {self.state}")
            return self.state
        return getattr(self, "_step_" + self.state)(link, now)

    def _step_params(self, link, now):
        first = self.param_setter._t_begin is None
        st = self.param_setter.step(now)
        if first:
            self._event(now, "params_set")
        if st == "failed":
            self._fail(now, self.param_setter.reason)
        elif st == "done":
            self._event(now, "params_confirmed")
            self.state = "streaming"
        return self.state

    def _step_streaming(self, link, now):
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

    def _step_request_offboard(self, link, now):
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
        elif now - self._mode_last_t >= self.retry_s:
            # resent while unconfirmed: after an ACCEPTED too (the HEARTBEAT may show another mode)
            link.request_mode(PX4_MAIN_MODE_OFFBOARD, 0, now, confirmation=min(self._mode_tries, 255))
            self._mode_tries += 1
            self._mode_last_t = now
            self._event(now, "request_offboard_retry")
        return self.state

    def _step_arming(self, link, now):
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
                self._event(now, "armed")
                self._armed_t = now
                self.state = "takeoff"
                return self._step_takeoff(link, now)
        elif now - self._arm_last_t >= self.retry_s:
            link.arm(now, confirmation=min(self._arm_tries, 255))
            self._arm_tries += 1
            self._arm_last_t = now
            self._event(now, "arm_retry")
        return self.state

    def _step_takeoff(self, link, now):
        if link.t_heartbeat > self._armed_t and (not link.armed or link.vehicle_main_mode != PX4_MAIN_MODE_OFFBOARD):
            self.failsafe_mode = link.vehicle_mode
            if link.vehicle_main_mode != PX4_MAIN_MODE_OFFBOARD:
                self._event(now, "offboard_lost")  # armed and taking off: an offboard loss like any other
            self._fail(now, f"vehicle left OFFBOARD/armed during takeoff (auto-disarm?): mode {link.vehicle_mode}, "
                            f"armed {link.armed}")
            return self.state
        z = float(link.telemetry.pos_enu[2])
        if self.takeoff_alt_m is None or (math.isfinite(z) and z >= self.takeoff_alt_m - self.takeoff_tol_m):
            self._event(now, "takeoff_done")
            self.state = "active"
            self._active_t = now
            self._event(now, "active")
        return self.state


class ModeExit:
    """Leave OFFBOARD for Hold, or for Land when Hold is refused: PX4 refuses Hold
    (TEMPORARILY_REJECTED) on a multicopter without a global position, e.g. indoors on VIO.

    :meth:`start` sends DO_SET_MODE Hold; :meth:`step` (every tick) checks the reply: an ACK
    other than ACCEPTED, or none within ``ack_timeout_s``, sends Land instead (retried every
    ``ack_timeout_s``; an accepted request gets 2 s more for the HEARTBEAT to show it). ``state``: "idle" -> "hold_requested" -> ("land_requested") -> "done"
    when the HEARTBEAT shows the vehicle out of OFFBOARD (HOLD or LAND), or disarmed. The caller
    keeps streaming hold setpoints until "done" (so a refused request never leaves the vehicle
    without setpoints in OFFBOARD), then stops. ``events``: (time, name, detail)."""

    def __init__(self, link: Px4Link, *, ack_timeout_s: float = 1.0):
        self.link = link
        self.ack_timeout_s = float(ack_timeout_s)
        self.state = "idle"
        self.events: list[tuple[float, str, str]] = []
        self._t_req = None

    def start(self, now: float, why: str = "") -> None:
        if self.state != "idle":
            return
        self.state = "hold_requested"
        self._t_req = now
        self.link.request_hold(now)
        self.events.append((now, "hold_requested", why))

    def _done(self) -> bool:
        lk = self.link
        return lk.t_heartbeat >= self._t_req and (
            not lk.armed or (lk.vehicle_main_mode == PX4_MAIN_MODE_AUTO
                             and lk.vehicle_sub_mode in (PX4_AUTO_SUB_LOITER, PX4_AUTO_SUB_LAND)))

    def step(self, now: float) -> str:
        if self.state in ("idle", "done"):
            return self.state
        if self._done():
            self.state = "done"
            self.events.append((now, "mode_exit_done", self.link.vehicle_mode))
            return self.state
        ack = self._ack_since(now)
        refused = ack is not None and ack[0] != mavlink.MAV_RESULT_ACCEPTED
        # accepted: the mode shows in the next HEARTBEAT (1 Hz on PX4's onboard link), so wait longer
        wait = self.ack_timeout_s + (2.0 if ack is not None and not refused else 0.0)
        if refused or now - self._t_req >= wait:
            if self.state == "hold_requested":
                self.events.append((now, "hold_refused", f"MAV_RESULT {ack[0]}" if refused else "no reply"))
            self.state = "land_requested"
            self._t_req = now
            self.link.request_land(now)
            self.events.append((now, "land_requested", "Hold refused"))
        return self.state

    def _ack_since(self, now):
        a = self.link.acks.get(mavlink.MAV_CMD_DO_SET_MODE)
        return a if a is not None and a[1] >= self._t_req else None
