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



def _inv3_sym_cofactors(S):
    """Inverse of a symmetric 3x3 by cofactors (entries above the diagonal are used)."""
    a, b, c = S[0][0], S[0][1], S[0][2]
    e, f, i = S[1][1], S[1][2], S[2][2]
    c00 = e * i - f * f
    c01 = c * f - b * i
    c02 = b * f - c * e
    c11 = a * i - c * c
    c12 = b * c - a * f
    c22 = a * e - b * b
    idet = 1.0 / (a * c00 + b * c01 + c * c02)
    return [[c00 * idet, c01 * idet, c02 * idet],
            [c01 * idet, c11 * idet, c12 * idet],
            [c02 * idet, c12 * idet, c22 * idet]]


def _inv4_sym_blocks(M):
    """Inverse of a symmetric 4x4 (invertible leading 2x2 block, e.g. SPD) by 2x2 blocks and
    the Schur complement S = D - B' A^-1 B; only the upper triangle is computed and the
    result is exactly symmetric: [[A^-1 + X S^-1 X', -X S^-1], [., S^-1]] with X = A^-1 B."""
    A = [[M[0][0], M[0][1]], [M[0][1], M[1][1]]]
    B = [[M[0][2], M[0][3]], [M[1][2], M[1][3]]]
    D = [[M[2][2], M[2][3]], [M[2][3], M[3][3]]]
    a, b, d = A[0][0], A[0][1], A[1][1]
    ia = 1.0 / (a * d - b * b)
    Ai = [[d * ia, -b * ia], [-b * ia, a * ia]]
    X = mm(Ai, B)
    BtX = mm(T(B), X)
    s00, s01, s11 = D[0][0] - BtX[0][0], D[0][1] - BtX[0][1], D[1][1] - BtX[1][1]
    isd = 1.0 / (s00 * s11 - s01 * s01)
    Si = [[s11 * isd, -s01 * isd], [-s01 * isd, s00 * isd]]
    TR = [[-(X[i][0] * Si[0][j] + X[i][1] * Si[1][j]) for j in range(2)] for i in range(2)]
    tl = {(i, j): Ai[i][j] - (TR[i][0] * X[j][0] + TR[i][1] * X[j][1]) for i in range(2) for j in range(i, 2)}
    out = [[None] * 4 for _ in range(4)]
    out[0][0], out[0][1], out[1][1] = tl[0, 0], tl[0, 1], tl[1, 1]
    out[1][0] = out[0][1]
    for i in range(2):
        for j in range(2):
            out[i][2 + j] = out[2 + j][i] = TR[i][j]
    out[2][2], out[2][3], out[3][3] = Si[0][0], Si[0][1], Si[1][1]
    out[3][2] = out[2][3]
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


inv3_sym = _symmetric_inverse(3, _inv3_sym_cofactors)
inv4_sym = _symmetric_inverse(4, _inv4_sym_blocks)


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


def inv4_array(M):
    """Inverse of (..., 4, 4) matrices with invertible leading 2x2 block (e.g. SPD), by
    2x2 blocks and the Schur complement S = D - C A^-1 B:
    [[A^-1 + A^-1 B S^-1 C A^-1, -A^-1 B S^-1], [-S^-1 C A^-1, S^-1]]."""
    A, B = M[..., :2, :2], M[..., :2, 2:]
    C, D = M[..., 2:, :2], M[..., 2:, 2:]
    Ai = inv2_array(A)
    AiB = Ai @ B
    CAi = C @ Ai
    Si = inv2_array(D - C @ AiB)
    TR = -AiB @ Si
    TL = Ai - TR @ CAi
    BL = -Si @ CAi
    return jnp.concatenate([jnp.concatenate([TL, TR], axis=-1), jnp.concatenate([BL, Si], axis=-1)], axis=-2)
