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
  sin/cos of 2 pi u are polynomials (:mod:`~circumnav_jax.numerics.vecmath`, within a few ulp of
  libm), because XLA's CPU float64 log, sin and cos are several times slower;
* a Bernoulli(p) event with a U(lo, hi) size comes from one word: u < p, size lo + (hi -
  lo) u / p (given u < p, u / p is uniform).

Word arrays have the counter axis first and the batch shape of the key after it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.numerics import vecmath

__all__ = ["key_words", "threefry2x32", "words", "uniforms", "normals", "bernoulli_uniform"]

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


def normals(w, dtype):
    """Standard normals (one per word; an even number of words, axis 0) by Box-Muller on
    pairs (w_j, w_j+n/2)."""
    n = w.shape[0]
    if n % 2:
        raise ValueError("normals() needs an even number of words")
    u = uniforms(w, dtype)
    u1, u2 = u[: n // 2], u[n // 2:]
    r = jnp.sqrt(-2.0 * vecmath.log(u1))
    sin, cos = vecmath.sincos_2pi(u2)
    return jnp.concatenate([r * cos, r * sin], axis=0)


def bernoulli_uniform(w, p, lo, hi, dtype):
    """lo + (hi - lo) u / p where u < p (probability p), else 0, from one word each."""
    u = uniforms(w, dtype)
    p = jnp.asarray(p, dtype)
    return jnp.where(u < p, lo + (hi - lo) * u / jnp.maximum(p, jnp.finfo(dtype).tiny), 0.0)
