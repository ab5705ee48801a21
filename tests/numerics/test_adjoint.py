"""What makes reverse mode cheaper without changing it: the cotangent barriers
(circumnav_jax.numerics.adjoint), the closed-form derivative of the symmetric inverses (smallmat) and
the residuals the closed loop saves under remat. Each: the same values, the same derivative."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from circumnav_jax.numerics import adjoint
from circumnav_jax.sim import closed_loop
from circumnav_jax.numerics import smallmat as sm
from circumnav_jax.experiment import tuning as tu
from circumnav_jax.studies.circumnavigation import tuning as cnt


def _f(x, one):
    a = jnp.sin(x) * x
    b = adjoint.barrier((a, x > 0, jnp.arange(3)), one)  # bool and int leaves pass through
    return jnp.sum(b[0] ** 2 * jnp.where(b[1], 1.0, -2.0)) + jnp.sum(b[2])


def test_barrier_is_the_identity_with_the_same_derivative():
    x = jnp.linspace(-2.0, 3.0, 7)
    one = adjoint.runtime_one(x)
    assert float(one) == 1.0
    assert float(_f(x, one)) == float(_f(x, None))
    g = jax.grad(_f)(x, one)
    g0 = jax.grad(_f)(x, None)
    np.testing.assert_array_equal(np.asarray(g), np.asarray(g0))  # x / 1 is exact
    # the mechanism: the cotangent division survives compilation (it is what stops XLA
    # from copying the cotangent's computation into each consumer)
    hlo = jax.jit(jax.grad(_f)).lower(x, one).compile().as_text()
    assert " divide(" in hlo


def _g(x, one):
    a = jnp.sin(x) * x
    b = adjoint.keep((a, x > 0, 2.0), one)  # bool leaves and Python floats pass through
    return jnp.sum(b[0] ** 2 * jnp.where(b[1], 1.0, -2.0)) * b[2]


def test_keep_is_the_identity_with_the_same_derivatives():
    """adjoint.keep: the values, the reverse-mode and the forward-mode derivative exactly as
    without it (x / 1 is exact), and the forward division survives compilation (what stores
    the value instead of letting XLA copy it into each consumer)."""
    x = jnp.linspace(-2.0, 3.0, 7)
    one = adjoint.runtime_one(x)
    assert float(_g(x, one)) == float(_g(x, None))
    np.testing.assert_array_equal(np.asarray(jax.grad(_g)(x, one)), np.asarray(jax.grad(_g)(x, None)))
    t = jnp.cos(x)
    np.testing.assert_array_equal(np.asarray(jax.jvp(lambda v: _g(v, one), (x,), (t,))[1]),
                                  np.asarray(jax.jvp(lambda v: _g(v, None), (x,), (t,))[1]))
    assert " divide(" in jax.jit(_g).lower(x, one).compile().as_text()


def test_keep_finite_is_the_identity_with_the_same_derivatives():
    """adjoint.keep_finite (the divisor 1 + 0 x made from the value itself): finite values and
    NaN exactly unchanged, the same reverse- and forward-mode derivatives, non-float leaves
    passed through, and the division survives compilation."""
    x = jnp.asarray(np.array([-2.0, -0.5, 0.0, 1e-300, 3.0, 1e150, np.nan]))  # all finite through h

    def h(v, store):
        a = jnp.sin(v) * v
        b = adjoint.keep_finite(a, v > 0)[0] if store else a
        return jnp.nansum(b ** 2)

    (a_kept, flag) = adjoint.keep_finite(jnp.sin(x) * x, x > 0)
    np.testing.assert_array_equal(np.asarray(a_kept), np.asarray(jnp.sin(x) * x))  # NaN where NaN
    assert flag.dtype == jnp.bool_
    fin = x[:-1]
    assert float(h(fin, True)) == float(h(fin, False))
    np.testing.assert_array_equal(np.asarray(jax.grad(h)(fin, True)), np.asarray(jax.grad(h)(fin, False)))
    t = jnp.cos(fin)
    np.testing.assert_array_equal(np.asarray(jax.jvp(lambda v: h(v, True), (fin,), (t,))[1]),
                                  np.asarray(jax.jvp(lambda v: h(v, False), (fin,), (t,))[1]))
    assert " divide(" in jax.jit(lambda v: h(v, True)).lower(fin).compile().as_text()


@pytest.mark.parametrize("filt, inflate, compensate, bound", [("modified_kf", True, False, 0.7),
                                                               ("bias_compensated_kf", False, True, 0.6)])
def test_keep_stops_the_copies_in_the_relative_filter(filt, inflate, compensate, bound):
    """A relative filter's step on a batch, compiled with and without the forward stores: with
    them XLA no longer copies the Kalman update into every output kernel, so the step has
    far fewer arithmetic operations (without them it would be the same count, a ratio of 1).
    Measured with the rows of the update one at a time (sequential_update, and the
    bias-compensated KF's correction as two rows): the modified KF 611 against 996, the
    bias-compensated KF 979 against 1,980. Before, with the joint update: 694 against 1,390
    (the product-form Joseph update before that: 816 against 1,834); the bias-compensated
    KF 1,018 against 3,442 with its Woodbury correction (1,650 before that stored C, the
    damped Sigma, W and C W: its P_bc kernels recomputed the posterior's first two
    columns)."""
    from circumnav_jax.estimation import relative_kf as rk
    from circumnav_jax.sim.scenario import default_params

    p = default_params(np.float64).filt
    B = 64
    s0 = rk.flatten_state(jax.vmap(lambda _: getattr(rk, filt)(0.1).init(p))(jnp.arange(B)))
    inp = tuple(jnp.full(B, v) for v in (3.0, 0.1, -0.05, 0.2, 0.1))

    def ops(keep):
        step = rk._make_flat_step(0.1, inflate, compensate, keep)
        hlo = jax.jit(lambda s, i, p: step(s, i, p)[0]).lower(s0, inp, p).compile().as_text()
        return sum(hlo.count(f" {o}(") for o in ("multiply", "add", "subtract", "divide", "negate"))

    with_keep, without = ops(True), ops(False)
    assert with_keep < bound * without, (with_keep, without)


def _tuner_grad(names=("kp", "kv", "k_rho", "U1", "a", "q_scale")):
    """The tuner's gradient on a 1 s, 2-trial problem (traced afresh: monkeypatches apply)."""
    prob = cnt.problem(horizon_s=1.0)
    tn = tu.Tuner(prob, names, 2, devices=jax.devices()[:1])
    return tn.loss_and_grad(tn.z0() + 0.03, tn.keys(jax.random.PRNGKey(5), 2))[1]


@pytest.fixture(scope="module")
def g_shipped():
    """The tuner's gradient as shipped (barriers, forward stores, saved residuals), computed
    once for the three comparisons below (each computes its variant afresh)."""
    return _tuner_grad()


@pytest.mark.parametrize("module, name, plain", [
    # the barriers (closed loop, relative filters, DKF) replaced by the identity: the same up to
    # the order of XLA's sums
    (adjoint, "barrier", lambda tree, one: tree),
    # the relative filters' and the DKF's forward stores replaced by the identity (the forward
    # values differ in the last bits, where FMA contraction follows the kernel boundaries)
    (adjoint, "keep", lambda tree, one: tree),
    # the visibility mask and the UWB ranges recomputed under remat instead of saved
    (closed_loop, "REMAT_SAVED", ()),
], ids=["barriers", "forward_stores", "saved_residuals"])
def test_tuning_gradient_unchanged_by(monkeypatch, g_shipped, module, name, plain):
    """The tuner's gradient as shipped and with one of its speed devices taken out (adjoint.barrier,
    adjoint.keep, closed_loop.REMAT_SAVED): the same, relative 1e-12 on a 1 s, 2-trial problem."""
    monkeypatch.setattr(module, name, plain)
    g_plain = _tuner_grad()
    assert np.all(np.abs(g_shipped) > 0)
    np.testing.assert_allclose(g_shipped, g_plain, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("n, inv, closed_form", [(3, sm.inv3_sym, sm._inv_sym_ldl),
                                                 (4, sm.inv4_sym, sm._inv_sym_ldl)])
def test_symmetric_inverse_derivative_written_out(n, inv, closed_form):
    """inv3_sym / inv4_sym: the closed form's values bit for bit, and its derivative
    (dY = -Y dX Y written out) equal to autodiff through the closed form to rounding
    (relative 1e-12), in reverse and forward mode, on a batch of SPD matrices with a
    broadcast (unbatched) entry."""
    rng = np.random.default_rng(3)
    L = rng.normal(size=(n, n, 5))
    A = np.einsum("ikb,jkb->ijb", L, L) + 0.5 * np.eye(n)[:, :, None]
    A[0, 0] = 2.0 + A[0, 0].mean()  # one entry shared by the batch (shape ())

    def entries(A):  # entry (0, 0) unbatched: its cotangent is summed over the batch
        return [[A[i, j] if (i, j) != (0, 0) else A[0, 0, 0] for j in range(n)] for i in range(n)]

    def loss(f):
        def g(A):
            Y = f(entries(A))
            return sum(jnp.sum(jnp.sin((i + 1) * Y[i][j] + j)) for i in range(n) for j in range(n))
        return g

    Y, Y0 = inv(entries(A)), closed_form(entries(A))
    for i in range(n):
        for j in range(n):
            np.testing.assert_array_equal(np.asarray(Y[i][j]), np.broadcast_to(np.asarray(Y0[i][j]), (5,)))
            assert Y[i][j] is Y[j][i]  # exactly symmetric
    Aj = jnp.asarray(A)
    np.testing.assert_allclose(jax.grad(loss(inv))(Aj), jax.grad(loss(closed_form))(Aj), rtol=1e-12, atol=1e-14)
    t = jnp.asarray(rng.normal(size=A.shape))
    t = t + jnp.swapaxes(t, 0, 1)
    np.testing.assert_allclose(jax.jvp(loss(inv), (Aj,), (t,))[1], jax.jvp(loss(closed_form), (Aj,), (t,))[1],
                               rtol=1e-12)
    # a structural zero (the int 0 of smallmat) is a float zero to the inverse
    D = [[2.0 if i == j else sm.ZERO for j in range(n)] for i in range(n)]
    assert float(inv(D)[0][0]) == 0.5 and float(inv(D)[0][1]) == 0.0
