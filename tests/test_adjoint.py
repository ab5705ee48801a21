"""Cotangent barriers (circumnav_jax.adjoint): the identity forward, the same derivative."""

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax import adjoint
from circumnav_jax import tuning as tu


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


def test_tuning_gradient_unchanged_by_the_barriers(monkeypatch):
    """The tuner's gradient with the barriers (closed loop, relative filters, DKF) and with
    adjoint.barrier replaced by the identity: the same up to the order of XLA's sums
    (relative 1e-12 on a 1 s, 2-trial problem)."""
    prob = tu.problem(horizon_s=1.0)
    names = ("kp", "kv", "k_rho", "U1", "a", "q_scale")
    grads = []
    for on in (True, False):
        if not on:
            monkeypatch.setattr(adjoint, "barrier", lambda tree, one: tree)
        tn = tu.Tuner(prob, names, 2, devices=jax.devices()[:1])
        loss, g, _ = tn.loss_and_grad(tn.z0() + 0.03, tn.keys(jax.random.PRNGKey(5), 2))
        grads.append(g)
    assert np.all(np.abs(grads[0]) > 0)
    np.testing.assert_allclose(grads[0], grads[1], rtol=1e-12, atol=1e-15)
