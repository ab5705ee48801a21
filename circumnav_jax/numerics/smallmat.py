"""Small dense matrices as nested Python lists of scalars, with structural zeros.

Why this exists: the relative filters work on 4x4 covariances and 3x3 innovation
covariances, run over thousands of trials with ``vmap``. XLA on CPU handles batched
tiny ``dot_general`` and ``solve`` badly (well under 1 M filter-steps/s), while the same
arithmetic written as scalar expressions becomes a handful of fused elementwise loops over
the trial axis (several M filter-steps/s). Writing the matrices as lists of traced scalars
keeps the code readable as matrix algebra, and entries that are the Python literal ``0``
(structural zeros, e.g. in H = [[delta', 0], [0, dt I]]) are skipped at trace time, so
the block structure costs nothing.

Entries are jax scalars (or arrays that broadcast), Python floats, or the int ``0``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["ZERO", "mm", "T", "add", "sub", "scale", "inv2", "inv3_sym", "inv4_sym", "sym_from_upper", "upper",
           "to_lists", "to_array", "vec", "quad_form", "symmetrize_upper",
           "inv2_array", "inv4_array"]

ZERO = 0  # a structural zero: skipped by every operation below


def _is_zero(a) -> bool:
    return isinstance(a, int) and not isinstance(a, bool) and a == 0


def _mul(a, b):
    if _is_zero(a) or _is_zero(b):
        return ZERO
    if isinstance(a, float) and a == 1.0:
        return b
    if isinstance(b, float) and b == 1.0:
        return a
    return a * b


def _add(a, b):
    if _is_zero(a):
        return b
    if _is_zero(b):
        return a
    return a + b


def _neg(a):
    return ZERO if _is_zero(a) else -a


def mm(A, B):
    """Matrix product of nested lists, skipping structural zeros."""
    n, m, p = len(A), len(B), len(B[0])
    out = []
    for i in range(n):
        row = []
        for j in range(p):
            s = ZERO
            for k in range(m):
                s = _add(s, _mul(A[i][k], B[k][j]))
            row.append(s)
        out.append(row)
    return out


def T(A):
    """Transpose."""
    return [list(r) for r in zip(*A)]


def add(A, B):
    return [[_add(a, b) for a, b in zip(ra, rb)] for ra, rb in zip(A, B)]


def sub(A, B):
    return [[_add(a, _neg(b)) for a, b in zip(ra, rb)] for ra, rb in zip(A, B)]




def scale(a, A):
    """a * A for a scalar (or broadcastable array) a."""
    return [[_mul(a, e) for e in row] for row in A]


def vec(v):
    """Column vector (n x 1) from a list."""
    return [[e] for e in v]



def quad_form(v, A):
    """v' A v for a list v."""
    return mm([list(v)], mm(A, vec(v)))[0][0]


def inv2(S):
    """Inverse of a general 2x2 by cofactors."""
    a, b, c, d = S[0][0], S[0][1], S[1][0], S[1][1]
    idet = 1.0 / (a * d - b * c)
    return [[d * idet, -b * idet], [-c * idet, a * idet]]



def _unit_lower_inverse(L, n: int):
    """The strictly lower entries of L^-1 for a unit lower-triangular L (nested lists; the
    diagonal is 1 and the upper entries are None), by forward substitution column by column."""
    M = [[None] * n for _ in range(n)]
    for j in range(n):
        for i in range(j + 1, n):
            m = -L[i][j]
            for k in range(j + 1, i):
                m = m - L[i][k] * M[k][j]
            M[i][j] = m
    return M


def _inv_sym_ldl(S):
    """Inverse of a symmetric positive definite n x n (entries above the diagonal are used) by
    S = L D L' (unit lower L, no pivoting): Y = L^-T D^-1 L^-1, computed on the upper triangle,
    so the result is exactly symmetric. As accurate as ``numpy.linalg.inv`` (relative error a
    fraction of cond(S) eps, tested to cond 1e12), where cofactor and 2x2-block closed forms
    lose up to a factor cond^(1/2) more (5e-5 relative at cond 1e8).

    No checks, as ``numpy.linalg.inv``: a singular matrix gives inf/NaN where a pivot is exactly
    0 and huge finite values where rounding leaves a tiny one; a non-finite entry (inf, NaN)
    anywhere in the upper triangle makes every entry NaN; a symmetric matrix that is not
    positive definite is inverted as long as its leading principal minors are not 0, without
    the accuracy guarantee."""
    n = len(S)

    def a(i, j):
        return S[min(i, j)][max(i, j)]

    L = [[None] * n for _ in range(n)]
    W = [[None] * n for _ in range(n)]  # W[i][j] = L[i][j] d[j]
    idv = [None] * n  # 1 / d
    # one NaN for any inf or NaN entry, 0 otherwise (its sum is then inf or NaN), added to the
    # last pivot, which every entry of the inverse reads
    tot = a(0, 0)
    for i in range(n):
        for j in range(i, n):
            if (i, j) != (0, 0):
                tot = tot + a(i, j)
    for j in range(n):
        d = a(j, j)
        for k in range(j):
            d = d - L[j][k] * W[j][k]
        if j == n - 1:
            d = d + 0.0 * tot
        idv[j] = 1.0 / d
        for i in range(j + 1, n):
            w = a(j, i)
            for k in range(j):
                w = w - W[i][k] * L[j][k]
            W[i][j] = w
            L[i][j] = w * idv[j]
    M = _unit_lower_inverse(L, n)  # L^-1 below the (unit) diagonal
    N = [[M[k][i] * idv[k] if i < k else None for i in range(n)] for k in range(n)]  # D^-1 L^-1
    out = [[None] * n for _ in range(n)]
    for i in range(n):  # Y[i][j] = sum_{k >= j} M[k][i] idv[k] M[k][j], i <= j, M[k][k] = 1
        for j in range(i, n):
            y = idv[j] if i == j else N[j][i]
            for k in range(j + 1, n):
                y = y + N[k][i] * M[k][j]
            out[i][j] = out[j][i] = y
    return out


def _symmetric_inverse(n: int, inverse):
    """``inverse`` (a closed form on the upper triangle of a symmetric n x n) with its
    derivative written out, dY = -Y dX Y (Y = X^-1), instead of the derivative of every
    step of the closed form.

    The values are those of ``inverse``. The derivative is the exact derivative of the
    inverse: it equals autodiff of the closed form up to rounding, in a fraction of the
    operations (reverse mode transposes it into X_bar = -Y Y_bar Y). A custom JVP, so both
    forward and reverse mode work."""
    idx = [(i, j) for i in range(n) for j in range(i, n)]

    @jax.custom_jvp
    def on_upper(u):
        return tuple(upper(inverse(sym_from_upper(u, n))))

    @on_upper.defjvp
    def on_upper_jvp(primals, tangents):
        (u,), (du,) = primals, tangents
        y = on_upper(u)
        Y, dX = sym_from_upper(y, n), sym_from_upper(du, n)
        YdX = mm(Y, dX)
        return y, tuple(-sum(YdX[i][k] * Y[k][j] for k in range(n)) for i, j in idx)

    def inv(M):
        # one common shape and dtype for the entries (structural zeros become float zeros;
        # the cotangents of broadcast entries are summed back by the broadcast's transpose)
        u = [M[i][j] for i, j in idx]
        dtype = jnp.result_type(*u)
        return sym_from_upper(on_upper(tuple(jnp.broadcast_arrays(*[jnp.asarray(e, dtype) for e in u]))), n)

    inv.__doc__ = inverse.__doc__ + "\n\n    Derivative: dY = -Y dX Y, written out (:func:`_symmetric_inverse`)."
    return inv


inv3_sym = _symmetric_inverse(3, _inv_sym_ldl)
inv4_sym = _symmetric_inverse(4, _inv_sym_ldl)


def upper(A):
    """The upper-triangle entries of a square nested list, row by row."""
    n = len(A)
    return tuple(A[i][j] for i in range(n) for j in range(i, n))


def sym_from_upper(u, n: int):
    """The symmetric n x n nested list whose upper triangle (row by row) is ``u``."""
    out = [[None] * n for _ in range(n)]
    it = iter(u)
    for i in range(n):
        for j in range(i, n):
            out[i][j] = out[j][i] = next(it)
    return out


def symmetrize_upper(A):
    """Copy the upper triangle onto the lower one: an exactly symmetric matrix."""
    n = len(A)
    return [[A[min(i, j)][max(i, j)] for j in range(n)] for i in range(n)]


def to_lists(M):
    """Nested lists of scalars from a (..., n, m) array (static slices)."""
    return [[M[..., i, j] for j in range(M.shape[-1])] for i in range(M.shape[-2])]


def to_array(A, like):
    """Stack nested lists back into an array; structural zeros become zeros like ``like``."""
    z = jnp.zeros_like(like)

    def fill(e):
        return z if _is_zero(e) else jnp.asarray(e, dtype=z.dtype) + z

    return jnp.stack([jnp.stack([fill(e) for e in row], axis=-1) for row in A], axis=-2)


# ---- array-level closed-form inverses (batched over leading axes) ---------------------
# jnp.linalg.inv of a 4x4 is a LAPACK call per matrix on CPU (~0.7 us each under vmap);
# these closed forms are a few fused elementwise loops (~10x faster) and differentiable.

def inv2_array(M):
    """Inverse of (..., 2, 2) matrices by the adjugate formula."""
    a, b, c, d = M[..., 0, 0], M[..., 0, 1], M[..., 1, 0], M[..., 1, 1]
    det = a * d - b * c
    row0 = jnp.stack([d, -b], axis=-1)
    row1 = jnp.stack([-c, a], axis=-1)
    return jnp.stack([row0, row1], axis=-2) / det[..., None, None]


def _inv_lu(A):
    """Inverse of a general n x n with non-zero leading principal minors (e.g. SPD) by A = L U
    (Doolittle, no pivoting): Y = U^-1 L^-1. For SPD matrices as accurate as
    ``numpy.linalg.inv`` (a fraction of cond eps; no pivoting is needed there); an inf or NaN
    entry makes every entry NaN (as :func:`_inv_sym_ldl`)."""
    n = len(A)
    L = [[None] * n for _ in range(n)]
    U = [[None] * n for _ in range(n)]
    iu = [None] * n
    tot = sum((A[i][j] for i in range(n) for j in range(n) if (i, j) != (0, 0)), A[0][0])
    for j in range(n):
        for i in range(j + 1):
            u = A[i][j]
            for k in range(i):
                u = u - L[i][k] * U[k][j]
            U[i][j] = u
        if j == n - 1:
            U[j][j] = U[j][j] + 0.0 * tot  # NaN for any non-finite entry (read by every entry of Y)
        iu[j] = 1.0 / U[j][j]
        for i in range(j + 1, n):
            v = A[i][j]
            for k in range(j):
                v = v - L[i][k] * U[k][j]
            L[i][j] = v * iu[j]
    Li = _unit_lower_inverse(L, n)  # L^-1 below the (unit) diagonal
    Ui = [[None] * n for _ in range(n)]  # U^-1 on and above the diagonal
    for j in range(n):
        Ui[j][j] = iu[j]
        for i in range(j - 1, -1, -1):
            m = U[i][i + 1] * Ui[i + 1][j]
            for k in range(i + 2, j + 1):
                m = m + U[i][k] * Ui[k][j]
            Ui[i][j] = -iu[i] * m
    # Y[i][j] = sum_{k >= max(i, j)} Ui[i][k] Li[k][j], Li[k][k] = 1
    return [[sum((Ui[i][k] * Li[k][j] for k in range(max(i, j) + 1, n)), Ui[i][j] if i <= j else Ui[i][i] * Li[i][j])
             for j in range(n)] for i in range(n)]


def inv4_array(M):
    """Inverse of (..., 4, 4) matrices with non-zero leading principal minors (e.g. SPD) by
    LU without pivoting (:func:`_inv_lu`), as accurate as ``numpy.linalg.inv`` on SPD ones."""
    return to_array(_inv_lu(to_lists(M)), M[..., 0, 0])
