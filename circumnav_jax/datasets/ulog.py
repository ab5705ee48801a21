"""PX4 ULog importer: a flight's local position and attitude, in NED and in ENU (pyulog).

* :func:`load_ulog` ``(path, instance=0, *, attitude_instance=None) -> UlogTrack``: the
  ``vehicle_local_position`` and ``vehicle_attitude`` topics of one ``.ulg`` file, as numpy
  arrays, in PX4's frames (NED world, FRD body) and in this project's (ENU world, FLU body);
* :func:`displacements` ``(track, dt=0.1) -> Displacements``: positions resampled onto a
  dt grid, the per-step ENU displacements (what the relative filters take as the VIO
  displacement delta_i,k) and the yaw at each step;
* helpers :func:`wrap_angle`, :func:`quat_yaw`, :func:`ned_frd_to_enu_flu`.

What is read (PX4 uORB definitions, ``msg/VehicleLocalPosition.msg`` and
``msg/VehicleAttitude.msg`` of PX4-Autopilot):

* ``vehicle_local_position``: ``timestamp`` (uint64, microseconds since system start),
  ``x, y, z`` (float32, m: north, east, down, in the local NED frame whose origin is where
  the EKF started), ``vx, vy, vz`` (float32, m/s, NED), ``heading`` (float32, rad: the
  Euler yaw of the body relative to NED, -pi..pi, 0 = facing north, +pi/2 = facing east), and
  when present ``xy_valid, z_valid, v_xy_valid, v_z_valid`` (bool);
* ``vehicle_attitude``: ``timestamp`` and ``q[0..3]`` (float32): the Hamilton quaternion of
  the rotation from the FRD body frame to the NED earth frame, in the order w, x, y, z
  (``q[0]`` is w).

Conversions (exact: float32 values widen to float64, swapping and negating is exact):

* time: ``t = (timestamp - start) / 1e6`` s, ``start`` the ULog file header's timestamp (the
  microsecond clock when logging started), so t is seconds from the log start;
* position/velocity: ``x_enu = y_ned`` (east), ``y_enu = x_ned`` (north), ``z_enu = -z_ned``
  (up);
* yaw: ``yaw_enu = wrap(pi/2 - yaw_ned)`` (counter-clockwise from east, as everywhere in this
  project), wrapped to (-pi, pi];
* attitude: ``q_enu = q_a * q_ned * q_b`` (Hamilton products), q_a = (0, 1/sqrt2, 1/sqrt2, 0)
  the rotation taking NED vectors to ENU ones (x <-> y, z -> -z) and q_b = (0, 1, 0, 0) the
  rotation from FLU to FRD body axes (y -> -y, z -> -z): q_enu rotates FLU body vectors into
  ENU, and its yaw is yaw_enu.

Samples: instance 0 of each topic by default (``instance`` and ``attitude_instance`` pick
others: PX4 logs several instances of some topics, e.g. one per EKF, and they must not be
mixed; a topic's instance is its ``multi_id`` in the log, not its order in the file).
Samples with timestamp 0 (logged before the topic was initialised) are dropped, and so are
samples whose timestamp is not greater than the one before (a repeated or out-of-order
message); ``dropped`` counts them per topic. Nothing else is filtered: NaN (PX4's "invalid")
stays NaN, and the valid flags are returned for the caller to use.

Errors: a missing file raises FileNotFoundError; a file that is not a ULog, a log without
the topics (or without the instance) or without one of the fields, and a topic with fewer
than 2 samples raise :class:`UlogDataError` (a ValueError) naming the file and what is
missing. pyulog (the optional extra ``ulog``) is imported when needed (without it: a
ModuleNotFoundError naming pyulog), so the rest of the package
works without it.
"""

from __future__ import annotations

import contextlib
import errno
import io
import math
import os
import struct
from dataclasses import dataclass

import numpy as np

from circumnav_jax.numerics.angles import wrap_angle_np

__all__ = ["UlogDataError", "UlogTrack", "Displacements", "load_ulog", "displacements",
           "wrap_angle", "quat_yaw", "ned_frd_to_enu_flu", "LOCAL_POSITION", "ATTITUDE"]

LOCAL_POSITION = "vehicle_local_position"
ATTITUDE = "vehicle_attitude"
_LPOS_FIELDS = ("timestamp", "x", "y", "z", "vx", "vy", "vz", "heading")
_LPOS_FLAGS = ("xy_valid", "z_valid", "v_xy_valid", "v_z_valid")
_ATT_FIELDS = ("timestamp", "q[0]", "q[1]", "q[2]", "q[3]")
_S = math.sqrt(0.5)
_Q_NED_TO_ENU = np.array([0.0, _S, _S, 0.0])
_Q_FLU_TO_FRD = np.array([0.0, 1.0, 0.0, 0.0])


class UlogDataError(ValueError):
    """A ULog file that cannot be used (the message names the file and what is wrong)."""


@dataclass(frozen=True)
class UlogTrack:
    """One vehicle's track from a ULog (see the module docstring for frames and units).

    Local position (N samples): ``t`` (s from the log start), ``timestamp_us`` (uint64, as
    logged), ``pos_ned``, ``vel_ned`` (N, 3), ``heading_ned`` (N,), ``pos_enu``, ``vel_enu``
    (N, 3), ``heading_enu`` (N,), ``xy_valid``/``z_valid``/``v_xy_valid``/``v_z_valid``
    (N,) bool (None when the log lacks the flag).
    Attitude (M samples): ``t_att``, ``timestamp_att_us``, ``q_ned`` (M, 4) w, x, y, z
    (FRD body -> NED), ``yaw_ned`` (M,), ``q_enu`` (M, 4) w, x, y, z (FLU body -> ENU),
    ``yaw_enu`` (M,).
    ``start_us``: the ULog header timestamp; ``instance``, ``attitude_instance``;
    ``dropped``: samples dropped per topic (timestamp 0 or not increasing); ``file_corrupt``:
    pyulog found damaged messages (it skips them); ``warnings``: what pyulog printed.
    """

    path: str
    start_us: int
    instance: int
    attitude_instance: int
    t: np.ndarray
    timestamp_us: np.ndarray
    pos_ned: np.ndarray
    vel_ned: np.ndarray
    heading_ned: np.ndarray
    pos_enu: np.ndarray
    vel_enu: np.ndarray
    heading_enu: np.ndarray
    xy_valid: np.ndarray | None
    z_valid: np.ndarray | None
    v_xy_valid: np.ndarray | None
    v_z_valid: np.ndarray | None
    t_att: np.ndarray
    timestamp_att_us: np.ndarray
    q_ned: np.ndarray
    yaw_ned: np.ndarray
    q_enu: np.ndarray
    yaw_enu: np.ndarray
    dropped: dict
    file_corrupt: bool = False
    warnings: tuple = ()


@dataclass(frozen=True)
class Displacements:
    """Positions on a dt grid and the per-step displacements, ENU (see :func:`displacements`).

    ``t`` (K,): grid times, s from the log start; ``pos_enu`` (K, 3); ``delta_enu`` (K-1, 3):
    ``delta_enu[k-1] = pos_enu[k] - pos_enu[k-1]``, the displacement over the step ending at
    grid point k (``delta_enu[:, :2]`` is the planar VIO displacement delta_i,k); ``yaw_enu``
    (K,): yaw at each grid time (NaN outside the attitude samples' time span);
    ``max_gap_s``: the longest interval between position samples within the grid (linear
    interpolation bridges it; check it against dt before trusting the deltas).
    """

    dt: float
    t: np.ndarray
    pos_enu: np.ndarray
    delta_enu: np.ndarray
    yaw_enu: np.ndarray
    max_gap_s: float


# -- frames --------------------------------------------------------------------------------

def wrap_angle(a):
    """Angle(s) wrapped to (-pi, pi] (float64)."""
    return wrap_angle_np(np.asarray(a, dtype=np.float64))


def _qmul(p, q):
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([pw * qw - px * qx - py * qy - pz * qz,
                     pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw], axis=-1)


def quat_yaw(q):
    """ZYX-Euler yaw (rad, (-pi, pi]) of Hamilton quaternion(s) [w, x, y, z] (..., 4): the
    heading of the body x axis in the world frame, atan2(2(wz + xy), w^2 + x^2 - y^2 - z^2)
    (the form that does not assume |q| = 1: logged float32 quaternions are not quite unit)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def ned_frd_to_enu_flu(q_ned):
    """PX4's attitude (FRD body -> NED, [w, x, y, z]) as FLU body -> ENU, [w, x, y, z]."""
    q = np.asarray(q_ned, dtype=np.float64)
    return _qmul(_qmul(np.broadcast_to(_Q_NED_TO_ENU, q.shape), q), np.broadcast_to(_Q_FLU_TO_FRD, q.shape))


def _ned_to_enu(v):
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


# -- loading -------------------------------------------------------------------------------

def _import_pyulog():
    try:
        from pyulog import ULog
        from pyulog.exceptions import ULogException
    except ImportError as e:  # the optional extra [ulog]; ModuleNotFoundError naming it, for the CLI's hint
        raise ModuleNotFoundError('reading PX4 ULog files needs pyulog: pip install "circumnav-jax[ulog]"',
                                  name="pyulog") from e
    return ULog, ULogException


def _topic(ulog, path, name, instance, fields):
    found = [d for d in ulog.data_list if d.name == name]
    data = [d for d in found if d.multi_id == instance]
    if not data:
        if found:
            have = sorted(d.multi_id for d in found)
            raise UlogDataError(f"{path}: topic {name!r} has no instance {instance} (instances: {have})")
        formats = sorted(ulog.message_formats)
        raise UlogDataError(f"{path}: no {name!r} data in the log (formats defined: "
                            f"{', '.join(formats[:40])}{' ...' if len(formats) > 40 else ''})")
    d = data[0].data
    for f in fields:
        if f not in d:
            raise UlogDataError(f"{path}: topic {name!r} has no field {f!r} (fields: {', '.join(sorted(d))})")
    return d


def _clean_times(path, name, ts):
    """Indices of the samples kept (timestamp > 0 and increasing) and how many were dropped."""
    ts = np.asarray(ts, dtype=np.uint64)
    keep = np.flatnonzero(ts > 0)
    if keep.size:
        t = ts[keep]
        running = np.maximum.accumulate(t)
        inc = np.ones(t.size, dtype=bool)
        inc[1:] = t[1:] > running[:-1]
        keep = keep[inc]
    if keep.size < 2:
        raise UlogDataError(f"{path}: topic {name!r} has {keep.size} usable sample(s) (need 2)")
    return keep, int(ts.size - keep.size)


def load_ulog(path, instance: int = 0, *, attitude_instance: int | None = None) -> UlogTrack:
    """Read ``vehicle_local_position`` (instance ``instance``) and ``vehicle_attitude``
    (instance ``attitude_instance``, default the same) of a PX4 ULog file; see the module
    docstring for what is read, the frames and the errors."""
    att_instance = int(instance if attitude_instance is None else attitude_instance)
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such ULog file")
    ULog, ULogException = _import_pyulog()
    out = io.StringIO()
    try:
        with contextlib.redirect_stdout(out):  # pyulog prints its warnings
            ulog = ULog(path, [LOCAL_POSITION, ATTITUDE])
    except ULogException as e:
        raise UlogDataError(f"{path}: not a ULog file ({e})") from None
    except (ValueError, KeyError, IndexError, OverflowError, UnicodeDecodeError, MemoryError,
            AttributeError, TypeError, struct.error) as e:
        raise UlogDataError(f"{path}: could not be parsed as a ULog file ({type(e).__name__}: {e})") from None
    except OSError as e:
        if e.errno != errno.EINVAL:  # pyulog seeks before the start on some damaged files
            raise
        raise UlogDataError(f"{path}: could not be parsed as a ULog file (damaged: {e})") from None
    warnings = tuple(line for line in out.getvalue().splitlines() if line.strip())
    start = int(ulog.start_timestamp)

    lp = _topic(ulog, path, LOCAL_POSITION, instance, _LPOS_FIELDS)
    att = _topic(ulog, path, ATTITUDE, att_instance, _ATT_FIELDS)
    keep, drop_lp = _clean_times(path, LOCAL_POSITION, lp["timestamp"])
    keep_a, drop_att = _clean_times(path, ATTITUDE, att["timestamp"])

    with np.errstate(all="ignore"):  # a damaged log may hold any bit pattern
        ts = np.asarray(lp["timestamp"], dtype=np.uint64)[keep]
        f64 = {k: np.asarray(lp[k], dtype=np.float64)[keep] for k in _LPOS_FIELDS[1:]}
        pos_ned = np.stack([f64["x"], f64["y"], f64["z"]], axis=-1)
        vel_ned = np.stack([f64["vx"], f64["vy"], f64["vz"]], axis=-1)
        heading = f64["heading"]
        flags = {k: (np.asarray(lp[k])[keep] != 0) if k in lp else None for k in _LPOS_FLAGS}

        ts_a = np.asarray(att["timestamp"], dtype=np.uint64)[keep_a]
        q_ned = np.stack([np.asarray(att[f"q[{i}]"], dtype=np.float64)[keep_a] for i in range(4)], axis=-1)
        q_enu = ned_frd_to_enu_flu(q_ned)
        yaw_ned = quat_yaw(q_ned)

    def secs(t):  # (t - start) / 1e6 for any uint64 t (no int64 wrap-around)
        s0 = np.uint64(start)
        after = t >= s0
        d = np.empty(t.shape)
        d[after] = (t[after] - s0).astype(np.float64)
        d[~after] = -(s0 - t[~after]).astype(np.float64)
        return d / 1e6

    return UlogTrack(
        path=path, start_us=start, instance=int(instance), attitude_instance=att_instance,
        t=secs(ts), timestamp_us=ts, pos_ned=pos_ned, vel_ned=vel_ned, heading_ned=heading,
        pos_enu=_ned_to_enu(pos_ned), vel_enu=_ned_to_enu(vel_ned),
        heading_enu=wrap_angle(np.pi / 2 - heading), **flags,
        t_att=secs(ts_a), timestamp_att_us=ts_a, q_ned=q_ned, yaw_ned=yaw_ned, q_enu=q_enu,
        yaw_enu=wrap_angle(np.pi / 2 - yaw_ned),
        dropped={LOCAL_POSITION: drop_lp, ATTITUDE: drop_att},
        file_corrupt=bool(ulog.file_corruption), warnings=warnings)


def _interp_angle(t, ts, a):
    """Angles a(ts) linearly interpolated at t (through the unwrapped angle); NaN outside
    [ts[0], ts[-1]] and where a is NaN."""
    a = np.asarray(a, dtype=np.float64)
    ok = np.isfinite(a)
    ts, a = ts[ok], a[ok]
    out = np.full(np.shape(t), np.nan)
    if ts.size == 0:
        return out
    inside = (t >= ts[0]) & (t <= ts[-1])
    out[inside] = wrap_angle(np.interp(t[inside], ts, np.unwrap(a)))
    return out


def displacements(track: UlogTrack, dt: float = 0.1, *, yaw_source: str = "attitude",
                  t0: float | None = None) -> Displacements:
    """Resample the ENU positions onto t_k = t0 + k dt (t0: the first position sample by
    default; k = 0 .. K-1 while t_k <= the last sample), linearly, and take the per-step
    displacements delta_k = p_k - p_{k-1}; the yaw at each t_k comes from the attitude
    quaternion (``yaw_source="attitude"``) or the local position's heading (``"heading"``),
    interpolated through the unwrapped angle."""
    dt = float(dt)
    if not dt > 0:
        raise ValueError(f"dt must be > 0, not {dt}")
    if yaw_source not in ("attitude", "heading"):
        raise ValueError(f"yaw_source must be 'attitude' or 'heading', not {yaw_source!r}")
    ts = track.t
    start = float(ts[0]) if t0 is None else float(t0)
    if not ts[0] <= start <= ts[-1]:
        raise ValueError(f"t0 = {start} s is outside the position samples [{ts[0]}, {ts[-1]}] s")
    n = int(math.floor((ts[-1] - start) / dt + 1e-9)) + 1
    t = start + dt * np.arange(n)
    t = t[t <= ts[-1]]
    pos = np.stack([np.interp(t, ts, track.pos_enu[:, i]) for i in range(3)], axis=-1)
    if yaw_source == "attitude":
        yaw = _interp_angle(t, track.t_att, track.yaw_enu)
    else:
        yaw = _interp_angle(t, ts, track.heading_enu)
    lo, hi = np.searchsorted(ts, [t[0], t[-1]], side="left")
    span = ts[max(lo - 1, 0):min(hi + 1, ts.size)]
    gap = float(np.max(np.diff(span))) if span.size > 1 else 0.0
    return Displacements(dt=dt, t=t, pos_enu=pos, delta_enu=np.diff(pos, axis=0), yaw_enu=yaw, max_gap_s=gap)
