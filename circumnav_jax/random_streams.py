"""Counter-based random streams for long simulations: per-step draws from an explicit key.

A closed-loop trial needs about 150 random numbers per 0.1 s step (20 raw UWB samples per
link, each with Gaussian noise and a possible outlier, plus disturbances, VIO, stereo and
packet loss). Drawing them all up front costs O(trials x steps) memory, and on CPU
``jax.random`` inside a ``lax.scan`` is slow: its CPU lowering of Threefry is a rolled
loop, and float64 normals cost 64 bits and an erf^-1 each. ``circumnav bench`` measures the
alternatives (``rng`` section). Here:

* the bits are Threefry-2x32-20 (Salmon et al. 2011; the algorithm and constants of JAX's
  default generator, checked bit for bit against ``jax.random``'s primitive in the tests),
  written as unrolled uint32 arithmetic, so that a batch of trials is one vectorised loop;
* a trial's key is two uint32 words (the key of ``fold_in(run_key, trial)``); the j-th pair
  of words of step k in stream s is Threefry(key; k, s 2^20 + j): counter-based, so step k's
  numbers depend only on (seed, trial, step), never on chunk or block sizes, on the batch
  shape, or on how a loop is split;
* uniforms are (w + 1/2) 2^-32 in (0, 1) (float32: the top 24 bits, (w' + 1/2) 2^-24);
* standard normals come in pairs by Box-Muller from two words (tails to 6.8 sigma in
  float64 and 5.9 sigma in float32, since u >= 2^-33 resp. 2^-25); its log and its
  sin/cos of 2 pi u are evaluated here by polynomials (:func:`log_unit`,
  :func:`sincos_2pi`, within a few ulp of libm), because XLA's CPU float64 log, sin and cos
  are 4-9 times slower than this arithmetic, which vectorises;
* a Bernoulli(p) event with a U(lo, hi) size comes from one word: u < p, size lo + (hi -
  lo) u / p (given u < p, u / p is uniform).

Word arrays have the counter axis first and the batch shape of the key after it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["key_words", "threefry2x32", "words", "uniforms", "normals", "bernoulli_uniform", "log_unit", "sincos_2pi"]

_ROT = ((13, 15, 26, 6), (17, 29, 16, 24))


def key_words(key):
    """(k1, k2) uint32 arrays from PRNG keys: new-style typed keys or raw uint32 (..., 2)."""
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    key = jnp.asarray(key)
    if key.dtype != jnp.uint32 or key.shape[-1] != 2:
        raise ValueError(f"expected Threefry keys (uint32 [..., 2]), got {key.dtype} {key.shape}")
    return key[..., 0], key[..., 1]


def _rotl(x, r):
    return (x << jnp.uint32(r)) | (x >> jnp.uint32(32 - r))


def threefry2x32(k1, k2, c1, c2):
    """The Threefry-2x32 block function (20 rounds) on broadcasting uint32 arrays."""
    k1, k2, c1, c2 = (jnp.asarray(a, jnp.uint32) for a in (k1, k2, c1, c2))
    ks = (k1, k2, k1 ^ k2 ^ jnp.uint32(0x1BD11BDA))
    x0, x1 = c1 + ks[0], c2 + ks[1]
    for i in range(5):
        for r in _ROT[i % 2]:
            x0 = x0 + x1
            x1 = _rotl(x1, r) ^ x0
        x0 = x0 + ks[(i + 1) % 3]
        x1 = x1 + ks[(i + 2) % 3] + jnp.uint32(i + 1)
    return x0, x1


def words(key, k, n: int, stream: int = 0):
    """n uint32 words for step k of a stream, shape (n,) + the key's shape: pair j is
    Threefry(key; k, stream * 2^20 + j) (x0 to the first half, x1 to the second)."""
    k1, k2 = key
    m = -(-n // 2)
    if m >= 2 ** 20:
        raise ValueError("at most 2^21 words per step")
    c = (jnp.arange(m, dtype=jnp.uint32) + jnp.uint32(stream * 2 ** 20)).reshape((m,) + (1,) * jnp.ndim(k1))
    a, b = threefry2x32(k1, k2, jnp.asarray(k).astype(jnp.uint32), c)
    return jnp.concatenate([a, b], axis=0)[:n]


def uniforms(w, dtype):
    """Uniforms in (0, 1) from uint32 words."""
    if np.dtype(dtype) == np.float64:
        return (w.astype(dtype) + 0.5) * (2.0 ** -32)
    return ((w >> jnp.uint32(8)).astype(dtype) + 0.5) * (2.0 ** -24)


# Taylor coefficients: sin x = x sum_k (-1)^k x^2k / (2k+1)!, cos x = sum_k (-1)^k x^2k / (2k)!
# on |x| <= pi/4 (truncation below 1e-16 relative with 8 resp. 9 terms); 2 atanh(s) =
# 2 sum_k s^(2k+1) / (2k+1) on |s| <= 3 - 2 sqrt 2 (10 terms)
_SIN = tuple((-1) ** k / float(np.prod(np.arange(1, 2 * k + 2, dtype=np.float64))) for k in range(8))
_COS = tuple((-1) ** k / float(np.prod(np.arange(1, 2 * k + 1, dtype=np.float64))) for k in range(9))
_ATANH = tuple(2.0 / (2 * k + 1) for k in range(10))


def _horner(coefs, y):
    out = coefs[-1]
    for c in coefs[-2::-1]:
        out = out * y + c
    return out


def sincos_2pi(u):
    """(sin 2 pi u, cos 2 pi u) for u in [0, 1]: exact reduction to the nearest quarter turn
    (u - q/4 is exact in binary floating point), then Taylor polynomials on |x| <= pi/4."""
    dtype = u.dtype
    q = jnp.round(4.0 * u)
    x = (2.0 * np.pi) * (u - 0.25 * q)
    y = x * x
    s = x * _horner(tuple(dtype.type(c) for c in _SIN), y)
    c = _horner(tuple(dtype.type(c) for c in _COS), y)
    n = q.astype(jnp.int32) & 3
    sin = jnp.where(n == 0, s, jnp.where(n == 1, c, jnp.where(n == 2, -s, -c)))
    cos = jnp.where(n == 0, c, jnp.where(n == 1, -s, jnp.where(n == 2, -c, s)))
    return sin, cos


def log_unit(u):
    """Natural log of positive normal floats (the uniforms here): u = m 2^e with m in
    [sqrt(1/2), sqrt(2)) from the bits, log m = 2 atanh((m - 1) / (m + 1)) by its series."""
    dtype = u.dtype
    if dtype == jnp.float64:
        it, mbits, bias = jnp.int64, 52, 1023
    else:
        it, mbits, bias = jnp.int32, 23, 127
    bits = jax.lax.bitcast_convert_type(u, it)
    e = (bits >> mbits) - bias
    m = jax.lax.bitcast_convert_type((bits & ((1 << mbits) - 1)) | (bias << mbits), dtype)  # [1, 2)
    big = m > np.sqrt(2.0)
    m = jnp.where(big, 0.5 * m, m)
    e = jnp.where(big, e + 1, e).astype(dtype)
    s = (m - 1.0) / (m + 1.0)
    return s * _horner(tuple(dtype.type(c) for c in _ATANH), s * s) + e * dtype.type(np.log(2.0))


def normals(w, dtype):
    """Standard normals (one per word; an even number of words, axis 0) by Box-Muller on
    pairs (w_j, w_j+n/2)."""
    n = w.shape[0]
    if n % 2:
        raise ValueError("normals() needs an even number of words")
    u = uniforms(w, dtype)
    u1, u2 = u[: n // 2], u[n // 2:]
    r = jnp.sqrt(-2.0 * log_unit(u1))
    sin, cos = sincos_2pi(u2)
    return jnp.concatenate([r * cos, r * sin], axis=0)


def bernoulli_uniform(w, p, lo, hi, dtype):
    """lo + (hi - lo) u / p where u < p (probability p), else 0, from one word each."""
    u = uniforms(w, dtype)
    p = jnp.asarray(p, dtype)
    return jnp.where(u < p, lo + (hi - lo) * u / jnp.maximum(p, jnp.finfo(dtype).tiny), 0.0)
