"""The world process of the software-in-the-loop (SITL) run: truth, sensors and the failure.

The SITL run is N test vehicles (:class:`circumnav_jax.sitl.test_vehicle.TestVehicle`, PX4-like,
MAVLink on loopback UDP), N onboard runtimes (separate processes) and this world process,
which owns the truth: it steps the vehicles' physics, walks the target, makes every sensor
sample the simulator (:mod:`circumnav_jax.sim.closed_loop`) makes, sends each agent its samples
in the sensor-feed format (:mod:`circumnav_onboard.feed`), fails a vehicle, logs the truth
and scores it with the circumnavigation study's metrics.

Frames: the world (target, occluders, sensor samples, truth log) is ENU (x east, y north);
the vehicles are NED: x_enu = y_ned, y_enu = x_ned, yaw_enu = pi/2 - yaw_ned. Planar:
altitude plays no part in any sensor or metric.

One tick k (200 Hz, absolute deadlines t0 + k * 0.005 s in the ``time.time()`` clock, k < 0
before the formation run starts at t0), on the truth at t_k = t0 + k * 0.005:

1. every vehicle ``service()``: its MAVLink in and due telemetry/heartbeats out;
2. the failure: at t0 + fail_at_s vehicle fail_slot calls ``fail()`` (stops sending and
   moving); from then on it has no ranges, no detections and is not alive in the metrics;
3. UWB: for each link i < j with both ends alive, one raw range = horizontal distance +
   uwb_sigma N(0, 1) (+ U(low, high) with probability uwb_outlier_prob), the simulator's
   model; the same value goes to both ends (i with peer j, j with peer i), stamped t_k;
4. every 20th tick (10 Hz) each live agent's stereo detection: visible when the target is
   in the field of view about the vehicle's true yaw, within max_range and not occluded
   (the simulator's :func:`~circumnav_jax.sim.visibility.is_visible_xy`, in NumPy), then
   q = p_i - p_0 + (sigma0 + k_range range^2) N(0, I), R_q = (sigma0 + k_range |q|^2)^2 I;
   not visible: visible = 0, q = 0, R_q = I;
5. every 20th tick from t0 to t0 + duration_s a truth row (10 Hz);
6. physics: every live vehicle ``physics_step(0.005, disturbance)`` with a white horizontal
   acceleration disturbance of std accel_sigma * sqrt(0.1 / 0.005) per axis (the simulator
   adds 0.1 accel_sigma w once per 0.1 s step: the same velocity diffusion); the target
   tracks :func:`~circumnav_jax.sim.closed_loop.waypoint_reference` (reference at the start of
   the step, gains kp/kv, jitter scaled the same way), held still at its start before t0.

A tick that starts late is run at once (catch-up); a backlog of more than ``max_backlog_s``
is skipped in one physics step (counted as ``skipped_ticks``; its sensor samples and truth
rows are missing). ``overruns`` counts ticks that started more than one period late.

Entry points: :func:`run_world` (config dict, optional stop event) and
``python -m circumnav_jax.sitl.world CONFIG.json`` (ends at t0 + duration_s, or cleanly on
SIGTERM/SIGINT, writing its outputs either way). Outputs in ``out_dir``: ``truth.npz`` (also
rewritten every ``flush_every_s`` during the run, so a crash leaves data), ``world.json``
(metrics, counts, timing, events) and ``world.png`` (:func:`plot_sitl`).
"""

from __future__ import annotations

import array
import bisect
import json
import math
import os
import signal
import socket
import sys
import threading
import time

import numpy as np

__all__ = ["TICK_HZ", "REQUIRED_KEYS", "OPTIONAL_KEYS", "default_config", "validate_config", "initial_poses",
           "PathReference", "is_visible", "TargetWalker", "stereo_detection", "World", "run_world", "spacing_error_deg", "metric_series",
           "sitl_metrics", "plot_sitl", "main"]

TICK_HZ = 200
DT = 1.0 / TICK_HZ
DETECT_EVERY = 20  # ticks: 10 Hz detections
LOG_EVERY = 20  # ticks: 10 Hz truth rows
SIM_DT = 0.1  # the closed-loop simulator's step, whose disturbance diffusion the world matches

REQUIRED_KEYS = ("n_agents", "t0", "duration_s", "mav_ports", "feed_ports", "out_dir")
OPTIONAL_KEYS = ("fail_slot", "fail_at_s", "seed", "noise", "stereo", "path", "occluders", "init_radius",
                 "altitude_m", "host", "vehicle", "metrics", "flush_every_s", "max_backlog_s", "plot")
VEHICLE_KEYS = ("vio_sigma", "com_of_loss_t", "telemetry_hz", "kv", "kp", "a_max")
METRIC_KEYS = ("rho", "settle_s", "reform_tol_deg", "hold_s")


# ---- configuration ----------------------------------------------------------------------

def _study_defaults():
    """The circumnavigation study's path and occluders, the simulator's noise and stereo models."""
    from circumnav_jax.sim.open_loop import StereoParams
    from circumnav_jax.sim.scenario import NoiseParams
    from circumnav_jax.studies import circumnavigation as study

    sp = StereoParams()
    return dict(
        noise={k: float(v) for k, v in NoiseParams()._asdict().items()},
        stereo={k: float(v) for k, v in sp._asdict().items()},
        path=dict(waypoints=study.WAYPOINTS.tolist(), speed=0.5, jitter=0.05, kp=1.0, kv=2.0),
        occluders=dict(circles=study.OCCLUDERS.tolist(), boxes=[]),
    )


def default_config() -> dict:
    """Every optional key with its default (the required ones are absent)."""
    d = _study_defaults()
    return dict(fail_slot=None, fail_at_s=None, seed=0, init_radius=3.0, altitude_m=0.0, host="127.0.0.1",
                vehicle={}, metrics=dict(rho=3.0, settle_s=15.0, reform_tol_deg=10.0, hold_s=10.0),
                flush_every_s=10.0, max_backlog_s=0.25, plot=True, **d)


def _err(key, msg, value):
    return ValueError(f"config key {key!r}: {msg}, got {value!r}")


def _num(key, v, lo=None, lo_open=False, hi=None, finite=True):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _err(key, "must be a number", v)
    v = float(v)
    if finite and not math.isfinite(v):
        raise _err(key, "must be finite", v)
    if lo is not None and (v <= lo if lo_open else v < lo):
        raise _err(key, f"must be {'>' if lo_open else '>='} {lo}", v)
    if hi is not None and v > hi:
        raise _err(key, f"must be <= {hi}", v)
    return v


def _int(key, v, lo=None, hi=None):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise _err(key, "must be an integer", v)
    v = int(v)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise _err(key, f"must be an integer in [{lo}, {hi}]", v)
    return v


def _sub(key, given, defaults, allowed):
    if given is None:
        return dict(defaults)
    if not isinstance(given, dict):
        raise _err(key, "must be an object", given)
    unknown = sorted(k for k in given if k not in allowed and not k.startswith("_"))
    if unknown:
        raise ValueError(f"config key {key!r}: unknown keys {unknown}; allowed: {sorted(allowed)}")
    out = dict(defaults)
    out.update({k: v for k, v in given.items() if not k.startswith("_")})
    return out


def _table(key, v, width):
    try:
        a = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise _err(key, f"must be a list of [{width} numbers]", v) from None
    if a.size == 0:
        return np.zeros((0, width))
    if a.ndim != 2 or a.shape[1] != width or not np.all(np.isfinite(a)):
        raise _err(key, f"must be a list of [{width} finite numbers]", v)
    return a


def validate_config(config: dict) -> dict:
    """The config with every default filled in, JSON-serialisable; ValueError naming the bad key.
    Keys starting with "_" are comments."""
    if not isinstance(config, dict):
        raise ValueError(f"config must be a JSON object, got {type(config).__name__}")
    cfg = {k: v for k, v in config.items() if not k.startswith("_")}
    unknown = sorted(k for k in cfg if k not in REQUIRED_KEYS + OPTIONAL_KEYS)
    if unknown:
        raise ValueError(f"unknown config keys {unknown}; allowed: {sorted(REQUIRED_KEYS + OPTIONAL_KEYS)}")
    missing = [k for k in REQUIRED_KEYS if k not in cfg]
    if missing:
        raise ValueError(f"missing config keys {missing}")
    d = default_config()
    out = {}
    n = out["n_agents"] = _int("n_agents", cfg["n_agents"], 2, 0xFFFF)
    out["t0"] = _num("t0", cfg["t0"], lo=0.0, lo_open=True)
    out["duration_s"] = _num("duration_s", cfg["duration_s"], lo=0.0, lo_open=True)
    for key in ("mav_ports", "feed_ports"):
        ports = cfg[key]
        if not isinstance(ports, (list, tuple)) or len(ports) != n:
            raise _err(key, f"must be a list of n_agents = {n} ports", ports)
        out[key] = [_int(f"{key}[{i}]", p, 1, 65535) for i, p in enumerate(ports)]
    if len(set(out["mav_ports"] + out["feed_ports"])) != 2 * n:
        raise ValueError("config keys 'mav_ports' and 'feed_ports' must be 2 * n_agents distinct ports")
    od = cfg["out_dir"]
    if not isinstance(od, str) or not od:
        raise _err("out_dir", "must be a non-empty path", od)
    out["out_dir"] = od
    fs = cfg.get("fail_slot")
    out["fail_slot"] = None if fs is None else _int("fail_slot", fs, 0, n - 1)
    fa = cfg.get("fail_at_s")
    if out["fail_slot"] is not None:
        if fa is None:
            raise _err("fail_at_s", "is required when fail_slot is set (seconds after t0)", fa)
        out["fail_at_s"] = _num("fail_at_s", fa, lo=0.0)
    else:
        out["fail_at_s"] = None if fa is None else _num("fail_at_s", fa, lo=0.0)
    out["seed"] = _int("seed", cfg.get("seed", 0), 0, 2 ** 63 - 1)
    noise = _sub("noise", cfg.get("noise"), d["noise"], d["noise"])
    for k, v in noise.items():
        noise[k] = _num(f"noise.{k}", v, lo=0.0)
    if noise["uwb_outlier_prob"] > 1:
        raise _err("noise.uwb_outlier_prob", "must be in [0, 1]", noise["uwb_outlier_prob"])
    if noise["uwb_outlier_high"] < noise["uwb_outlier_low"]:
        raise _err("noise.uwb_outlier_high", "must be >= uwb_outlier_low", noise["uwb_outlier_high"])
    for k in ("uwb_bias_sigma", "vio_bias"):
        if noise[k] != 0:
            raise _err(f"noise.{k}", "is not modelled by the SITL world (the closed-loop simulator has none): use 0",
                       noise[k])
    out["noise"] = noise
    stereo = _sub("stereo", cfg.get("stereo"), d["stereo"], d["stereo"])
    stereo["sigma0"] = _num("stereo.sigma0", stereo["sigma0"], lo=0.0)
    stereo["k_range"] = _num("stereo.k_range", stereo["k_range"], lo=0.0)
    stereo["fov"] = _num("stereo.fov", stereo["fov"], lo=0.0, lo_open=True, hi=2 * math.pi)
    stereo["max_range"] = _num("stereo.max_range", stereo["max_range"], lo=0.0, lo_open=True)
    out["stereo"] = stereo
    path = _sub("path", cfg.get("path"), d["path"], d["path"])
    wp = _table("path.waypoints", path["waypoints"], 2)
    if wp.shape[0] < 2:
        raise _err("path.waypoints", "needs at least 2 waypoints", path["waypoints"])
    path["waypoints"] = wp.tolist()
    for k in ("speed", "jitter", "kp", "kv"):
        path[k] = _num(f"path.{k}", path[k], lo=0.0)
    out["path"] = path
    occ = _sub("occluders", cfg.get("occluders"), d["occluders"], d["occluders"])
    occ["circles"] = _table("occluders.circles", occ["circles"], 3).tolist()
    occ["boxes"] = _table("occluders.boxes", occ["boxes"], 5).tolist()
    out["occluders"] = occ
    out["init_radius"] = _num("init_radius", cfg.get("init_radius", d["init_radius"]), lo=0.0, lo_open=True)
    out["altitude_m"] = _num("altitude_m", cfg.get("altitude_m", d["altitude_m"]))
    host = cfg.get("host", d["host"])
    if not isinstance(host, str) or not host:
        raise _err("host", "must be a host name or address", host)
    out["host"] = host
    veh = _sub("vehicle", cfg.get("vehicle"), {}, VEHICLE_KEYS)
    out["vehicle"] = {k: _num(f"vehicle.{k}", v, lo=0.0) for k, v in veh.items()}
    met = _sub("metrics", cfg.get("metrics"), d["metrics"], METRIC_KEYS)
    out["metrics"] = {k: _num(f"metrics.{k}", v, lo=0.0) for k, v in met.items()}
    out["flush_every_s"] = _num("flush_every_s", cfg.get("flush_every_s", d["flush_every_s"]), lo=0.0, lo_open=True)
    out["max_backlog_s"] = _num("max_backlog_s", cfg.get("max_backlog_s", d["max_backlog_s"]), lo=DT, lo_open=True)
    plot = cfg.get("plot", d["plot"])
    if not isinstance(plot, bool):
        raise _err("plot", "must be true or false", plot)
    out["plot"] = plot
    return out


# ---- the world's models ------------------------------------------------------------------

def wrap(a):
    """Wrap to (-pi, pi] (as :func:`circumnav_jax.sim.visibility.wrap_angle`)."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def _wrap_f(a: float) -> float:
    return math.pi - (math.pi - a) % (2.0 * math.pi)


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
    if abs(_wrap_f(math.atan2(ry, rx) - psi)) > 0.5 * fov or math.hypot(rx, ry) > max_range:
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
    return wrap(np.pi / 2 - np.asarray(yaw_enu, float))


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
        if tau >= 0:  # a world started after t0: on the path already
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


def _import_onboard():
    import importlib.util

    if importlib.util.find_spec("circumnav_onboard") is None:  # the repository's onboard/, not installed
        here = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
        if here not in sys.path:
            sys.path.insert(0, here)
    from circumnav_onboard import feed

    return feed


def _default_vehicle_factory():
    _import_onboard()
    from circumnav_jax.sitl.test_vehicle import TestVehicle

    return TestVehicle


# ---- the world ---------------------------------------------------------------------------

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


class World:
    """The SITL world for a validated config (:func:`validate_config`). ``vehicle_factory``:
    the TestVehicle class or a stand-in with its constructor and API (tests)."""

    def __init__(self, cfg: dict, vehicle_factory=None):
        self.cfg = cfg
        feed = _import_onboard()
        factory = vehicle_factory or _default_vehicle_factory()
        n = self.n = cfg["n_agents"]
        self.t0 = cfg["t0"]
        self.k_end = int(round(cfg["duration_s"] / DT))
        self.noise = cfg["noise"]
        self.stereo = cfg["stereo"]
        self.circles = np.asarray(cfg["occluders"]["circles"], float).reshape(-1, 3)
        self.boxes = np.asarray(cfg["occluders"]["boxes"], float).reshape(-1, 5)
        self._circles, self._boxes = _tuples(self.circles, 3), _tuples(self.boxes, 5)
        ss = np.random.SeedSequence(cfg["seed"])
        (r_acc, r_tgt, r_uwb, r_out, r_st, r_veh) = (np.random.default_rng(s) for s in ss.spawn(6))
        self.rng_acc, self.rng_tgt, self.rng_uwb, self.rng_out, self.rng_st = r_acc, r_tgt, r_uwb, r_out, r_st
        tau_start = time.time() - self.t0
        path = cfg["path"]
        self.target = TargetWalker(path["waypoints"], path["speed"], path["jitter"], path["kp"], path["kv"],
                                   tau=tau_start if tau_start > 0 else -1.0)
        pos, yaw = initial_poses(n, self.target.start, cfg["init_radius"])
        self.init_pos, self.init_yaw = pos, yaw
        host = cfg["host"]
        self.vehicles = []
        vkw = dict(cfg["vehicle"])
        vkw.setdefault("vio_sigma", self.noise["vio_sigma"])  # the same model: a random walk, this std per 0.1 s
        try:
            for i in range(n):
                self.vehicles.append(factory(
                    i + 1, (host, cfg["mav_ports"][i]),
                    position_ned=(float(pos[i, 1]), float(pos[i, 0]), -cfg["altitude_m"]),
                    yaw_ned=float(enu_to_ned_yaw(yaw[i])), seed=int(r_veh.integers(2 ** 31)),
                    clock=time.monotonic, **vkw))
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM, socket.IPPROTO_UDP)
            self.sock.setblocking(False)
            self.senders = [feed.FeedSender((host, p), sock=self.sock) for p in cfg["feed_ports"]]
        except BaseException:
            self.close()
            raise
        self.links = [(i, j) for i in range(n) for j in range(i + 1, n)]
        self.link_samples = [0] * len(self.links)  # raw ranges made per link (each sent to both ends)
        self.alive = np.ones(n, bool)
        self.failed_at = None
        self.rows = _Rows(dict(t=((), float), wall=((), float), pos=((n, 2), float), vel=((n, 2), float),
                               yaw=((n,), float), alive=((n,), bool), target=((2,), float),
                               target_vel=((2,), float)), capacity=min(self.k_end // LOG_EVERY + 2, 1 << 14))
        self.events = []  # (tau, agent, text): mode/arming changes seen by the world, the failure
        self._last_mode = [None] * n
        self.counts = dict(ticks=0, ranges_sent=0, outliers=0, detections_sent=0,
                           detections_visible=0, overruns=0, skipped_ticks=0, truth_rows=0, flushes=0)
        self.late = array.array("d")  # seconds each tick started after its deadline
        self.work = array.array("d")  # seconds of work per tick
        self._flush_thread = None
        self._flush_error = None

    # -- helpers ---------------------------------------------------------------------------
    def close(self):
        for v in getattr(self, "vehicles", []):
            try:
                v.close()
            except Exception:  # noqa: BLE001 - closing is best effort
                pass
        s = getattr(self, "sock", None)
        if s is not None:
            s.close()
            self.sock = None

    def truth_enu(self):
        """ENU positions (N, 2), velocities (N, 2), yaws (N,) of the vehicles now."""
        pos = np.empty((self.n, 2))
        vel = np.empty((self.n, 2))
        yaw = np.empty(self.n)
        for i, v in enumerate(self.vehicles):
            p, u, y = v.truth
            pos[i] = (p[1], p[0])
            vel[i] = (u[1], u[0])
            yaw[i] = wrap(np.pi / 2 - y)
        return pos, vel, yaw

    def _track_modes(self, tau):
        for i, v in enumerate(self.vehicles):
            m = (getattr(v, "mode", None), bool(getattr(v, "armed", False)))
            if m != self._last_mode[i]:
                self.events.append((tau, i, f"mode {m[0]} armed {m[1]}"))
                self._last_mode[i] = m

    # -- one tick --------------------------------------------------------------------------
    def tick(self, k: int, steps: int = 1):
        """Tick k (truth at t0 + k DT) and the physics over ``steps`` periods (> 1 after a skip)."""
        tau = k * DT
        t_wall = self.t0 + tau
        n, nz = self.n, self.noise
        for i, v in enumerate(self.vehicles):
            v.service()
        self._track_modes(tau)
        fs = self.cfg["fail_slot"]
        if fs is not None and self.failed_at is None and tau >= self.cfg["fail_at_s"] - 1e-9:
            self.vehicles[fs].fail()
            self.alive[fs] = False
            self.failed_at = tau
            self.events.append((tau, fs, "failed (world: fail())"))
        if k == 0:
            self.target.begin()
        pos, vel, yaw = self.truth_enu()
        # UWB: one raw range per live link, to both ends
        L = len(self.links)
        g = self.rng_uwb.standard_normal(L)
        u = self.rng_out.random(2 * L)
        for li, (i, j) in enumerate(self.links):
            if not (self.alive[i] and self.alive[j]):
                continue
            d = pos[i] - pos[j]
            r = math.hypot(d[0], d[1]) + nz["uwb_sigma"] * g[li]
            if u[li] < nz["uwb_outlier_prob"]:
                r += nz["uwb_outlier_low"] + (nz["uwb_outlier_high"] - nz["uwb_outlier_low"]) * u[L + li]
                self.counts["outliers"] += 1
            self.senders[i].send_range(i, j, r, t_wall)
            self.senders[j].send_range(j, i, r, t_wall)
            self.counts["ranges_sent"] += 2
            self.link_samples[li] += 1
        # stereo detections at 10 Hz
        if k % DETECT_EVERY == 0:
            st = self.rng_st.standard_normal((n, 2))
            for i in range(n):
                if not self.alive[i]:
                    continue
                vis, q, rq = stereo_detection(pos[i], yaw[i], self.target.p, st[i], self.stereo, self._circles,
                                              self._boxes)
                self.senders[i].send_detection(i, vis, q, rq, t_wall)
                self.counts["detections_sent"] += 1
                self.counts["detections_visible"] += int(vis)
        # truth row
        if k >= 0 and k % LOG_EVERY == 0 and k <= self.k_end:
            self.rows.append(t=tau, wall=time.time(), pos=pos, vel=vel, yaw=yaw, alive=self.alive,
                             target=self.target.p, target_vel=self.target.v)
            self.counts["truth_rows"] += 1
        # physics over the next period(s)
        h = DT * steps
        w = self.rng_acc.standard_normal((n, 2)) * (self.noise["accel_sigma"] * math.sqrt(SIM_DT / h))
        for i, v in enumerate(self.vehicles):
            if self.alive[i]:
                v.physics_step(h, disturbance_ned=(float(w[i, 1]), float(w[i, 0]), 0.0))
        self.target.step(tau, h, self.rng_tgt.standard_normal(2))
        self.counts["ticks"] += 1

    # -- outputs ---------------------------------------------------------------------------
    def truth_arrays(self, n_rows=None) -> dict:
        r = self.rows.snapshot(n_rows)
        n = self.n
        fs = self.cfg["fail_slot"]
        return dict(**r, t0=np.float64(self.t0), n_agents=np.int64(n),
                    fail_slot=np.int64(-1 if fs is None else fs),
                    fail_at_s=np.float64(np.nan if self.failed_at is None else self.failed_at),
                    waypoints=np.asarray(self.cfg["path"]["waypoints"], float),
                    occluder_circles=self.circles, occluder_boxes=self.boxes,
                    rho=np.float64(self.cfg["metrics"]["rho"]))

    def write_truth(self, n_rows=None):
        path = os.path.join(self.cfg["out_dir"], "truth.npz")
        tmp = path + ".tmp"
        arrays = self.truth_arrays(n_rows)
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
        os.replace(tmp, path)
        return arrays

    def _flush_async(self):
        if self._flush_thread is not None and self._flush_thread.is_alive():
            return
        n_rows = len(self.rows)

        def work():
            try:
                self.write_truth(n_rows)
            except Exception as e:  # noqa: BLE001 - reported in world.json
                self._flush_error = repr(e)

        self._flush_thread = threading.Thread(target=work, name="truth-flush", daemon=True)
        self._flush_thread.start()
        self.counts["flushes"] += 1

    # -- the real-time loop ----------------------------------------------------------------
    def run(self, stop: threading.Event | None = None) -> dict:
        stop = stop or threading.Event()
        os.makedirs(self.cfg["out_dir"], exist_ok=True)
        wall_ref, mono_ref = time.time(), time.monotonic()
        mono_t0 = mono_ref + (self.t0 - wall_ref)  # t0 in the monotonic clock

        def deadline(k):
            return mono_t0 + k * DT

        k = math.ceil((wall_ref - self.t0) / DT)
        start_k = k
        flush_every = max(1, int(round(self.cfg["flush_every_s"] / DT)))
        backlog = self.cfg["max_backlog_s"]
        cpu0, mono0 = time.process_time(), time.monotonic()
        stopped = False
        while k <= self.k_end:
            if stop.is_set():
                stopped = True
                break
            dl = deadline(k)
            now = time.monotonic()
            if now < dl:
                time.sleep(dl - now)
                now = time.monotonic()
            late = now - dl
            steps = 1
            if late > backlog:  # too far behind: skip to now in one physics step
                skip = int(late / DT)
                steps = skip + 1
                self.counts["skipped_ticks"] += skip
            if late > DT:
                self.counts["overruns"] += 1
            self.late.append(late)
            self.tick(k, steps)
            self.work.append(time.monotonic() - now)
            k += steps
            if k > 0 and (k // flush_every) != ((k - steps) // flush_every):
                self._flush_async()
        self.wall_s = time.monotonic() - mono0
        self.cpu_s = time.process_time() - cpu0
        self.stopped_early = stopped
        self.start_k = start_k
        self.mono_t0 = mono_t0
        if self._flush_thread is not None:
            self._flush_thread.join()
        return self.finish()

    def timing(self) -> dict:
        late = np.frombuffer(self.late, dtype=np.float64) * 1e3 if len(self.late) else np.zeros(0)
        work = np.frombuffer(self.work, dtype=np.float64) * 1e3 if len(self.work) else np.zeros(0)

        def pct(a, q):
            return float(np.percentile(a, q)) if a.size else float("nan")

        return dict(tick_hz=TICK_HZ, ticks=int(late.size), tick_jitter_p50_ms=pct(late, 50),
                    tick_jitter_p99_ms=pct(late, 99), tick_jitter_max_ms=float(late.max()) if late.size else 0.0,
                    work_p50_ms=pct(work, 50), work_p99_ms=pct(work, 99),
                    work_max_ms=float(work.max()) if work.size else 0.0,
                    wall_s=float(self.wall_s), cpu_s=float(self.cpu_s),
                    cpu_fraction=float(self.cpu_s / self.wall_s) if self.wall_s > 0 else float("nan"),
                    started_late_s=float(max(0.0, self.start_k * DT)))

    def finish(self) -> dict:
        cfg = self.cfg
        truth = self.write_truth()
        fail_at = self.failed_at
        if len(truth["t"]):
            metrics = sitl_metrics(truth, fail_at_s=fail_at, **cfg["metrics"])
        else:
            metrics = {}
        vehicle_events = []
        for i, v in enumerate(self.vehicles):
            for t, text in list(getattr(v, "events", [])):
                vehicle_events.append(dict(agent=i, t=float(t), t_rel=float(t - self.mono_t0), text=str(text)))
        vehicle_events.sort(key=lambda e: e["t"])
        sent_errors = sum(s.send_errors for s in self.senders)
        summary = dict(
            metrics=metrics,
            counts=dict(self.counts, send_errors=int(sent_errors),
                        link_samples={f"{i}-{j}": c for (i, j), c in zip(self.links, self.link_samples)}),
            timing=self.timing(),
            events=[dict(t=float(t), agent=int(a), text=s) for t, a, s in self.events],
            vehicle_events=vehicle_events,
            failure=dict(slot=cfg["fail_slot"], at_s=fail_at),
            stopped_early=bool(self.stopped_early), flush_error=self._flush_error,
            outputs=dict(truth=os.path.join(cfg["out_dir"], "truth.npz"),
                         world=os.path.join(cfg["out_dir"], "world.json")),
            config=cfg,
        )
        summary["tick_jitter_p99_ms"] = summary["timing"]["tick_jitter_p99_ms"]  # also at the top level
        if cfg["plot"] and len(truth["t"]) > 1:
            png = os.path.join(cfg["out_dir"], "world.png")
            try:
                plot_sitl(truth, metrics, png)
                summary["outputs"]["plot"] = png
            except Exception as e:  # noqa: BLE001 - the run's data matter more than its figure
                summary["plot_error"] = repr(e)
        with open(os.path.join(cfg["out_dir"], "world.json"), "w", encoding="utf-8") as f:
            json.dump(summary, f, indent=2, default=_json_default)
        return summary


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def run_world(config: dict, stop: threading.Event | None = None, *, vehicle_factory=None) -> dict:
    """Run the SITL world until t0 + duration_s (or ``stop`` is set); write out_dir/truth.npz,
    world.json and world.png; return the world.json content (metrics, counts, timing, events).

    Config keys (JSON; "_"-prefixed keys are comments):
      required: n_agents (>= 2), t0 (absolute time.time() of the formation start), duration_s,
        mav_ports (vehicle i, sysid i + 1, sends MAVLink to host:mav_ports[i]), feed_ports
        (agent i's sensor packets go to host:feed_ports[i]), out_dir;
      optional: fail_slot (int or null), fail_at_s (s after t0; required with fail_slot), seed,
        noise {NoiseParams fields}, stereo {StereoParams fields, fov in rad}, path {waypoints,
        speed, jitter, kp, kv}, occluders {circles [[cx, cy, r]], boxes [[cx, cy, hl, hw, ang]]},
        init_radius (3 m), altitude_m (0: the vehicles' NED z = -altitude_m), host (127.0.0.1),
        vehicle {extra TestVehicle arguments: vio_sigma (default noise.vio_sigma: the vehicle's
        reported position drifts as a random walk of this std per 0.1 s, the simulator's VIO
        displacement noise), com_of_loss_t, telemetry_hz, kv, kp, a_max}, metrics {rho, settle_s, reform_tol_deg, hold_s}, flush_every_s (10),
        max_backlog_s (0.25), plot (true).
    ``vehicle_factory``: a stand-in for TestVehicle (tests)."""
    cfg = validate_config(config)
    world = World(cfg, vehicle_factory)
    try:
        return world.run(stop)
    finally:
        world.close()


# ---- metrics (the circumnavigation study's definitions, on the truth log) ------------------

def spacing_error_deg(rel, live):
    """Per row, the largest |gap - 360/N_live| (deg) between angularly adjacent live agents about
    the target; rel (T, N, 2) = p_i - p_0, live (T, N). As the study's ``_spacing_error_deg``."""
    rel = np.asarray(rel, float)
    live = np.asarray(live, bool)
    ang = np.where(live, np.mod(np.arctan2(rel[..., 1], rel[..., 0]), 2 * np.pi), np.inf)
    a = np.sort(ang, -1)
    n = live.sum(-1, keepdims=True)
    idx = np.arange(a.shape[-1])
    nn = np.maximum(n, 1)
    with np.errstate(invalid="ignore"):
        nxt = np.where(idx + 1 < n, np.roll(a, -1, -1), a[..., :1] + 2 * np.pi)
        gaps = np.where(idx < n, nxt - a, 2 * np.pi / nn)
    return np.degrees(np.max(np.abs(gaps - 2 * np.pi / nn), -1))


def _get(truth, key, default=None):
    try:
        return truth[key]
    except (KeyError, IndexError):
        return default


def metric_series(truth, rho: float = 3.0) -> dict:
    """Per row: t, radius error RMS over the live agents (m), spacing error (deg), live count."""
    t = np.asarray(truth["t"], float)
    pos = np.asarray(truth["pos"], float)
    alive = np.asarray(truth["alive"], bool)
    rel = pos - np.asarray(truth["target"], float)[:, None, :]
    r_err = np.sqrt(np.sum(rel * rel, -1)) - rho
    n = np.maximum(alive.sum(-1), 1)
    return dict(t=t, radius_rms=np.sqrt(np.sum(np.where(alive, r_err ** 2, 0.0), -1) / n),
                spacing=spacing_error_deg(rel, alive), n_live=alive.sum(-1), r_err=r_err)


def _infer_fail(truth):
    fa = _get(truth, "fail_at_s")
    if fa is not None and np.isfinite(float(fa)):
        return float(fa)
    alive = np.asarray(truth["alive"], bool)
    drop = alive[:-1] & ~alive[1:]
    rows = np.nonzero(drop.any(-1))[0]
    return float(np.asarray(truth["t"])[rows[0] + 1]) if rows.size else None


def sitl_metrics(truth, rho: float = 3.0, settle_s: float = 15.0, fail_at_s: float | None = None,
                 reform_tol_deg: float = 10.0, hold_s: float = 10.0) -> dict:
    """The circumnavigation study's metrics on a truth log (t from t0, 10 Hz; ENU pos (T, N, 2),
    alive (T, N), target (T, 2)), over the live agents:

    radius_rms: RMS of ||p_i - p_0|| - rho over rows t >= settle_s; radius_max_abs likewise;
    spacing_err_deg: mean of the per-row spacing error over the steady rows (t >= settle_s,
      excluding [fail_at, fail_at + settle_s));
    spacing_tail_max_deg: its maximum over the last hold_s seconds (t > t_end - hold_s);
    reform_seconds: after the failure, the time until the spacing error stays below
      reform_tol_deg for hold_s (the start of the first run of round(hold_s / dt) rows below it
      that begins after the failure, minus fail_at; without a failure the same from the log's
      start: the formation time); inf if never;
    min_sep (also as min_separation, the study's name): the smallest live-pair distance over
      all rows; target_path_length (m).
    ``fail_at_s`` None: the log's ``fail_at_s`` if finite, else the first row an agent stops
    being alive, else no failure."""
    t = np.asarray(truth["t"], float)
    pos = np.asarray(truth["pos"], float)
    alive = np.asarray(truth["alive"], bool)
    target = np.asarray(truth["target"], float)
    if t.size == 0:
        raise ValueError("empty truth log")
    if fail_at_s is None:
        fail_at_s = _infer_fail(truth)
    s = metric_series(truth, rho)
    spacing, r_err = s["spacing"], s["r_err"]
    after = t >= settle_s - 1e-9
    w = alive & after[:, None]
    nw = int(w.sum())
    radius_rms = float(np.sqrt(np.sum(np.where(w, r_err ** 2, 0.0)) / nw)) if nw else float("nan")
    radius_max = float(np.max(np.abs(r_err[w]))) if nw else float("nan")
    has_fail = fail_at_s is not None
    steady = after.copy()
    if has_fail:
        steady &= ~((t >= fail_at_s - 1e-9) & (t < fail_at_s + settle_s - 1e-9))
    spacing_mean = float(np.mean(spacing[steady])) if steady.any() else float("nan")
    tail = t > t[-1] - hold_s + 1e-9
    tail_max = float(np.max(spacing[tail])) if tail.any() else float("nan")
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.1
    hold_n = max(1, int(round(hold_s / dt)))
    ok = spacing < reform_tol_deg
    reform = float("inf")
    run = 0
    for k in range(t.size):
        run = run + 1 if ok[k] else 0
        if run >= hold_n:
            t_start = t[k - hold_n + 1]
            if (has_fail and t_start > fail_at_s + 1e-9) or (not has_fail and t_start >= t[0]):
                reform = float(t_start - (fail_at_s if has_fail else t[0]))
                break
    dp = pos[:, :, None, :] - pos[:, None, :, :]
    dist = np.sqrt(np.sum(dp * dp, -1))
    n = pos.shape[1]
    pair = alive[:, :, None] & alive[:, None, :] & ~np.eye(n, dtype=bool)
    min_sep = float(np.min(dist[pair])) if pair.any() else float("inf")
    seg = np.diff(target, axis=0)
    return dict(
        radius_rms=radius_rms, radius_max_abs=radius_max, spacing_err_deg=spacing_mean,
        spacing_tail_max_deg=tail_max, reform_seconds=reform, min_sep=min_sep, min_separation=min_sep,
        target_path_length=float(np.sum(np.sqrt(np.sum(seg * seg, -1)))),
        fail_at_s=fail_at_s, n_live_final=int(alive[-1].sum()), rows=int(t.size), duration_s=float(t[-1] - t[0]),
        settings=dict(rho=rho, settle_s=settle_s, reform_tol_deg=reform_tol_deg, hold_s=hold_s),
    )


def plot_sitl(truth, metrics: dict, path_png: str) -> str:
    """Trajectories (ENU xy) with the target path, the occluders and the failure point; radius
    error and spacing error against time with their bounds. Writes ``path_png`` (Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = metrics.get("settings", {})
    rho = float(st.get("rho", _get(truth, "rho", 3.0)))
    settle = float(st.get("settle_s", 15.0))
    tol = float(st.get("reform_tol_deg", 10.0))
    s = metric_series(truth, rho)
    t, pos, alive = s["t"], np.asarray(truth["pos"], float), np.asarray(truth["alive"], bool)
    target = np.asarray(truth["target"], float)
    fail_at = metrics.get("fail_at_s")
    fig = plt.figure(figsize=(13, 6.5))
    gs = fig.add_gridspec(2, 2, width_ratios=(1.25, 1))
    ax = fig.add_subplot(gs[:, 0])
    wp = _get(truth, "waypoints")
    if wp is not None and len(wp):
        wp = np.asarray(wp)
        ax.plot(wp[:, 0], wp[:, 1], ":", color="0.6", lw=1, label="path")
    for c in np.asarray(_get(truth, "occluder_circles", np.zeros((0, 3)))).reshape(-1, 3):
        ax.add_patch(plt.Circle((c[0], c[1]), c[2], color="0.75"))
    ax.plot(target[:, 0], target[:, 1], "k-", lw=2, label="target")
    for i in range(pos.shape[1]):
        live = alive[:, i]
        line, = ax.plot(np.where(live, pos[:, i, 0], np.nan), np.where(live, pos[:, i, 1], np.nan), lw=1,
                        label=f"agent {i}")
        ax.plot(pos[0, i, 0], pos[0, i, 1], "o", color=line.get_color(), ms=4)
        dead = np.nonzero(~live)[0]
        if dead.size:
            k = max(dead[0] - 1, 0)
            ax.plot(pos[k, i, 0], pos[k, i, 1], "X", color="red", ms=11, label=f"agent {i} fails")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title("SITL world: ENU trajectories")
    ax.legend(fontsize=7, loc="best")
    ax1 = fig.add_subplot(gs[0, 1])
    ax1.plot(t, s["radius_rms"], lw=1)
    ax1.axhline(0.35, color="r", ls="--", lw=1, label="0.35 m (study's success bound)")
    ax1.set_ylabel("radius error RMS (m)")
    ax1.set_title(f"radius RMS {metrics.get('radius_rms', float('nan')):.3f} m after {settle:g} s")
    ax2 = fig.add_subplot(gs[1, 1], sharex=ax1)
    ax2.plot(t, s["spacing"], lw=1)
    ax2.axhline(tol, color="r", ls="--", lw=1, label=f"{tol:g} deg")
    ax2.set_ylabel("spacing error (deg)")
    ax2.set_xlabel("t since t0 (s)")
    ax2.set_title(f"spacing {metrics.get('spacing_err_deg', float('nan')):.1f} deg, "
                  f"re-formed in {metrics.get('reform_seconds', float('nan')):.1f} s")
    for a in (ax1, ax2):
        a.axvspan(t[0], settle, color="0.92", label="settling")
        if fail_at is not None:
            a.axvline(fail_at, color="k", ls=":", lw=1, label="failure")
            a.axvspan(fail_at, fail_at + settle, color="0.95")
        a.legend(fontsize=7, loc="upper right")
        a.grid(alpha=0.3)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path_png)), exist_ok=True)
    fig.savefig(path_png, dpi=110)
    plt.close(fig)
    return path_png


# ---- command line ------------------------------------------------------------------------

def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or argv[0] in ("-h", "--help"):
        print("usage: python -m circumnav_jax.sitl.world CONFIG.json", file=sys.stderr)
        return 2
    with open(argv[0], encoding="utf-8") as f:
        config = json.load(f)
    stop = threading.Event()

    def on_signal(signum, frame):  # noqa: ARG001
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        summary = run_world(config, stop)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    brief = dict(metrics=summary["metrics"], counts=summary["counts"], timing=summary["timing"],
                 stopped_early=summary["stopped_early"], outputs=summary["outputs"])
    print(json.dumps(brief, indent=2, default=_json_default))
    return 0


if __name__ == "__main__":
    sys.exit(main())
