"""ENU <-> NED frame conversions (positions, velocities, yaw) and the attitude quaternion's
rotation matrix: the only place the runtime's ENU meets PX4's NED (maps in :mod:`.px4`).

numpy only (no pymavlink).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["ned_to_enu", "enu_to_ned", "yaw_ned_to_enu", "yaw_enu_to_ned", "wrap_pi"]


# -- frames -----------------------------------------------------------------------------------
def wrap_pi(a):
    """Angle(s) wrapped to [-pi, pi)."""
    if np.ndim(a):
        return (np.asarray(a, dtype=np.float64) + math.pi) % (2.0 * math.pi) - math.pi
    return (float(a) + math.pi) % (2.0 * math.pi) - math.pi


def ned_to_enu(v) -> np.ndarray:
    """(..., 3) NED -> ENU: (y, x, -z); a (..., 2) horizontal vector is just swapped."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1] == 3:
        return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)
    if v.shape[-1] == 2:
        return v[..., ::-1].copy()
    raise ValueError(f"expected a last dimension of 2 or 3, got shape {v.shape}")


def enu_to_ned(v) -> np.ndarray:
    """(..., 3) ENU -> NED: (y, x, -z) (the same map: it is its own inverse)."""
    return ned_to_enu(v)


def yaw_ned_to_enu(y):
    """PX4 yaw (from north, clockwise) -> psi (from east, counter-clockwise), in [-pi, pi)."""
    return wrap_pi(math.pi / 2 - (np.asarray(y, dtype=np.float64) if np.ndim(y) else float(y)))


def yaw_enu_to_ned(p):
    """psi (from east, counter-clockwise) -> PX4 yaw (from north, clockwise), in [-pi, pi)."""
    return yaw_ned_to_enu(p)


def _quat_to_dcm(q) -> np.ndarray:
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not (n > 0 and math.isfinite(n)):
        raise ValueError("bad quaternion")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
