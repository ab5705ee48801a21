"""Angle wrapping to (-pi, pi] (DESIGN pitfall 2): the package's one angle-wrapping module.

* :func:`wrap_angle`: JAX, a - 2 pi round(a / 2 pi) with 2 pi in two parts (elementwise
  arithmetic, which vectorises, where ``fmod`` is a scalar library call on CPU); what the
  controllers, the simulator and the tuner use.
* :func:`wrap_angle_np`: NumPy, pi - mod(pi - a, 2 pi) (arrays or scalars; for a Python
  float ``float(wrap_angle_np(a))`` equals ``math.pi - (math.pi - a) % (2 * math.pi)`` bit
  for bit); what the NumPy oracles, the SITL world and the ULog reader use.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["wrap_angle", "wrap_angle_np"]

_TWO_PI_HI = float(np.float32(2.0 * np.pi))  # 2 pi = hi + lo, k * hi exact for |k| < 2^29
_TWO_PI_LO = float(2.0 * np.pi - _TWO_PI_HI)


def wrap_angle(a):
    """Wrap to (-pi, pi]: a - 2 pi k, k = round(a / 2 pi), with 2 pi in two parts (within an
    ulp of the exact remainder)."""
    a = jnp.asarray(a)
    k = jnp.round(a * (1.0 / (2.0 * np.pi)))
    y = (a - k * _TWO_PI_HI) - k * _TWO_PI_LO
    y = jnp.where(y <= -np.pi, y + 2.0 * np.pi, y)
    return jnp.where(y > np.pi, y - 2.0 * np.pi, y)


def wrap_angle_np(a):
    """Wrap to (-pi, pi] in NumPy: pi - mod(pi - a, 2 pi), elementwise."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)
