"""The models of the SITL world (:mod:`circumnav_jax.sitl.world`) in NumPy and plain Python
floats (called at up to 200 Hz), each the simulator's model named in its docstring: the
target's path reference and walk, the stereo visibility test and detection, the agents'
start poses and the ENU -> NED yaw conversion.

Frames: the world is ENU (x east, y north); the vehicles are NED: x_enu = y_ned,
y_enu = x_ned, yaw_enu = pi/2 - yaw_ned.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from circumnav_jax.numerics.angles import wrap_angle_np

__all__ = ["PathReference", "is_visible", "initial_poses", "enu_to_ned_yaw", "TargetWalker", "stereo_detection"]


SIM_DT = 0.1  # the closed-loop simulator's step, whose disturbance diffusion the world matches


class PathReference:
    """:func:`circumnav_jax.sim.closed_loop.waypoint_reference` in plain Python floats (called at
    200 Hz): position and velocity at arc length speed * t along the waypoints, clipped at the end."""

    def __init__(self, waypoints, speed):
        self.wp = [(float(x), float(y)) for x, y in np.asarray(waypoints, float).reshape(-1, 2)]
        self.speed = float(speed)
        self.seg = [(b[0] - a[0], b[1] - a[1]) for a, b in zip(self.wp[:-1], self.wp[1:])]
        self.lens = [math.hypot(dx, dy) for dx, dy in self.seg]
        self.cum = [0.0]
        for length in self.lens:
            self.cum.append(self.cum[-1] + length)

    def __call__(self, t: float):
        cum = self.cum
        s = min(max(self.speed * t, 0.0), cum[-1])
        idx = min(max(bisect.bisect_right(cum, s) - 1, 0), len(self.seg) - 1)
        length = self.lens[idx]
        dx, dy = (self.seg[idx][0] / length, self.seg[idx][1] / length) if length > 0 else (0.0, 0.0)
        p = np.array([self.wp[idx][0] + (s - cum[idx]) * dx, self.wp[idx][1] + (s - cum[idx]) * dy])
        moving = s < cum[-1] and self.speed > 0
        v = np.array([self.speed * dx, self.speed * dy]) if moving else np.zeros(2)
        return p, v


def is_visible(px, py, psi, tx, ty, circles, boxes, fov, max_range) -> bool:
    """:func:`circumnav_jax.sim.visibility.is_visible_xy` for one quadrotor in plain Python floats:
    field of view about the yaw psi (ENU), range, and no occluder (circles (cx, cy, r), boxes
    (cx, cy, half_length, half_width, angle)) on the segment to the target."""
    rx, ry = tx - px, ty - py
    if abs(float(wrap_angle_np(math.atan2(ry, rx) - psi))) > 0.5 * fov or math.hypot(rx, ry) > max_range:
        return False
    nn = max(rx * rx + ry * ry, 1e-300)
    for cx, cy, r in circles:
        t = min(max(((cx - px) * rx + (cy - py) * ry) / nn, 0.0), 1.0)
        dx, dy = px + t * rx - cx, py + t * ry - cy
        if dx * dx + dy * dy < r * r:
            return False
    for cx, cy, hl, hw, ang in boxes:
        cs, sn = math.cos(ang), math.sin(ang)
        pa = (cs * (px - cx) + sn * (py - cy), -sn * (px - cx) + cs * (py - cy))
        pb = (cs * (tx - cx) + sn * (ty - cy), -sn * (tx - cx) + cs * (ty - cy))
        t_enter, t_exit = 0.0, 1.0
        for a_, b_, h in ((pa[0], pb[0], hl), (pa[1], pb[1], hw)):  # slab test per box axis
            d = b_ - a_
            if abs(d) > 1e-300:
                t1, t2 = (-h - a_) / d, (h - a_) / d
                t_enter, t_exit = max(t_enter, min(t1, t2)), min(t_exit, max(t1, t2))
            elif abs(a_) >= h:
                t_enter = math.inf
        if t_enter < t_exit and hl > 0 and hw > 0:
            return False
    return True


def initial_poses(n: int, target_start, radius: float = 3.0):
    """The study's start: n agents on a half circle of ``radius`` about the target's start
    (angles linspace(-pi/2, pi/2, n) + pi), yaw toward the target. ENU positions (n, 2), yaws (n,)."""
    p0 = np.asarray(target_start, float)
    ang = (np.linspace(-np.pi / 2, np.pi / 2, n) if n > 1 else np.zeros(1)) + np.pi
    pos = p0 + radius * np.stack([np.cos(ang), np.sin(ang)], -1)
    yaw = np.arctan2(p0[1] - pos[:, 1], p0[0] - pos[:, 0])
    return pos, yaw


def enu_to_ned_yaw(yaw_enu):
    return wrap_angle_np(np.pi / 2 - np.asarray(yaw_enu, float))


class TargetWalker:
    """The simulator's walking target in NumPy: tracks the path reference (at the start of each
    step) with kp/kv and white acceleration jitter; still at its start before t0."""

    def __init__(self, waypoints, speed=0.5, jitter=0.05, kp=1.0, kv=2.0, tau=0.0):
        self.waypoints = np.asarray(waypoints, float)
        self.speed, self.jitter, self.kp, self.kv = float(speed), float(jitter), float(kp), float(kv)
        self._ref = PathReference(self.waypoints, self.speed)
        self.start = self.reference(0.0)[0]
        self.p = self.start.copy()
        self.v = np.zeros(2)
        self.started = False
        self.place(tau)

    def place(self, tau):
        """tau >= 0 (a world started after t0): on the path already, at its reference at tau."""
        if tau >= 0:
            self.p, self.v = (a.copy() for a in self.reference(tau))
            self.started = True

    def reference(self, tau):
        return self._ref(tau)

    def step(self, tau, h, w):
        """Advance from tau to tau + h (tau < 0: held at the start); ``w`` (2,) standard normals."""
        if tau < 0:
            return
        if not self.started:  # t0: the simulator's initial target state (p_ref(0), v_ref(0))
            self.p, self.v = (a.copy() for a in self.reference(0.0))
            self.started = True
        (rx, ry), (rvx, rvy) = self.reference(tau)
        px, py, vx, vy = float(self.p[0]), float(self.p[1]), float(self.v[0]), float(self.v[1])
        j = self.jitter * math.sqrt(SIM_DT / h)
        ux = self.kp * (rx - px) + self.kv * (rvx - vx) + j * float(w[0])
        uy = self.kp * (ry - py) + self.kv * (rvy - vy) + j * float(w[1])
        self.p = np.array([px + h * vx, py + h * vy])
        self.v = np.array([vx + h * ux, vy + h * uy])

    def begin(self):
        """Called at tau = 0 before the first row: the target state the simulator starts from."""
        if not self.started:
            self.p, self.v = (a.copy() for a in self.reference(0.0))
            self.started = True


def _tuples(table, width):
    if isinstance(table, list) and all(isinstance(r, tuple) for r in table):
        return table
    return [tuple(map(float, r)) for r in np.asarray(table, float).reshape(-1, width)]


def stereo_detection(p_i, yaw_i, p_0, nz, stereo: dict, circles, boxes):
    """(visible, q (2,), R_q upper triangle (3,)) as closed_loop's ``stereo`` (ENU, yaw in ENU)."""
    p_i, p_0 = np.asarray(p_i, float), np.asarray(p_0, float)
    circles, boxes = _tuples(circles, 3), _tuples(boxes, 5)
    if not is_visible(float(p_i[0]), float(p_i[1]), float(yaw_i), float(p_0[0]), float(p_0[1]), circles, boxes,
                      stereo["fov"], stereo["max_range"]):
        return False, np.zeros(2), np.array([1.0, 0.0, 1.0])
    rel = p_i - p_0
    q = rel + (stereo["sigma0"] + stereo["k_range"] * float(rel @ rel)) * np.asarray(nz, float)
    r = (stereo["sigma0"] + stereo["k_range"] * float(q @ q)) ** 2
    return True, q, np.array([r, 0.0, r])


class _Rows:
    """Append-only columns in preallocated arrays (doubling when full): a snapshot is a slice
    copy, cheap enough to take inside the real-time loop."""

    def __init__(self, spec: dict, capacity: int = 1024):
        self.spec = spec
        self.n = 0
        self.cols = {k: np.zeros((max(int(capacity), 1),) + shape, dtype) for k, (shape, dtype) in spec.items()}

    def __len__(self):
        return self.n

    def append(self, **values):
        if self.n == len(self.cols["t"]):
            self.cols = {k: np.concatenate([c, np.zeros_like(c)]) for k, c in self.cols.items()}
        for k, c in self.cols.items():
            c[self.n] = values[k]
        self.n += 1

    def snapshot(self, n_rows=None) -> dict:
        m = self.n if n_rows is None else min(int(n_rows), self.n)
        cols = self.cols  # the columns of this moment (a concurrent doubling replaces the dict)
        return {k: c[:m].copy() for k, c in cols.items()}
