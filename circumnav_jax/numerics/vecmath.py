"""Elementwise sin, cos and log as polynomials, for the hot loops on CPU.

XLA's CPU backend evaluates float64 ``sin``, ``cos``, ``log`` (and ``atan2``, ``fmod``)
through scalar library calls: 4-9 ns an element on the benchmark machine, against about 0.5
ns for a multiply-add that vectorises. The Monte-Carlo loop evaluates hundreds of them per
trial-step (Box-Muller, the oscillator, the desired states), so these versions, written in
plain arithmetic that XLA fuses and vectorises, are several times cheaper. Accuracy: a few
ulp against libm (tested), in float64 and float32; differentiable (the reduction's integer
part has zero derivative, the polynomials differentiate exactly).

* :func:`sincos` -- (sin x, cos x): Cody-Waite reduction by pi/2 in three parts (exact
  products for |x| < 2^20, beyond which the error grows like |x| eps), then Taylor
  polynomials on |r| <= pi/4.
* :func:`sincos_2pi` -- (sin 2 pi u, cos 2 pi u) with the exact reduction u - round(4u)/4.
* :func:`log` -- natural log of positive normal numbers from the exponent bits and the
  atanh series of the mantissa.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["sincos", "sincos_2pi", "log"]

# sin r = r sum_k (-1)^k r^2k / (2k+1)!, cos r = sum_k (-1)^k r^2k / (2k)! on |r| <= pi/4:
# truncation below 1e-16 relative with 8 resp. 9 terms; log m = 2 atanh(s) = 2 sum_k
# s^(2k+1) / (2k+1), s = (m - 1) / (m + 1), |s| <= 3 - 2 sqrt 2 (10 terms)
_SIN = tuple((-1) ** k / float(np.prod(np.arange(1, 2 * k + 2, dtype=np.float64))) for k in range(8))
_COS = tuple((-1) ** k / float(np.prod(np.arange(1, 2 * k + 1, dtype=np.float64))) for k in range(9))
_ATANH = tuple(2.0 / (2 * k + 1) for k in range(10))
# pi/2 = _P1 + _P2 + _P3; _P1 and _P2 have their low bits zero so that k * _P1, k * _P2 are exact
_P1 = float(np.float32(np.pi / 2))
_P2 = float(np.float32(np.pi / 2 - _P1))
_P3 = float(np.pi / 2 - _P1 - _P2)


def _horner(coefs, y, dtype):
    out = jnp.asarray(coefs[-1], dtype)
    for c in coefs[-2::-1]:
        out = out * y + dtype.type(c)
    return out


def _quadrant(s, c, n):
    """(sin, cos) of r + n pi/2 from (sin r, cos r) and n mod 4."""
    sin = jnp.where(n == 0, s, jnp.where(n == 1, c, jnp.where(n == 2, -s, -c)))
    cos = jnp.where(n == 0, c, jnp.where(n == 1, -s, jnp.where(n == 2, -c, s)))
    return sin, cos


def _sincos_reduced(r, dtype):
    y = r * r
    return r * _horner(_SIN, y, dtype), _horner(_COS, y, dtype)


def sincos(x):
    """(sin x, cos x) elementwise (float64 or float32)."""
    x = jnp.asarray(x)
    dtype = x.dtype
    k = jnp.round(x * dtype.type(2.0 / np.pi))
    r = ((x - k * dtype.type(_P1)) - k * dtype.type(_P2)) - k * dtype.type(_P3)
    s, c = _sincos_reduced(r, dtype)
    return _quadrant(s, c, k.astype(jnp.int32) & 3)


def sincos_2pi(u):
    """(sin 2 pi u, cos 2 pi u) for u in [0, 1] (u - q/4, q = round(4u), is exact)."""
    u = jnp.asarray(u)
    dtype = u.dtype
    q = jnp.round(4.0 * u)
    s, c = _sincos_reduced(dtype.type(2.0 * np.pi) * (u - 0.25 * q), dtype)
    return _quadrant(s, c, q.astype(jnp.int32) & 3)


def log(x):
    """Natural log of positive normal floats: x = m 2^e, m in [sqrt(1/2), sqrt(2))."""
    x = jnp.asarray(x)
    dtype = x.dtype
    it, mbits, bias = (jnp.int64, 52, 1023) if dtype == jnp.float64 else (jnp.int32, 23, 127)
    bits = jax.lax.bitcast_convert_type(x, it)
    e = (bits >> mbits) - bias
    m = jax.lax.bitcast_convert_type((bits & ((1 << mbits) - 1)) | (bias << mbits), dtype)  # [1, 2)
    big = m > np.sqrt(2.0)
    m = jnp.where(big, 0.5 * m, m)
    e = jnp.where(big, e + 1, e).astype(dtype)
    s = (m - 1.0) / (m + 1.0)
    return s * _horner(_ATANH, s * s, dtype) + e * dtype.type(np.log(2.0))
