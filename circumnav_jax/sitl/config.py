"""The configuration of the SITL world process (:mod:`circumnav_jax.sitl.world`): its keys,
their defaults (the circumnavigation study's path and occluders, the simulator's noise and
stereo models) and :func:`validate_config`, which fills in the defaults and names a bad key.
Also the world's tick rate (``TICK_HZ``, ``DT``), which bounds ``max_backlog_s``.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["TICK_HZ", "REQUIRED_KEYS", "OPTIONAL_KEYS", "default_config", "validate_config"]

TICK_HZ = 200
DT = 1.0 / TICK_HZ

REQUIRED_KEYS = ("n_agents", "t0", "duration_s", "mav_ports", "feed_ports", "out_dir")
OPTIONAL_KEYS = ("fail_slot", "fail_at_s", "seed", "noise", "stereo", "path", "occluders", "init_radius",
                 "altitude_m", "host", "vehicle", "metrics", "flush_every_s", "max_backlog_s", "plot",
                 "autopilot", "failure", "sysids", "linger_s")
VEHICLE_KEYS = ("vio_sigma", "com_of_loss_t", "telemetry_hz", "kv", "kp", "a_max", "accel_tau", "global_position")
AUTOPILOTS = ("test", "px4")
FAILURES = ("crash", "runtime")
METRIC_KEYS = ("rho", "settle_s", "reform_tol_deg", "hold_s")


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
    return dict(linger_s=0.0, autopilot="test", failure="crash", sysids=None, fail_slot=None, fail_at_s=None, seed=0, init_radius=3.0, altitude_m=0.0, host="127.0.0.1",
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
    gp = veh.pop("global_position", None)
    out["vehicle"] = {k: _num(f"vehicle.{k}", v, lo=0.0) for k, v in veh.items()}
    if gp is not None:
        if not isinstance(gp, bool):
            raise _err("vehicle.global_position", "must be true or false", gp)
        out["vehicle"]["global_position"] = gp
    out["linger_s"] = _num("linger_s", cfg.get("linger_s", d["linger_s"]), lo=0.0)
    ap = cfg.get("autopilot", d["autopilot"])
    if ap not in AUTOPILOTS:
        raise _err("autopilot", f"must be one of {list(AUTOPILOTS)}", ap)
    out["autopilot"] = ap
    if ap == "px4" and out["vehicle"]:
        raise _err("vehicle", "has no meaning with autopilot 'px4' (PX4 flies its own vehicle)", out["vehicle"])
    fl = cfg.get("failure", "runtime" if ap == "px4" else d["failure"])
    if fl not in FAILURES or (ap == "px4" and fl != "runtime"):
        raise _err("failure", "must be 'crash' (the test vehicle stops) or 'runtime' (only the runtime dies; "
                   "the autopilot's failsafe flies on)" + ("; with PX4 only 'runtime'" if ap == "px4" else ""), fl)
    out["failure"] = fl
    sy = cfg.get("sysids")
    if sy is None:
        out["sysids"] = list(range(1, n + 1))
    else:
        if not isinstance(sy, (list, tuple)) or len(sy) != n:
            raise _err("sysids", f"must be a list of n_agents = {n} MAVLink system ids", sy)
        out["sysids"] = [_int(f"sysids[{i}]", v, 1, 255) for i, v in enumerate(sy)]
    met = _sub("metrics", cfg.get("metrics"), d["metrics"], METRIC_KEYS)
    out["metrics"] = {k: _num(f"metrics.{k}", v, lo=0.0) for k, v in met.items()}
    out["flush_every_s"] = _num("flush_every_s", cfg.get("flush_every_s", d["flush_every_s"]), lo=0.0, lo_open=True)
    out["max_backlog_s"] = _num("max_backlog_s", cfg.get("max_backlog_s", d["max_backlog_s"]), lo=DT, lo_open=True)
    plot = cfg.get("plot", d["plot"])
    if not isinstance(plot, bool):
        raise _err("plot", "must be true or false", plot)
    out["plot"] = plot
    return out
