"""smallmat's closed-form inverses against numpy.linalg.inv on ill-conditioned matrices (hypothesis
property tests), their symmetry, and what they give on singular and non-finite input.

The matrices: A = Q diag(lam) Q' with Q a random orthogonal matrix and lam log-spaced between
s and s / cond (s a random scale 1e-3 .. 1e3, cond 1 .. 1e12, a random order), symmetrised; the
condition number used in the bound is numpy's 2-norm cond of the rounded matrix itself.

Tolerance: ||Y - inv_np||_F / ||inv_np||_F <= C cond eps with C = 4. Both are backward-stable
inversions (LDL' resp. LU of an SPD matrix for smallmat, LU with pivoting for numpy), so each is
within a small multiple of cond eps of the exact inverse; measured on 300 matrices per decade of
cond up to 1e12: at most 0.3 cond eps from numpy, 0.2 from the exact (rational) inverse, so C = 4
leaves a margin of 10. The closed forms used before (cofactors for 3x3, 2x2 blocks and a Schur
complement for 4x4) failed it from cond ~ 1e4 (7 cond eps) to 2e4 cond eps at 1e12 (relative
error 4: no correct digit).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from circumnav_jax.numerics import smallmat as sm

C = 4.0
BATCH = 8
PROP = settings(derandomize=True, max_examples=60, deadline=None)


def _spd(rng, n, cond, dtype=np.float64):
    Q, R = np.linalg.qr(rng.standard_normal((BATCH, n, n)))
    Q = Q * np.sign(np.diagonal(R, axis1=1, axis2=2))[:, None, :]
    lam = np.geomspace(1.0, 1.0 / cond, n) * 10.0 ** rng.uniform(-3, 3, (BATCH, 1))
    lam = rng.permuted(lam, axis=1)
    A = np.einsum("bij,bj,bkj->bik", Q, lam, Q)
    return (0.5 * (A + np.swapaxes(A, 1, 2))).astype(dtype)


def _general(rng, n, cond):
    """U diag(sigma) V' with sigma log-spaced from 1 to 1 / cond: not symmetric."""
    U = np.linalg.qr(rng.standard_normal((BATCH, n, n)))[0]
    V = np.linalg.qr(rng.standard_normal((BATCH, n, n)))[0]
    return np.einsum("bij,j,bkj->bik", U, np.geomspace(1.0, 1.0 / cond, n), V)


def _lists(A):
    n = A.shape[-1]
    return [[jnp.asarray(A[:, i, j]) for j in range(n)] for i in range(n)]


def _stack(Y):
    n = len(Y)
    return np.stack([np.stack([np.asarray(Y[i][j]) for j in range(n)], -1) for i in range(n)], -2)


_JIT = {}


def _call(name, A):
    """The inverse ``name`` of the batch A (B, n, n), jitted, as a (B, n, n) numpy array."""
    if name.endswith("_array"):
        f = _JIT.setdefault(name, jax.jit(getattr(sm, name)))
        return np.asarray(f(jnp.asarray(A)))
    f = _JIT.setdefault(name, jax.jit(getattr(sm, name)))
    return _stack(f(_lists(A)))


def _check(name, A, eps, c=C):
    Y = _call(name, A)
    assert Y.dtype == A.dtype
    A64 = A.astype(np.float64)
    ref = np.linalg.inv(A64)
    cond = np.linalg.cond(A64)
    err = np.linalg.norm(Y.astype(np.float64) - ref, axis=(1, 2)) / np.linalg.norm(ref, axis=(1, 2))
    assert np.all(err <= c * cond * eps), (name, err / (cond * eps))
    return Y


SYMMETRIC = [("inv3_sym", 3), ("inv4_sym", 4), ("inv2", 2), ("inv2_array", 2), ("inv4_array", 4)]


@pytest.mark.parametrize("name, n", SYMMETRIC)
def test_inverse_of_ill_conditioned_spd_matches_numpy(name, n):
    """float64, cond 1 .. 1e12: relative error <= 4 cond eps against numpy.linalg.inv; the result
    of the symmetric inverses is exactly symmetric."""
    eps = np.finfo(np.float64).eps

    @PROP
    @given(seed=st.integers(0, 2 ** 32 - 1), log_cond=st.floats(0.0, 12.0))
    def check(seed, log_cond):
        A = _spd(np.random.default_rng(seed), n, 10.0 ** log_cond)
        Y = _check(name, A, eps)
        if name.endswith("_sym"):
            np.testing.assert_array_equal(Y, np.swapaxes(Y, 1, 2))

    check()


@pytest.mark.parametrize("name, n", [("inv3_sym", 3), ("inv4_sym", 4), ("inv4_array", 4)])
def test_inverse_float32(name, n):
    """float32, cond 1 .. 1e5 (cond eps = 1.2e-2 at the top): the same bound, against numpy's
    float64 inverse of the float32 matrix."""
    eps = np.finfo(np.float32).eps

    @PROP
    @given(seed=st.integers(0, 2 ** 32 - 1), log_cond=st.floats(0.0, 5.0))
    def check(seed, log_cond):
        _check(name, _spd(np.random.default_rng(seed), n, 10.0 ** log_cond, np.float32), eps)

    check()


@pytest.mark.parametrize("name", ["inv2", "inv2_array"])
def test_general_2x2_inverse(name):
    """inv2 and inv2_array are general (not only symmetric): the same bound on U S V' matrices."""
    eps = np.finfo(np.float64).eps

    @PROP
    @given(seed=st.integers(0, 2 ** 32 - 1), log_cond=st.floats(0.0, 12.0))
    def check(seed, log_cond):
        _check(name, _general(np.random.default_rng(seed), 2, 10.0 ** log_cond), eps)

    check()


def test_symmetric_inverse_results_are_the_same_entries():
    """inv3_sym / inv4_sym return one object for (i, j) and (j, i)."""
    A = _spd(np.random.default_rng(0), 4, 1e3)
    for n, f in ((3, sm.inv3_sym), (4, sm.inv4_sym)):
        Y = f(_lists(A[:, :n, :n]))
        assert all(Y[i][j] is Y[j][i] for i in range(n) for j in range(n))


@pytest.mark.parametrize("name, n", [("inv3_sym", 3), ("inv4_sym", 4), ("inv4_array", 4)])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_entry_gives_all_nan(name, n, bad):
    """An inf or NaN anywhere (the upper triangle of the symmetric ones, mirrored; any entry of
    inv4_array) makes every entry NaN: no finite values computed from a broken matrix (without
    the guard an inf on the diagonal gave finite entries, e.g. zeros in its row)."""
    A = _spd(np.random.default_rng(1), n, 10.0)[:1]
    cases = []
    sym = name.endswith("_sym")
    for i in range(n):
        for j in range(i if sym else 0, n):
            B = A.copy()
            B[0, i, j] = bad
            if sym:
                B[0, j, i] = bad
            cases.append(B)
    Y = _call(name, np.concatenate(cases))
    assert np.all(np.isnan(Y)), np.argwhere(~np.isnan(Y))


@pytest.mark.parametrize("name, n", [("inv3_sym", 3), ("inv4_sym", 4), ("inv4_array", 4)])
def test_singular_with_a_zero_pivot_gives_no_finite_entry(name, n):
    """A singular matrix whose elimination meets an exactly zero pivot (a zero row and column;
    the zero matrix): inf/NaN everywhere, never finite values. (Where rounding leaves a tiny
    pivot instead, the result is huge and finite, as numpy.linalg.inv's: no check is made.)"""
    mats = []
    for k in range(n):
        d = np.ones(n)
        d[k] = 0.0
        mats.append(np.diag(d))
    mats.append(np.zeros((n, n)))
    with np.errstate(all="ignore"):
        Y = _call(name, np.stack(mats))
    assert not np.any(np.isfinite(Y))


def test_ldl_inverse_equals_numpy_on_well_conditioned_matrices_to_rounding():
    """On well-conditioned SPD matrices (cond <= 10) the new closed forms agree with numpy to a
    few eps, as the old ones did: nothing beyond rounding changed there."""
    eps = np.finfo(np.float64).eps
    A = np.concatenate([_spd(np.random.default_rng(s), 4, c) for s, c in enumerate((1.0, 2.0, 10.0))])
    for name, n in (("inv3_sym", 3), ("inv4_sym", 4), ("inv4_array", 4)):
        B = A[:, :n, :n]
        ref = np.linalg.inv(B)
        np.testing.assert_allclose(_call(name, B), ref, rtol=0, atol=40 * eps * np.max(np.abs(ref)))
