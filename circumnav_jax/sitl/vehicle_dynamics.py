"""The point-mass model of the SITL test vehicle (:class:`circumnav_jax.sitl.test_vehicle.TestVehicle`):
its state, the flight modes' control law, the takeoff sequence and the physics, without the
MAVLink side or PX4's commander rules (:mod:`circumnav_jax.sitl.vehicle_rules`), which set the
mode, arming and the stored setpoint.

Physics (:meth:`PointMassVehicle.physics_step`): a double integrator p' = v, v' = a +
disturbance. Per axis, in OFFBOARD, with the stored setpoint: a = a_ff (if set) + kv * (v_sp
- v), v_sp = v_set (if set, else 0) + kp * (p_sp - p) (if set), when a velocity or a position
is set (the PX4 cascade: position P loop -> velocity P loop -> acceleration); an axis with
nothing set brakes (a = -kv v). The upward velocity setpoint is limited to 1.5 m/s
(MPC_Z_VEL_MAX_UP), during the takeoff ramp to less (below). HOLD holds the position where
Hold began; LAND holds that horizontal position and descends at 0.7 m/s; POSCTL (Position
mode without RC sticks: what PX4's offboard-loss action 0 gives) holds it and descends at
0.6 m/s (real PX4 lost 1.7 m in 3 s). The acceleration vector is clipped to a_max.

Ground, takeoff, landing (PX4's TakeoffHandling and land detector, simplified): the vehicle
is ``landed`` until it leaves the ground (z_ned < ground). Landed and armed, it has no thrust
and does not move (no yaw either) until the setpoint asks to climb: in OFFBOARD a z position
setpoint more than 0.1 m above the ground or an upward vz. Then COM_SPOOLUP_TIME (1 s) of
spool-up without motion, then the MPC_TKO_RAMP_T (3 s) ramp during which the upward velocity
limit rises linearly from 0 to 1.5 m/s, then normal flight. The spool-up and the ramp run on
the integrated dt (physics time). Touching the ground again (in any mode) makes it landed
(``touchdown_t``, an event); a climb request then ramps again (the motors already spin: no
spool-up). Disarmed: landed, no motion; disarmed in the air it falls. The ground stops any
descent; resting on it there is no sliding.

Yaw follows the yaw setpoint at rate wrap(yaw_sp - yaw) / 0.3 s, clipped to 3 rad/s. In
OFFBOARD the yaw setpoint is the setpoint's yaw, or, when the setpoint ignores the yaw, the
latched ``yaw_hold`` (set by the MAVLink side: the yaw when the first yaw-ignoring setpoint
arrived), so the yaw is held and corrected back. In the other modes the yaw rate is 0.

VIO drift: the reported LOCAL_POSITION_NED x, y = truth + a random walk whose increment
per 0.1 s has standard deviation vio_sigma (numpy Generator(seed); advanced in
physics_step, scaled by sqrt(dt / 0.1)). Velocity and yaw are reported true.
"""

from __future__ import annotations

import math

import numpy as np

from circumnav_onboard.px4 import wrap_pi

__all__ = ["PointMassVehicle"]

LAND_SPEED = 0.7  # m/s
POSCTL_SINK = 0.6  # m/s: Position mode without RC sticks (measured on PX4 SITL SIH)
Z_VEL_MAX_UP = 1.5  # m/s, PX4 MPC_Z_VEL_MAX_UP
CLIMB_REQUEST_M = 0.1  # a z position setpoint this far above the ground asks to take off
YAW_RATE_MAX = 3.0  # rad/s
YAW_TAU = 0.3  # s
GRAVITY = 9.81
_DYN_DEFAULTS = {"COM_SPOOLUP_TIME": 1.0, "MPC_TKO_RAMP_T": 3.0}


class PointMassVehicle:
    """The state and physics of a point-mass multicopter (see the module docstring).

    Args:
      position_ned: where it stands (m, NED); position_ned[2] is the ground height.
      yaw_ned: its initial heading (rad, NED).
      vio_sigma: std of the reported position's random-walk drift per 0.1 s (m, x and y).
      seed: seed of the drift's numpy Generator.
      kv, kp: velocity and position loop gains (1/s); a_max: acceleration limit (m/s^2).

    ``mode`` ("POSCTL", "HOLD", "LAND" or "OFFBOARD"), ``armed``, ``crashed``, ``yaw_hold`` and
    the stored setpoint (``sp_pos``, ``sp_vel``, ``sp_acc``, ``sp_yaw``; NaN = not set) are set
    from outside (the MAVLink side); ``landed``, ``took_off`` (since arming), ``touchdown_t``
    and ``takeoff_state`` ("idle", "spoolup", "ramp", "flight", "ready") here. ``_t_last`` is
    the time stamped on events of a ``physics_step`` without ``now``.
    """

    def __init__(self, position_ned=(0.0, 0.0, 0.0), yaw_ned: float = 0.0, vio_sigma: float = 0.0,
                 seed: int = 0, kv: float = 2.0, kp: float = 1.0, a_max: float = 5.0, accel_tau: float = 0.0):
        self.p = np.array(position_ned, dtype=np.float64).reshape(3)
        self.ground_z = float(self.p[2])
        self.v = np.zeros(3)
        self.yaw = float(wrap_pi(yaw_ned))
        self.yaw_rate = 0.0
        self.a_cmd = np.zeros(3)  # last commanded acceleration (for the reported tilt)
        self.vio_sigma = float(vio_sigma)
        self.rng = np.random.default_rng(seed)
        self.drift = np.zeros(2)
        self.kv, self.kp, self.a_max = float(kv), float(kp), float(a_max)
        # the time constant (s) of a first-order lag between the commanded and the realised
        # horizontal acceleration (a real multicopter's attitude loop: PX4 SIH responds about
        # 0.2 s late); 0: none
        self.accel_tau = float(accel_tau)
        self.a_real = np.zeros(2)

        self.mode = "POSCTL"
        self.armed = False
        self.crashed = False
        self.hold_pos = self.p.copy()
        self.events: list[tuple[float, str]] = []
        # the stored setpoint: NaN = not set
        self.sp_pos = np.full(3, np.nan)
        self.sp_vel = np.full(3, np.nan)
        self.sp_acc = np.full(3, np.nan)
        self.sp_yaw = math.nan
        self.yaw_hold = math.nan  # the latched yaw of yaw-ignoring setpoints
        # ground and takeoff
        self.landed = True
        self.took_off = False  # left the ground since arming
        self.touchdown_t: float | None = None
        self.takeoff_state = "idle"
        self._takeoff_elapsed = 0.0  # physics seconds in the current spool-up / ramp
        self._t_last = 0.0

    def _event(self, t, text):
        self.events.append((float(t), text))

    def _param(self, name: str) -> float:
        """A PX4 parameter the model uses (COM_SPOOLUP_TIME, MPC_TKO_RAMP_T); the MAVLink side
        overrides this with its parameter table."""
        return _DYN_DEFAULTS[name]

    @property
    def truth(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(true position NED (3,), true velocity NED (3,), true yaw NED)."""
        return self.p.copy(), self.v.copy(), float(self.yaw)

    @property
    def on_ground(self) -> bool:
        return self.p[2] >= self.ground_z - 1e-6

    def _set_mode(self, mode: str, now: float, why: str = "") -> None:
        if mode != self.mode:
            self._event(now, f"mode {self.mode} -> {mode}" + (f" ({why})" if why else ""))
        self.mode = mode
        if mode in ("HOLD", "LAND", "POSCTL"):
            self.hold_pos = self.p.copy()

    def _set_armed(self, armed: bool) -> None:
        """Arm or disarm (the takeoff sequence restarts from "idle")."""
        self.armed = bool(armed)
        self.took_off = False
        self.touchdown_t = None
        self.takeoff_state = "idle" if self.landed else "flight"
        self._takeoff_elapsed = 0.0

    # -- takeoff -----------------------------------------------------------------------------
    def climb_requested(self) -> bool:
        """True if the current mode's setpoint asks to leave the ground (OFFBOARD only)."""
        if self.mode != "OFFBOARD":
            return False
        z, vz = self.sp_pos[2], self.sp_vel[2]
        return ((math.isfinite(z) and z < self.ground_z - CLIMB_REQUEST_M)
                or (math.isfinite(vz) and vz < 0.0))

    def _update_takeoff(self, dt: float, now: float) -> None:
        st = self.takeoff_state
        if st in ("idle", "ready") and self.landed and self.climb_requested():
            self.takeoff_state = "spoolup" if st == "idle" else "ramp"
            self._takeoff_elapsed = 0.0
            self._event(now, "takeoff requested: " + ("spool-up" if st == "idle" else "ramp"))
            return  # the sequence starts with the next step
        if st == "spoolup":
            self._takeoff_elapsed += dt
            if self._takeoff_elapsed >= self._param("COM_SPOOLUP_TIME") - 1e-9:
                self.takeoff_state, self._takeoff_elapsed = "ramp", 0.0
        elif st == "ramp":
            self._takeoff_elapsed += dt
            if self._takeoff_elapsed >= self._param("MPC_TKO_RAMP_T") - 1e-9:
                self.takeoff_state = "flight"

    def _vz_up_limit(self) -> float:
        """The upward velocity limit (m/s) now: ramped during the takeoff ramp."""
        if self.takeoff_state == "ramp":
            ramp = self._param("MPC_TKO_RAMP_T")
            return Z_VEL_MAX_UP * (min(1.0, self._takeoff_elapsed / ramp) if ramp > 0 else 1.0)
        return Z_VEL_MAX_UP

    # -- physics -----------------------------------------------------------------------------
    def _control(self) -> tuple[np.ndarray, float]:
        """(commanded acceleration NED, yaw setpoint or NaN) for the current mode."""
        up = self._vz_up_limit()
        if self.mode == "OFFBOARD":
            a = np.zeros(3)
            for i in range(3):
                pos, vel, acc = self.sp_pos[i], self.sp_vel[i], self.sp_acc[i]
                has_p, has_v, has_a = math.isfinite(pos), math.isfinite(vel), math.isfinite(acc)
                if has_p or has_v:
                    v_sp = (vel if has_v else 0.0) + (self.kp * (pos - self.p[i]) if has_p else 0.0)
                    if i == 2:
                        v_sp = max(v_sp, -up)
                    a[i] = (acc if has_a else 0.0) + self.kv * (v_sp - self.v[i])
                elif has_a:
                    a[i] = acc
                else:
                    a[i] = -self.kv * self.v[i]
            return a, (self.sp_yaw if math.isfinite(self.sp_yaw) else self.yaw_hold)
        a = self.kv * (self.kp * (self.hold_pos - self.p) - self.v)
        if self.mode == "LAND":
            a[2] = self.kv * (LAND_SPEED - self.v[2])
        elif self.mode == "POSCTL":
            a[2] = self.kv * (POSCTL_SINK - self.v[2])
        else:  # HOLD
            a[2] = self.kv * (max(self.kp * (self.hold_pos[2] - self.p[2]), -up) - self.v[2])
        return a, math.nan

    def physics_step(self, dt: float, disturbance_ned=(0.0, 0.0, 0.0), now: float | None = None) -> None:
        """Advance the model by dt seconds (see the module docstring)."""
        dt = float(dt)
        if self.crashed or not (dt > 0 and math.isfinite(dt)):
            return
        now = self._t_last if now is None else float(now)
        if self.vio_sigma > 0:
            self.drift += self.rng.normal(0.0, self.vio_sigma * math.sqrt(dt / 0.1), size=2)
        d = np.asarray(disturbance_ned, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(d)):
            d = np.zeros(3)
        if not self.armed:
            self.a_cmd[:] = 0.0
            self.yaw_rate = 0.0
            if self.on_ground:
                self._rest(now)
                return
            a = np.array([0.0, 0.0, GRAVITY]) + d  # disarmed in the air: falls
        else:
            self._update_takeoff(dt, now)
            if self.landed and self.takeoff_state not in ("ramp", "flight"):
                self.a_cmd[:] = 0.0  # on the ground without thrust: nothing moves
                self.yaw_rate = 0.0
                self._rest(now)
                return
            a_cmd, yaw_sp = self._control()
            n = float(np.linalg.norm(a_cmd))
            if n > self.a_max:
                a_cmd *= self.a_max / n
            self.a_cmd = a_cmd
            if math.isfinite(yaw_sp):
                rate = wrap_pi(yaw_sp - self.yaw) / YAW_TAU
                self.yaw_rate = float(np.clip(rate, -YAW_RATE_MAX, YAW_RATE_MAX))
            else:
                self.yaw_rate = 0.0
            self.yaw = float(wrap_pi(self.yaw + self.yaw_rate * dt))
            a = a_cmd + d
            if self.accel_tau > 0.0:
                self.a_real += (a_cmd[:2] - self.a_real) * (dt / (self.accel_tau + dt))
                a = a.copy()
                a[:2] = self.a_real + d[:2]
            if self.on_ground and a[2] >= 0.0:  # resting on the ground: no sliding, no sinking
                self._rest(now)
                return
        self.v += a * dt
        self.p += self.v * dt
        if self.p[2] >= self.ground_z:
            self._rest(now)
        elif self.landed and not self.on_ground:
            self.landed = False
            if self.armed:
                self.took_off = True
            self._event(now, "left the ground")

    def _rest(self, now):
        """On the ground: stopped; a touchdown if it was flying."""
        self.p[2] = self.ground_z
        self.v[:] = 0.0
        if not self.landed:
            self.landed = True
            self.touchdown_t = now
            if self.armed:
                self.takeoff_state = "ready"
                self._takeoff_elapsed = 0.0
            self._event(now, f"touchdown in {self.mode}" + ("" if self.armed else " (disarmed)"))
