"""Elementwise sin, cos and log as polynomials, for the hot loops on CPU.

XLA's CPU backend evaluates float64 ``sin``, ``cos``, ``log`` (and ``atan2``, ``fmod``)
through scalar library calls: 4-9 ns an element on the benchmark machine, against about 0.5
ns for a multiply-add that vectorises. The Monte-Carlo loop evaluates hundreds of them per
trial-step (Box-Muller, the oscillator, the desired states), so these versions, written in
plain arithmetic that XLA fuses and vectorises, are several times cheaper. Accuracy: a few
ulp against libm (tested), in float64 and float32; differentiable (sin/cos: the reduction's
integer part has zero derivative, the polynomials differentiate exactly; log: 1/x, written
out). Outside their domain they return what IEEE functions do (NaN, +-inf), never a finite
wrong value (tests/numerics/test_vecmath.py).

* :func:`sincos` -- (sin x, cos x): Cody-Waite reduction by pi/2 in three parts (exact
  products for |x| < 2^20, beyond which the error grows like |x| eps), then Taylor
  polynomials on |r| <= pi/4; NaN for inf, NaN and |x| > 1/eps (2^52; float32 2^23), where
  the error bound reaches 1/4 (float32: 1).
* :func:`sincos_2pi` -- (sin 2 pi u, cos 2 pi u) with the exact reduction by whole and
  quarter turns; NaN for inf and NaN.
* :func:`log` -- natural log from the exponent bits and the atanh series of the mantissa,
  subnormals included (read from their bits, so also where the CPU flushes them to zero);
  -inf at +-0, +inf at +inf, NaN below 0 and at NaN.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.numerics import adjoint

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


def _mod4(k):
    """k mod 4 in {0, 1, 2, 3} for an integer-valued float k (exact: k / 4 and its floor are;
    an int32 conversion of k would overflow for |k| >= 2^31)."""
    return k - 4.0 * jnp.floor(0.25 * k)


def sincos(x, store: bool = False):
    """(sin x, cos x) elementwise (float64 or float32); NaN for inf, NaN and |x| > 2^52
    (float64) resp. 2^23 (float32), where the reduction has no correct bit left.

    ``store``: compute each of sin and cos once and store it
    (:func:`~circumnav_jax.numerics.adjoint.keep_finite`; the values are exactly the same),
    for callers whose many kernels read them: XLA's CPU fusion otherwise copies the whole
    reduction and both polynomials into every one (see the callers for when it pays)."""
    x = jnp.asarray(x)
    dtype = x.dtype
    k = jnp.round(x * dtype.type(2.0 / np.pi))
    r = ((x - k * dtype.type(_P1)) - k * dtype.type(_P2)) - k * dtype.type(_P3)
    r = jnp.where(jnp.abs(x) <= dtype.type(1.0 / np.finfo(dtype).eps), r, dtype.type(np.nan))
    s, c = _sincos_reduced(r, dtype)
    s, c = _quadrant(s, c, _mod4(k))
    return adjoint.keep_finite(s, c) if store else (s, c)


def sincos_2pi(u):
    """(sin 2 pi u, cos 2 pi u) for u in [0, 1], and as accurate for any finite u: the reduction
    r = (u - round(u)) - q/4, q = round(4 (u - round(u))), is exact (and for u in [0, 1] the same
    as u - round(4u)/4); NaN for inf and NaN."""
    u = jnp.asarray(u)
    dtype = u.dtype
    f = u - jnp.round(u)  # exact, in [-1/2, 1/2]; whole turns dropped (no overflow of 4u)
    q = jnp.round(4.0 * f)
    s, c = _sincos_reduced(dtype.type(2.0 * np.pi) * (f - 0.25 * q), dtype)
    return _quadrant(s, c, q.astype(jnp.int32) & 3)


def _mantissa_to_float(i, dtype):
    """float(i) for 0 <= i < 2^52 (float32: any int32 >= 0, converted natively), exactly:
    the bits 2^52 | i read as a float64 are 2^52 + i (see :func:`_int_to_float`)."""
    if dtype == jnp.float32:
        return i.astype(dtype)
    return jax.lax.bitcast_convert_type(i | jnp.int64(0x4330000000000000), dtype) - dtype.type(4503599627370496.0)


def _int_to_float(i, dtype):
    """float(i) for integers |i| < 2^(mantissa bits - 1), exactly, without a conversion
    instruction: float64 from int64 has none in AVX2 (only AVX-512), so XLA's would run
    scalar there. The bits of 2^52 + 2^51 + i read as a float are that number (float32:
    2^23 + 2^22 + i from int32, which converts natively anyway)."""
    if dtype == jnp.float32:
        return i.astype(dtype)
    magic = 0x4338000000000000  # 2^52 + 2^51 as float64 bits
    return jax.lax.bitcast_convert_type(i + jnp.int64(magic), dtype) - dtype.type(6755399441055744.0)


@jax.custom_jvp
def log(x):
    """Natural log, elementwise (float64 or float32), with IEEE log's special values: -inf at
    +-0, NaN below 0 and at NaN, +inf at +inf; subnormals are exact inputs (from their bits,
    also where the CPU flushes them to zero, as XLA's own log does). Derivative 1/x (as
    jax.numpy.log's), written out."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    dtype = x.dtype
    if dtype not in (jnp.float32, jnp.float64):
        raise TypeError(f"vecmath.log: float32 or float64, not {dtype}")
    it, mbits, ebits, bias = (jnp.int64, 52, 11, 1023) if dtype == jnp.float64 else (jnp.int32, 23, 8, 127)
    raw = jax.lax.bitcast_convert_type(x, it)
    mask = (1 << mbits) - 1
    inf_bits = ((1 << ebits) - 1) << mbits
    mag = raw & ((1 << (mbits + ebits)) - 1)  # the bits of |x|
    # a subnormal (exponent field 0) is mant 2^(1 - bias - mbits): use the bits of float(mant),
    # a normal number (integer arithmetic: no flush to zero)
    sub = mag < (1 << mbits)
    bits = jnp.where(sub, jax.lax.bitcast_convert_type(_mantissa_to_float(mag & mask, dtype), it), mag)
    e = (bits >> mbits) - jnp.where(sub, 2 * bias - 1 + mbits, bias)
    m = jax.lax.bitcast_convert_type((bits & mask) | (bias << mbits), dtype)  # [1, 2)
    big = m > np.sqrt(2.0)
    m = jnp.where(big, 0.5 * m, m)
    e = _int_to_float(jnp.where(big, e + 1, e), dtype)
    s = (m - 1.0) / (m + 1.0)
    out = s * _horner(_ATANH, s * s, dtype) + e * dtype.type(np.log(2.0))
    # special values: +-0 -> -inf; +inf -> +inf; anything else with the sign bit set, or NaN -> NaN
    special = jnp.where(mag == 0, dtype.type(-np.inf), jnp.where(raw == inf_bits, dtype.type(np.inf), dtype.type(np.nan)))
    return jnp.where((raw > 0) & (raw < inf_bits), out, special)


@log.defjvp
def _log_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return log(x), t / x
