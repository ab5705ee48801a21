"""PX4's offboard entry and arming, step by step without blocking (:class:`OffboardHandshake`).

The sequence and why its timings are what they are: see :mod:`.px4`.
"""

from __future__ import annotations

from .mavlink_io import mavlink
from .px4_link import Px4Link
from .px4_modes import PX4_MAIN_MODE_OFFBOARD

__all__ = ["OffboardHandshake"]


_BAD_ACK = (mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_FAILED, mavlink.MAV_RESULT_UNSUPPORTED)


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
