"""The point-mass model of the SITL test vehicle (:class:`circumnav_jax.sitl.test_vehicle.TestVehicle`):
its state, the flight modes' control law and the physics, without the MAVLink side (which sets
the mode, arming and the stored setpoint from the companion's messages).

Physics (:meth:`PointMassVehicle.physics_step`): a double integrator p' = v, v' = a +
disturbance. Per axis, in OFFBOARD, with the stored setpoint: a = a_ff (if set) + kv * (v_sp
(if set, else 0) + kp * (p_sp - p) (if set) - v) when a velocity or a position is set
(the PX4 cascade: position P loop -> velocity P loop -> acceleration), an axis with
nothing set brakes (a = -kv v); HOLD holds the position where Hold began; the acceleration
vector is clipped to a_max. Disarmed on the ground: no motion; the ground (z_ned >=
ground) stops any descent. Yaw follows a yaw setpoint at rate wrap(yaw_sp - yaw) / 0.3 s,
clipped to 3 rad/s.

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
YAW_RATE_MAX = 3.0  # rad/s
YAW_TAU = 0.3  # s
GRAVITY = 9.81


class PointMassVehicle:
    """The state and physics of a point-mass multicopter (see the module docstring).

    Args:
      position_ned: where it stands (m, NED); position_ned[2] is the ground height.
      yaw_ned: its initial heading (rad, NED).
      vio_sigma: std of the reported position's random-walk drift per 0.1 s (m, x and y).
      seed: seed of the drift's numpy Generator.
      kv, kp: velocity and position loop gains (1/s); a_max: acceleration limit (m/s^2).

    ``mode`` ("HOLD", "LAND" or "OFFBOARD"), ``armed``, ``crashed`` and the stored setpoint
    (``sp_pos``, ``sp_vel``, ``sp_acc``, ``sp_yaw``; NaN = not set) are set from outside (the
    MAVLink side); ``_t_last`` is the time stamped on events of a ``physics_step`` without ``now``.
    """

    def __init__(self, position_ned=(0.0, 0.0, 0.0), yaw_ned: float = 0.0, vio_sigma: float = 0.0,
                 seed: int = 0, kv: float = 2.0, kp: float = 1.0, a_max: float = 5.0):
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

        self.mode = "HOLD"
        self.armed = False
        self.crashed = False
        self.hold_pos = self.p.copy()
        self.events: list[tuple[float, str]] = []
        # the stored setpoint: NaN = not set
        self.sp_pos = np.full(3, np.nan)
        self.sp_vel = np.full(3, np.nan)
        self.sp_acc = np.full(3, np.nan)
        self.sp_yaw = math.nan
        self._t_last = 0.0

    def _event(self, t, text):
        self.events.append((float(t), text))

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
        if mode in ("HOLD", "LAND"):
            self.hold_pos = self.p.copy()

    # -- physics -----------------------------------------------------------------------------
    def _control(self) -> tuple[np.ndarray, float]:
        """(commanded acceleration NED, yaw setpoint or NaN) for the current mode."""
        if self.mode == "OFFBOARD":
            a = np.zeros(3)
            for i in range(3):
                pos, vel, acc = self.sp_pos[i], self.sp_vel[i], self.sp_acc[i]
                has_p, has_v, has_a = math.isfinite(pos), math.isfinite(vel), math.isfinite(acc)
                if has_p or has_v:
                    v_sp = (vel if has_v else 0.0) + (self.kp * (pos - self.p[i]) if has_p else 0.0)
                    a[i] = (acc if has_a else 0.0) + self.kv * (v_sp - self.v[i])
                elif has_a:
                    a[i] = acc
                else:
                    a[i] = -self.kv * self.v[i]
            return a, self.sp_yaw
        if self.mode == "LAND":
            a = self.kv * (self.kp * (self.hold_pos - self.p) - self.v)
            a[2] = self.kv * (LAND_SPEED - self.v[2])
            return a, math.nan
        # HOLD
        return self.kv * (self.kp * (self.hold_pos - self.p) - self.v), math.nan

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
                self.v[:] = 0.0
                self.p[2] = self.ground_z
                return
            a = np.array([0.0, 0.0, GRAVITY]) + d  # disarmed in the air: falls
        else:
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
            if self.on_ground and a[2] >= 0.0:  # resting on the ground: no sliding, no sinking
                self._touch_down(now)
                return
        self.v += a * dt
        self.p += self.v * dt
        if self.p[2] >= self.ground_z:
            self._touch_down(now)

    def _touch_down(self, now):
        self.p[2] = self.ground_z
        self.v[:] = 0.0
        if self.armed and self.mode == "LAND":
            self.armed = False
            self._event(now, "landed: disarmed")
