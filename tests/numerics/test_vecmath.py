"""vecmath (polynomial sin/cos/log for the CPU hot loops): accuracy against numpy over the whole
domain (hypothesis property tests, subnormals included), IEEE special values outside it (exact),
under jit and vmap, in float64 and float32, and the derivatives.

Tolerances (measured on 3e6 bit patterns spread over all positive floats and 2e6 near 1):
log's relative error is at most 2.0 eps (float64) resp. 1.85 eps (float32); the bound is 4 eps
relative (the module's "a few ulp"), a factor 2 of margin. sin/cos: the module's documented
bound, 4 eps + |x| eps / 4 (float64) resp. 4 eps + |x| eps (float32: its reduction constants
are float32-rounded), up to the largest argument it evaluates (2^52 resp. 2^23); sincos_2pi:
4 eps absolute for every finite u (its reduction is exact). The references are numpy's float64
functions on the (exact) float64 value of the input.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from circumnav_jax.numerics import vecmath

DTYPES = [np.float64, np.float32]
PROP = settings(derandomize=True, max_examples=150, deadline=None)
LIMIT = {np.float64: 2.0 ** 52, np.float32: 2.0 ** 23}  # sincos: beyond this, NaN (module docstring)


def _positive(dtype):
    """Arrays of positive finite floats: hypothesis's floats (edges, subnormals, the largest
    finite) mixed with uniformly drawn bit patterns (every binade equally often)."""
    fi = np.finfo(dtype)
    top = 0x7FF0000000000000 if dtype == np.float64 else 0x7F800000
    it = np.int64 if dtype == np.float64 else np.int32
    floats = st.floats(min_value=float(fi.smallest_subnormal), max_value=float(fi.max), allow_subnormal=True,
                       width=fi.bits)
    pattern = st.integers(1, top - 1).map(lambda b: float(np.array(b, it).view(dtype)))
    return hnp.arrays(dtype, 64, elements=st.one_of(floats, pattern))


def _f64(a):
    return np.asarray(a).astype(np.float64)


@pytest.mark.parametrize("dtype", DTYPES)
def test_log_matches_numpy_on_all_positive_floats(dtype):
    """|log x - numpy.log x| <= 4 eps |numpy.log x| for every positive finite float, subnormals
    included (log 1 = 0 exactly)."""
    eps = np.finfo(dtype).eps
    f = jax.jit(vecmath.log)

    @PROP
    @given(x=_positive(dtype))
    def check(x):
        got = np.asarray(f(jnp.asarray(x)))
        assert got.dtype == dtype
        ref = np.log(_f64(x))
        err = np.abs(_f64(got) - ref)
        assert np.all(err <= 4 * eps * np.abs(ref)), (x[np.argmax(err)], got[np.argmax(err)])

    check()


def _log_specials(dtype):
    fi = np.finfo(dtype)
    x = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, -np.nan, -1.0, -fi.tiny, -fi.smallest_subnormal, -fi.max,
                  fi.smallest_subnormal, fi.tiny / 3, fi.tiny, 1.0, 2.0, fi.max], dtype)
    with np.errstate(divide="ignore", invalid="ignore"):
        ref = np.log(_f64(x))
    return x, ref


@pytest.mark.parametrize("dtype", DTYPES)
def test_log_special_values_are_ieee(dtype):
    """log(+-0) = -inf, log(x < 0) = NaN (also -inf and negative subnormals), log(+inf) = +inf,
    log(NaN) = NaN, subnormals finite (not the -inf that XLA's flush-to-zero gives), exactly,
    eagerly, under jit and under jit of vmap."""
    x, ref = _log_specials(dtype)
    xs = jnp.asarray(x)
    for f in (vecmath.log, jax.jit(vecmath.log), jax.jit(jax.vmap(vecmath.log))):
        got = np.asarray(f(xs))
        assert got.dtype == dtype
        np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
        np.testing.assert_array_equal(got[np.isinf(ref)], ref[np.isinf(ref)])
        fin = np.isfinite(ref)
        assert np.all(np.abs(_f64(got[fin]) - ref[fin]) <= 4 * np.finfo(dtype).eps * np.abs(ref[fin]))
    # a scalar, inside a larger jitted expression
    assert float(jax.jit(lambda a: vecmath.log(a) * 2.0)(jnp.asarray(0.0, dtype))) == -np.inf


@pytest.mark.parametrize("dtype", DTYPES)
def test_log_derivative_is_one_over_x(dtype):
    """d log x = dx / x: equal to jax.numpy.log's derivative bit for bit on every value (positive,
    zero, negative, special), in reverse and forward mode; entries outside the domain do not make
    the gradient of the others NaN; the second derivative is -1/x^2."""
    x, _ = _log_specials(dtype)
    x = jnp.asarray(np.concatenate([x, np.geomspace(1e-30, 1e30, 50).astype(dtype)]))
    g = jax.jit(jax.vmap(jax.grad(vecmath.log)))(x)
    np.testing.assert_array_equal(np.asarray(g), np.asarray(jax.jit(jax.vmap(jax.grad(jnp.log)))(x)))
    t = jax.jit(lambda a: jax.jvp(vecmath.log, (a,), (jnp.ones_like(a),))[1])(x)
    np.testing.assert_array_equal(np.asarray(t), np.asarray(g))
    mixed = jnp.asarray(np.array([0.0, -1.0, np.nan, 2.0, 4.0], dtype))
    gm = np.asarray(jax.jit(jax.grad(lambda a: jnp.sum(vecmath.log(a))))(mixed))  # elementwise: 1/x, no NaN leaks
    np.testing.assert_array_equal(gm, np.array([np.inf, -1.0, np.nan, 0.5, 0.25], dtype))
    assert float(jax.jit(jax.grad(jax.grad(vecmath.log)))(jnp.asarray(2.0, dtype))) == -0.25


def _sincos_ref(x):
    return np.sin(_f64(x)), np.cos(_f64(x))


@pytest.mark.parametrize("dtype", DTYPES)
def test_sincos_matches_numpy_up_to_its_limit(dtype):
    """|error| <= 4 eps + |x| eps / 4 (float64) resp. 4 eps + |x| eps (float32) for every |x| up
    to 2^52 resp. 2^23; beyond 2^31 pi / 2 the quadrant used to overflow an int32 (now reduced
    mod 4 in floating point)."""
    eps = np.finfo(dtype).eps
    lim = LIMIT[dtype]
    f = jax.jit(vecmath.sincos)
    elems = st.one_of(st.floats(-lim, lim, width=np.finfo(dtype).bits),
                      st.floats(-8.0, 8.0, width=np.finfo(dtype).bits))

    @PROP
    @given(x=hnp.arrays(dtype, 64, elements=elems))
    def check(x):
        s, c = (_f64(a) for a in f(jnp.asarray(x)))
        rs, rc = _sincos_ref(x)
        bound = 4 * eps + np.abs(_f64(x)) * eps * (0.25 if dtype == np.float64 else 1.0)
        assert np.all(np.abs(s - rs) <= bound) and np.all(np.abs(c - rc) <= bound)

    check()
    if dtype == np.float64:  # the quadrant beyond int32 (it used to come out wrong: errors of order 1)
        x = np.array([1e10, -3.5e9, 2.0 ** 40 + 1.0])
        s, c = (np.asarray(a) for a in f(jnp.asarray(x)))
        np.testing.assert_allclose(s, np.sin(x), atol=4 * 2.0 ** -52 + 2.0 ** 40 * 2.0 ** -54)
        np.testing.assert_allclose(c, np.cos(x), atol=4 * 2.0 ** -52 + 2.0 ** 40 * 2.0 ** -54)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sincos_non_finite_and_too_large_give_nan(dtype):
    """inf, -inf, NaN and |x| > 2^52 (float64) resp. 2^23 (float32) -- where the reduction has
    no correct bit left -- give NaN for both, never a finite wrong value (it used to give
    values like 1e40); the limit itself is still evaluated. Under jit and jit of vmap."""
    lim = LIMIT[dtype]
    x = np.array([np.inf, -np.inf, np.nan, np.nextafter(dtype(lim), dtype(np.inf)), -2 * lim, 1e20,
                  np.finfo(dtype).max, lim, -lim, 0.5], dtype)
    nan = np.array([True] * 7 + [False] * 3)
    for f in (jax.jit(vecmath.sincos), jax.jit(jax.vmap(vecmath.sincos))):
        for out in f(jnp.asarray(x)):
            out = np.asarray(out)
            assert out.dtype == dtype
            np.testing.assert_array_equal(np.isnan(out), nan)
            assert np.all(np.abs(out[~nan]) <= 1.0)
    # the derivative inside the range is unchanged by the guard: cos resp. -sin
    xs = jnp.asarray(np.array([0.3, 1e3, 2.5e4], dtype))
    np.testing.assert_allclose(np.asarray(jax.jit(jax.vmap(jax.grad(lambda v: vecmath.sincos(v)[0])))(xs)),
                               np.cos(_f64(xs)), atol=8 * np.finfo(dtype).eps + 2.5e4 * np.finfo(dtype).eps)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sincos_store_changes_no_value(dtype):
    """sincos(x, store=True) (each of sin and cos computed once and stored): bit for bit the
    values of store=False, NaN where they are NaN, and the same derivative up to the last
    bits (FMA contraction follows the kernel boundaries: within 4 eps of values of order 1)."""
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.uniform(-50, 50, 997), [np.inf, -np.inf, np.nan, 2.0 * LIMIT[dtype], 0.0]]).astype(dtype)
    for f in (jax.jit(lambda v: vecmath.sincos(v, True)), jax.jit(jax.vmap(lambda v: vecmath.sincos(v, True)))):
        for a, b in zip(f(jnp.asarray(x)), jax.jit(vecmath.sincos)(jnp.asarray(x))):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    xs = jnp.asarray(x[:997])
    g = [np.asarray(jax.jit(jax.vmap(jax.grad(lambda v, s=s: vecmath.sincos(v, s)[0] * vecmath.sincos(v, s)[1])))(xs))
         for s in (True, False)]
    np.testing.assert_allclose(g[0], g[1], rtol=0, atol=4 * np.finfo(dtype).eps)


@pytest.mark.parametrize("dtype", DTYPES)
def test_sincos_2pi_exact_reduction_for_every_finite_u(dtype):
    """sincos_2pi(u) = (sin 2 pi u, cos 2 pi u) of the float u within 4 eps absolute for every
    finite u (the reference reduces u mod 1 exactly first), also |u| > max / 4 where 4 u would
    overflow; inf and NaN give NaN (never +-inf or a finite value)."""
    eps = np.finfo(dtype).eps
    f = jax.jit(vecmath.sincos_2pi)
    fi = np.finfo(dtype)
    elems = st.one_of(st.floats(0.0, 1.0, width=fi.bits), st.floats(allow_nan=False, allow_infinity=False,
                                                                     width=fi.bits))

    @PROP
    @given(u=hnp.arrays(dtype, 64, elements=elems))
    def check(u):
        s, c = (_f64(a) for a in f(jnp.asarray(u)))
        frac = np.fmod(_f64(u), 1.0)  # exact
        assert np.all(np.abs(s - np.sin(2 * np.pi * frac)) <= 4 * eps)
        assert np.all(np.abs(c - np.cos(2 * np.pi * frac)) <= 4 * eps)

    check()
    u = np.array([np.inf, -np.inf, np.nan, fi.max, 1e9 + 0.25 if dtype == np.float64 else 2.0 ** 30], dtype)
    for g in (jax.jit(vecmath.sincos_2pi), jax.jit(jax.vmap(vecmath.sincos_2pi))):
        s, c = (np.asarray(a) for a in g(jnp.asarray(u)))
        np.testing.assert_array_equal(np.isnan(s), [True, True, True, False, False])
        np.testing.assert_array_equal(np.isnan(c), [True, True, True, False, False])
        assert s[3] == 0.0 and c[3] == 1.0  # the largest float is a whole number of turns
        assert abs(s[4] - (1.0 if dtype == np.float64 else 0.0)) <= 4 * eps  # quadrant beyond int32


def test_exact_integer_conversions_without_a_conversion_instruction():
    """vecmath.log's int64 -> float64 conversions by bit tricks (AVX2 has no such
    instruction): exactly float(i) over their ranges, ends included."""
    from circumnav_jax.numerics.vecmath import _int_to_float, _mantissa_to_float

    rng = np.random.default_rng(3)
    m = np.concatenate([rng.integers(0, 2 ** 52, 10000), [0, 1, 2 ** 52 - 1, 2 ** 51, 2 ** 51 - 1]]).astype(np.int64)
    e = np.concatenate([rng.integers(-2 ** 51 + 1, 2 ** 51, 10000), np.arange(-1200, 1200),
                        [-2 ** 51 + 1, 2 ** 51 - 1]]).astype(np.int64)
    np.testing.assert_array_equal(np.asarray(_mantissa_to_float(jnp.asarray(m), np.dtype(np.float64))),
                                  m.astype(np.float64))
    np.testing.assert_array_equal(np.asarray(_int_to_float(jnp.asarray(e), np.dtype(np.float64))), e.astype(np.float64))
