"""Cotangent barriers: where reverse mode should compute a cotangent once and store it.

Why this exists: in reverse mode through the closed loop, XLA's CPU fusion copies a cheap
elementwise computation into every kernel that reads it. The adjoint of a Kalman update
reads the cotangents of its outputs many times, so the adjoint of the whole update was
recomputed inside each of a dozen kernels (fusions of 1,500+ operations each, one per
input cotangent). A division is one of the operations XLA will not duplicate, so dividing a
cotangent by a runtime 1 makes XLA compute it once, store it, and let the kernels read it.

:func:`barrier` is the identity in the forward pass (the values flown and simulated do not
change) and divides the cotangents of its floating-point leaves by ``one`` in the backward
pass. ``one`` must be exactly 1 and unknown to the compiler: :func:`runtime_one` makes it
from a traced input. x / 1 is exact in IEEE arithmetic, so the derivative is unchanged; only
the order of the sums XLA emits can move it in the last bits.

Where they are: in :func:`~circumnav_jax.agent.phases.agent_update` (the relative filters' and the DKF's
outputs, the DKF prior, the neighbours' phases, the command), at the UWB links' end points
in the closed-loop step, in the relative filters' flat step (the prior's position block, y
and its variance, K, g and the posterior of the update's rows; the first row's K and posterior
of the bias-compensated KF's correction) and in the DKF update (the
indirect priors; in the covariance intersection, the two information matrices and the
fused information vector).
Each takes ``one`` from its own parameters (the control radius, the process noise), so the
barriers act whenever those are traced and fold away when they are constants.

The forward pass has the same problem: :func:`keep` stores a value (a division by the runtime
1 forward, and of its tangent, so its cotangent too) in the relative filters' step (the same
values as their barriers) and the CI DKF (the indirect priors, the inverses, the
information matrices).

The same problem has two other remedies elsewhere: the symmetric inverses of
:mod:`smallmat` carry their derivative written out (dY = -Y dX Y, far fewer operations
than autodiff through the closed form), and under ``remat`` the closed loop saves the two
forward values that many adjoint kernels recompute (``closed_loop.REMAT_SAVED``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["barrier", "keep", "keep_finite", "runtime_one"]


def _is_float(x) -> bool:  # a traced or device float array (Python and NumPy constants have no cotangent)
    return isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating)


def _on_float_leaves(op, tree, one):
    """``tree`` with its floating-point JAX array leaves replaced by ``op(those leaves, one)``
    (a tuple in, a tuple out); other leaves untouched; ``one`` None: ``tree`` itself."""
    if one is None:
        return tree
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    idx = [i for i, leaf in enumerate(leaves) if _is_float(leaf)]
    if not idx:
        return tree
    out = op(tuple(jnp.asarray(leaves[i]) for i in idx), jnp.asarray(one))
    for i, v in zip(idx, out):
        leaves[i] = v
    return jax.tree_util.tree_unflatten(treedef, leaves)


@jax.custom_vjp
def _barrier(xs, one):
    return xs


def _barrier_fwd(xs, one):
    return xs, one


def _barrier_bwd(one, g):
    return tuple(t / one.astype(t.dtype) for t in g), jnp.zeros_like(one)


_barrier.defvjp(_barrier_fwd, _barrier_bwd)


def barrier(tree, one):
    """``tree`` unchanged; in reverse mode each floating-point JAX array leaf's cotangent is
    divided by ``one`` (see the module docstring); other leaves pass through untouched.
    ``one`` None: a no-op."""
    return _on_float_leaves(_barrier, tree, one)


@jax.custom_jvp
def _keep(xs, one):
    return tuple(x / one.astype(x.dtype) for x in xs)


@_keep.defjvp
def _keep_jvp(primals, tangents):
    (xs, one), (dxs, _) = primals, tangents
    return _keep(xs, one), _keep(dxs, one)  # linear in the tangents; none through ``one``


def keep(tree, one):
    """``tree`` unchanged in value, computed once and stored, in both passes: each
    floating-point JAX array leaf is divided by ``one`` (a runtime 1), an operation XLA's CPU
    fusion does not copy into the kernels that read it, and so is its tangent, hence its
    cotangent in reverse mode (what :func:`barrier` does). Without it XLA recomputes a shared
    intermediate (a Kalman gain, a prior covariance) inside every kernel that reads it:
    the relative filters' step is about 1,400 arithmetic operations per trial-step with the
    copies and 700 without. Store only what is read by many and costs more than a few
    operations: a stored value is one kernel of its own, looping over the batch. x / 1 is
    exact; the values move only in the last bits, where FMA contraction follows the kernel
    boundaries. ``one`` None: a no-op."""
    return _on_float_leaves(_keep, tree, one)


def keep_finite(*xs):
    """``xs`` unchanged in value, each computed once and stored (as :func:`keep`), with the
    divisor made from the value itself: x / (1 + 0 x), exactly x wherever x is finite or NaN
    (an infinity would become NaN: only for values that are never infinite), as is its
    tangent. For a shared intermediate with no runtime 1 at hand (the sine and cosine of
    :func:`~circumnav_jax.numerics.vecmath.sincos`). Returns a tuple."""
    return tuple(_keep((x,), 1.0 + 0.0 * jax.lax.stop_gradient(x))[0] if _is_float(x) else x for x in xs)


def runtime_one(x):
    """Exactly 1.0, as 1 + 0 x: a value the compiler cannot fold when ``x`` is a traced input
    (if ``x`` is a constant it folds to the literal 1 and the barriers do nothing, harmlessly).
    ``x`` must be finite (0 * inf is NaN)."""
    x = jnp.asarray(x)
    return 1.0 + 0.0 * jnp.sum(x)
