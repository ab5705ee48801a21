"""Unit and property tests of the relative-localization filters (relative_kf.py, rls.py).

Inputs are a cheap NumPy circle pair (two quadrotors opposite on a 2 m circle, 30 s a
revolution, range noise 0.03 m after Algorithm 1, relative VIO noise 2e-4 m^2 per axis),
so these tests compile only the filters, not the simulator.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from circumnav_jax.reference import numpy_filters as nr
from circumnav_jax.estimation import filter_registry as rf
from circumnav_jax.estimation import relative_kf
from circumnav_jax.sim import scenario
from circumnav_jax.estimation.relative_kf import (
    STATUS_NO_PREVIOUS_RANGE, STATUS_NONFINITE_INPUT, STATUS_OK, RelInputs,
)

DT = 0.1
KF_NAMES = ("kf", "modified_kf", "bias_compensated_kf")


def circle_inputs(rng, n_trials, n_steps, d_sigma=0.03, delta_var=2e-4, radius=2.0, period=30.0):
    """(RelInputs with leading (B, T) axes, true p_ij (B, T, 2)) for a symmetric circle pair."""
    w = 2 * np.pi / period
    ph = rng.uniform(0, 2 * np.pi, (n_trials, 1))
    t = np.arange(1, n_steps + 1) * DT
    ang = w * t[None] + ph
    ang_prev = ang - w * DT
    p = 2 * radius * np.stack([np.cos(ang), np.sin(ang)], -1)
    p_prev = 2 * radius * np.stack([np.cos(ang_prev), np.sin(ang_prev)], -1)
    u_prev = -w * w * p_prev  # relative centripetal acceleration at k-1
    d = np.linalg.norm(p, axis=-1) + d_sigma * rng.standard_normal((n_trials, n_steps))
    delta = p - p_prev + np.sqrt(delta_var) * rng.standard_normal((n_trials, n_steps, 2))
    return RelInputs(d, delta, u_prev), p


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(12345)
    inputs, p = circle_inputs(rng, 3, 300)
    return inputs, p


@pytest.fixture(scope="module")
def params():
    return scenario.default_params().filt


@functools.lru_cache(maxsize=None)
def batched_runner(name):
    """jit(vmap(run_filter)) over trials, params traced (one compile per filter and shape)."""
    filt = rf.make_filter(name, DT)

    def run(p, inp):
        _, (s, info) = rf.run_filter(filt, p, inp)
        return s.x, s.P, info.nis, info.updated, info.status

    return jax.jit(jax.vmap(run, in_axes=(None, 0)))


@functools.lru_cache(maxsize=None)
def jitted_step(name):
    return jax.jit(rf.make_filter(name, DT).step)


def _run(name, p, inputs):
    return [np.asarray(v) for v in batched_runner(name)(p, inputs)]


# --------------------------------------------------------------------------- special cases


@pytest.mark.parametrize("how", ["a_tiny", "sigma_delta_zero"])
def test_modified_equals_classical_in_the_limit(how, data, params):
    """DESIGN pitfall 3: a -> 0 or Sigma_delta = 0 gives the classical KF (rtol 1e-12)."""
    inputs, _ = data
    p = params._replace(a=np.asarray(1e-300)) if how == "a_tiny" else params._replace(
        sigma_delta=np.zeros(2))
    xm, Pm, nism, _, _ = _run("modified_kf", p, inputs)
    xc, Pc, nisc, _, _ = _run("kf", p, inputs)
    np.testing.assert_allclose(xm, xc, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Pm, Pc, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(nism, nisc, rtol=1e-12, atol=1e-15)
    # and with the default a and Sigma_delta it is a different filter
    xd, *_ = _run("modified_kf", params, inputs)
    assert np.max(np.abs(xd - xc)) > 1e-3


def test_bias_compensated_is_classical_with_corrected_y_when_sigma_delta_zero(data, params):
    """With Sigma_delta = 0 the inflation and the errors-in-variables correction vanish:
    the bias-compensated KF is the classical KF fed with ytilde = (d_k^2 - d_{k-1}^2 +
    ||delta||^2)/2. We feed the classical KF ranges d' with d'_k^2 = d_k^2 +
    2 sum_{m<=k} ||delta_m||^2, whose paper-y equals ytilde (tolerance rtol 1e-9,
    atol 1e-12: d' goes through a sqrt and back)."""
    inputs, _ = data
    p = params._replace(sigma_delta=np.zeros(2))
    dd = np.sum(inputs.delta ** 2, -1)
    dd[:, 0] = 0.0  # the first step has no previous range
    d_mod = np.sqrt(inputs.d ** 2 + 2 * np.cumsum(dd, axis=1))
    xb, Pb, nisb, updb, _ = _run("bias_compensated_kf", p, inputs)
    xc, Pc, nisc, updc, _ = _run("kf", p, inputs._replace(d=d_mod))
    np.testing.assert_array_equal(updb, updc)
    np.testing.assert_allclose(xb, xc, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(Pb, Pc, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(nisb, nisc, rtol=1e-9, atol=1e-12)


def test_eiv_correction_vanishes_for_zero_sigma_delta():
    from circumnav_jax.numerics import smallmat as sm

    rng = np.random.default_rng(3)
    M = rng.standard_normal((4, 4))
    Ps = jnp.asarray(M @ M.T + np.eye(4))
    xs = jnp.asarray(rng.standard_normal(4))
    xbc, Pbc = relative_kf._errors_in_variables_correction(
        [xs[i] for i in range(4)], sm.to_lists(Ps), [jnp.asarray(0.3), jnp.asarray(-0.1)],
        [jnp.asarray(0.0), jnp.asarray(0.0)], jnp.asarray(0.05))
    np.testing.assert_array_equal(np.stack(xbc), xs)
    np.testing.assert_array_equal(sm.to_array(Pbc, xs[0]), Ps)


# --------------------------------------------------------------------------- non-finite inputs

BAD = {
    "d_nan": dict(d=np.nan),
    "d_inf": dict(d=np.inf),
    "d_neg_inf": dict(d=-np.inf),
    "delta_nan": dict(delta=np.array([np.nan, 0.1])),
    "delta_inf": dict(delta=np.array([0.2, np.inf])),
    "u_nan": dict(u_prev=np.array([np.nan, 1.0])),
    "u_inf": dict(u_prev=np.array([0.5, -np.inf])),
}


@pytest.mark.parametrize("case", list(BAD))
@pytest.mark.parametrize("name", KF_NAMES)
def test_nonfinite_input_predicts_only(name, case, data, params):
    """A non-finite d, delta or u: status NONFINITE_INPUT, no update, and the new state is
    exactly the prediction eq:predictKFM (with u -> 0 for a non-finite u); afterwards a
    lost range means 'no previous range' for one step, then updates resume."""
    inputs, _ = data
    filt = rf.make_filter(name, DT)
    step = jitted_step(name)
    s = filt.init(params)
    for k in range(40):
        s, _ = step(s, RelInputs(inputs.d[0, k], inputs.delta[0, k], inputs.u_prev[0, k]), params)
    good = dict(d=inputs.d[0, 40], delta=inputs.delta[0, 40], u_prev=inputs.u_prev[0, 40])
    bad = {**good, **BAD[case]}
    s1, info = step(s, RelInputs(**bad), params)

    assert int(info.status) == STATUS_NONFINITE_INPUT
    assert not bool(info.updated)
    assert float(info.nis) == 0.0
    u_used = bad["u_prev"] if np.all(np.isfinite(bad["u_prev"])) else np.zeros(2)
    A, Bm = nr.transition_matrices(DT)
    x_pred = A @ np.asarray(s.x) + Bm @ u_used
    P_pred = A @ np.asarray(s.P) @ A.T + np.diag(params.q)
    np.testing.assert_allclose(s1.x, x_pred, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(s1.P, P_pred, rtol=1e-14, atol=1e-15)
    assert np.all(np.isfinite(s1.x)) and np.all(np.isfinite(s1.P))
    np.testing.assert_array_equal(s1.d_prev, bad["d"])  # d_prev is always this step's d
    assert float(s1.k) == float(s.k) + 1

    nxt = RelInputs(inputs.d[0, 41], inputs.delta[0, 41], inputs.u_prev[0, 41])
    s2, info2 = step(s1, nxt, params)
    if case.startswith("d_"):
        assert int(info2.status) == STATUS_NO_PREVIOUS_RANGE and not bool(info2.updated)
        s3, info3 = step(s2, RelInputs(inputs.d[0, 42], inputs.delta[0, 42], inputs.u_prev[0, 42]),
                         params)
        assert int(info3.status) == STATUS_OK and bool(info3.updated)
    else:
        assert int(info2.status) == STATUS_OK and bool(info2.updated)
    assert np.all(np.isfinite(s2.x)) and np.all(np.isfinite(s2.P))


def test_first_step_has_no_previous_range(params):
    for name in rf.FILTERS:
        filt = rf.make_filter(name, DT)
        s, info = jitted_step(name)(filt.init(params), RelInputs(4.0, np.array([0.1, 0.0]),
                                                                 np.zeros(2)), params)
        assert int(info.status) == STATUS_NO_PREVIOUS_RANGE and not bool(info.updated)
        assert float(s.d_prev) == 4.0


@pytest.mark.parametrize("case", list(BAD))
def test_rls_nonfinite_input(case, data, params):
    """RLS: theta and P_theta are held, the state stays finite, status is set."""
    inputs, _ = data
    filt = rf.make_filter("rls", DT)
    step = jitted_step("rls")
    s = filt.init(params)
    for k in range(40):
        s, _ = step(s, RelInputs(inputs.d[0, k], inputs.delta[0, k], inputs.u_prev[0, k]), params)
    good = dict(d=inputs.d[0, 40], delta=inputs.delta[0, 40], u_prev=inputs.u_prev[0, 40])
    s1, info = step(s, RelInputs(**{**good, **BAD[case]}), params)
    assert int(info.status) == STATUS_NONFINITE_INPUT and not bool(info.updated)
    np.testing.assert_array_equal(s1.theta, s.theta)
    np.testing.assert_array_equal(s1.P_theta, s.P_theta)
    assert np.all(np.isfinite(s1.x)) and np.all(np.isfinite(s1.P))


# --------------------------------------------------------------------------- transforms


def test_vmap_equals_per_trial_loop(data, params):
    """vmap over trials == a loop of the unbatched jitted filter (rtol 1e-10, atol 1e-12:
    the two programs are compiled separately, so rounding differs; RLS with P_theta,0 =
    100 I amplifies it to ~1e-12 relative)."""
    inputs, _ = data
    for name in rf.FILTERS:
        xb, Pb, *_ = _run(name, params, inputs)
        filt = rf.make_filter(name, DT)
        one = jax.jit(lambda p, i, filt=filt: rf.run_filter(filt, p, i)[1][0])
        for b in range(inputs.d.shape[0]):
            s = one(params, RelInputs(inputs.d[b], inputs.delta[b], inputs.u_prev[b]))
            np.testing.assert_allclose(s.x, xb[b], rtol=1e-10, atol=1e-12, err_msg=name)
            np.testing.assert_allclose(s.P, Pb[b], rtol=1e-10, atol=1e-12, err_msg=name)


@functools.lru_cache(maxsize=None)
def jitted_grad(name):
    """jit(grad) of a final-position loss, compiled once per filter (the compile is slow)."""
    filt = rf.make_filter(name, DT)

    def loss(p, inp, p_true):
        s, _ = rf.run_filter(filt, p, inp)
        return jnp.sum((s.x[:2] - p_true) ** 2)

    return jax.jit(jax.grad(loss))


@pytest.mark.parametrize("name", list(rf.FILTERS))
def test_grad_wrt_a_and_q_is_finite(name, data, params):
    """jax.grad (under jit) of a final-position loss w.r.t. all RelFilterParams is finite,
    also through steps with NaN inputs; for the modified KF d/da is nonzero."""
    inputs, p = data
    d = inputs.d[0, :200].copy()
    delta = inputs.delta[0, :200].copy()
    u = inputs.u_prev[0, :200].copy()
    d[[50, 51]] = np.nan
    delta[90, 0] = np.nan
    u[120, 1] = np.inf
    inp = RelInputs(d, delta, u)
    g = jitted_grad(name)(params, inp, p[0, 199])
    for leaf in jax.tree_util.tree_leaves(g):
        assert np.all(np.isfinite(leaf)), g
    if name in KF_NAMES:
        assert np.any(np.asarray(g.q) != 0)
    if name == "modified_kf":
        assert float(g.a) != 0.0


def test_grad_bias_compensated_sigma_delta_zero_is_finite(data, params):
    """Regression: sqrt'(0) and r0/0 in the EIV damping once gave NaN gradients (values were fine)."""
    inputs, p = data
    inp = RelInputs(inputs.d[0, :200], inputs.delta[0, :200], inputs.u_prev[0, :200])
    g = jitted_grad("bias_compensated_kf")(params._replace(sigma_delta=np.zeros(2)), inp, p[0, 199])
    for leaf in jax.tree_util.tree_leaves(g):
        assert np.all(np.isfinite(leaf)), g


def test_grad_eiv_correction_isotropic_is_finite():
    """Regression, minimal case: isotropic Sigma_delta P_pp (first step from P0 = p0 I) or Sigma_delta = 0."""
    from circumnav_jax.numerics import smallmat as sm

    Ps = jnp.eye(4) * 1.0102

    def f(sd):
        xbc, Pbc = relative_kf._errors_in_variables_correction(
            [jnp.asarray(v) for v in (0.1, -0.2, 0.3, 0.0)], sm.to_lists(Ps),
            [jnp.asarray(0.1), jnp.asarray(0.05)], [sd[0], sd[1]], jnp.asarray(0.05))
        return sum(xbc) + jnp.sum(sm.to_array(Pbc, sd[0]))

    for sd in (jnp.asarray([0.002, 0.002]), jnp.zeros(2)):
        assert np.isfinite(float(f(sd)))
        assert np.all(np.isfinite(np.asarray(jax.grad(f)(sd)))), sd


# --------------------------------------------------------------------------- covariance properties

N_PROP_TRIALS, N_PROP_STEPS = 3, 300  # the shape of ``data``: reuses the compiled runners


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    seed=st.integers(0, 2 ** 32 - 1),
    log_sd=st.floats(-6.0, -1.5),
    log_s0=st.floats(-4.0, 0.0),
    log_s12=st.floats(-5.0, -1.0),
    log_q=st.floats(-7.0, -2.0),
    a=st.floats(1e-3, 0.99),
    log_p0=st.floats(-2.0, 2.0),
    radius=st.floats(0.3, 10.0),
    d_sigma=st.floats(0.0, 0.3),
    nan_frac=st.floats(0.0, 0.3),
)
def test_covariance_symmetric_positive_definite(seed, log_sd, log_s0, log_s12, log_q, a, log_p0,
                                                radius, d_sigma, nan_frac):
    """For random circle sequences, noise levels and filter parameters, with random NaN
    ranges/displacements, every posterior P of every filter is finite, symmetric and
    positive definite (Cholesky succeeds). Symmetry is checked to |P - P'| <= 1e-13
    max|P| per matrix, not bitwise: the library mirrors one traced scalar into both
    triangles, but XLA may duplicate that expression into two fusions whose rounding
    differs by an ulp."""
    rng = np.random.default_rng(seed)
    inputs, _ = circle_inputs(rng, N_PROP_TRIALS, N_PROP_STEPS, d_sigma=d_sigma, delta_var=10 ** log_sd,
                              radius=radius)
    d, delta = inputs.d.copy(), inputs.delta.copy()
    d[rng.random(d.shape) < nan_frac] = np.nan
    delta[rng.random(d.shape) < nan_frac / 3] = np.nan
    inputs = RelInputs(d, delta, inputs.u_prev)
    p = scenario.RelFilterParams(
        q=np.full(4, 10 ** log_q), sigma_star=np.array([10 ** log_s0, 10 ** log_s12, 10 ** log_s12]),
        sigma_delta=np.full(2, 10 ** log_sd) * rng.uniform(0.5, 2.0, 2), a=np.asarray(a),
        p0=np.asarray(10 ** log_p0), rls_lambda=np.asarray(0.99), rls_p0=np.asarray(100.0))
    for name in rf.FILTERS:
        x, P, nis, _, _ = _run(name, p, inputs)
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(P)) and np.all(np.isfinite(nis)), name
        scale = np.max(np.abs(P), axis=(-1, -2), keepdims=True)
        assert np.all(np.abs(P - np.swapaxes(P, -1, -2)) <= 1e-13 * scale), name
        np.linalg.cholesky(P)  # raises LinAlgError if any P is not positive definite
        assert np.all(nis >= 0), name


# --------------------------------------------------------------------------- float32


def test_float32_runs_finite(data, params):
    """float32 params and inputs (x64 enabled globally): results are float32, finite, and
    the position estimate stays within 1 cm of the float64 run."""
    inputs, _ = data
    p32 = jax.tree_util.tree_map(lambda v: np.asarray(v, np.float32), params)
    in32 = jax.tree_util.tree_map(lambda v: np.asarray(v, np.float32), inputs)
    for name in rf.FILTERS:
        x32, P32, nis32, _, _ = _run(name, p32, in32)
        assert x32.dtype == np.float32 and P32.dtype == np.float32, name
        assert np.all(np.isfinite(x32)) and np.all(np.isfinite(P32)) and np.all(np.isfinite(nis32))
        x64, *_ = _run(name, params, inputs)
        assert np.max(np.abs(x32[..., :2] - x64[..., :2])) < 1e-2, name
