"""JAX relative filters vs the plain NumPy oracle (circumnav_jax.reference.numpy_filters).

Identical inputs from ``simulate_circle_pair`` (4 trials x 300 steps, default params),
run through ``jit(vmap(run_filter))`` and through ``run_numpy_filter`` (generic dense
matrices, np.linalg.solve / inv, independent of the structured smallmat algebra).

Tolerance (float64): elementwise |jax - numpy| <= 1e-12 + 1e-9 |numpy| for x, P, NIS,
innovation and S (``assert_allclose(rtol=1e-9, atol=1e-12)``); the ``updated`` flags
and status codes must be identical. The observed differences are ~1e-14 (x, P), so the
tolerance leaves room for rounding only, not for any modelling difference.
"""

import jax
import numpy as np
import pytest

from circumnav_jax.reference import numpy_filters as nr
from circumnav_jax.estimation import filter_registry as rf
from circumnav_jax.estimation import relative_kf
from circumnav_jax.sim import scenario, two_quadrotor as simulation

N_TRIALS, N_STEPS = 4, 300
RTOL, ATOL = 1e-9, 1e-12
SIGMA_DELTA = {"paper": 0.002, "calibrated": 2e-4}


@pytest.fixture(scope="module")
def sim_inputs():
    sc = scenario.Scenario(n_steps=N_STEPS, burn_in_s=0.0)
    prm = scenario.default_params()
    key = jax.random.PRNGKey(20240611)
    keys = jax.vmap(lambda t: jax.random.fold_in(key, t))(np.arange(N_TRIALS))
    traj = jax.jit(jax.vmap(lambda k: simulation.simulate_circle_pair(k, sc, prm)))(keys)
    inputs = jax.tree_util.tree_map(np.asarray, traj.inputs)
    assert np.all(np.isfinite(inputs.d[:, 1:]))
    return sc, prm, inputs


def _inject_nans(inputs):
    """NaN / inf in d, delta and u_prev at a few steps of each trial."""
    d, delta, u = inputs.d.copy(), inputs.delta.copy(), inputs.u_prev.copy()
    d[0, [40, 41, 150]] = np.nan
    d[1, 60] = np.inf
    delta[1, [80, 200], 0] = np.nan
    delta[2, 100, 1] = -np.inf
    u[2, 120] = np.nan
    u[3, 130, 0] = np.inf
    d[3, 250:260] = np.nan
    delta[3, 270:275] = np.nan
    return relative_kf.RelInputs(d, delta, u), {
        (0, 40), (0, 41), (0, 42), (0, 150), (0, 151), (1, 60), (1, 61), (1, 80), (1, 200),
        (2, 100), (2, 120), (3, 130), (3, 260), *((3, t) for t in range(250, 260)),
        *((3, t) for t in range(270, 275)),
    }


@pytest.fixture(scope="module")
def jax_runners():
    """One compiled jit(vmap(run_filter)) per filter; params are traced arguments."""
    out = {}
    for name in rf.FILTERS:
        filt = rf.make_filter(name, 0.1)

        def run(p, inp, filt=filt):
            _, (st, info) = rf.run_filter(filt, p, inp)
            return st.x, st.P, info.nis, info.updated, info.status, info.innovation, info.S

        out[name] = jax.jit(jax.vmap(run, in_axes=(None, 0)))
    return out


@pytest.mark.parametrize("with_nans", [False, True], ids=["clean", "nans"])
@pytest.mark.parametrize("sd", list(SIGMA_DELTA), ids=list(SIGMA_DELTA))
@pytest.mark.parametrize("name", list(rf.FILTERS))
def test_jax_matches_numpy_oracle(name, sd, with_nans, sim_inputs, jax_runners):
    sc, prm, inputs = sim_inputs
    fp = prm.filt._replace(sigma_delta=np.full(2, SIGMA_DELTA[sd]))
    skipped = set()
    if with_nans:
        inputs, skipped = _inject_nans(inputs)
    x, P, nis, upd, status, innov, S = (np.asarray(v) for v in jax_runners[name](fp, inputs))
    ref = nr.run_numpy_filter(name, fp, inputs, sc.dt)

    assert x.shape == ref["x"].shape == (N_TRIALS, N_STEPS, 4)
    assert P.shape == ref["P"].shape == (N_TRIALS, N_STEPS, 4, 4)
    np.testing.assert_array_equal(upd, ref["updated"])
    np.testing.assert_array_equal(status, ref["status"])
    np.testing.assert_allclose(x, ref["x"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(P, ref["P"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(nis, ref["nis"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(innov, ref["innovation"], rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(S, ref["S"], rtol=RTOL, atol=ATOL)
    assert np.all(np.isfinite(x)) and np.all(np.isfinite(P))

    # the first step never updates (no previous range); every injected step predicts only
    assert not upd[:, 0].any()
    for b, t in skipped:
        assert not upd[b, t], (b, t)
    n_expected = N_TRIALS * N_STEPS - N_TRIALS - len(skipped)
    assert upd.sum() == n_expected


def test_loop_per_trial_equals_batched(sim_inputs):
    sc, prm, inputs = sim_inputs
    inputs, _ = _inject_nans(inputs)
    small = relative_kf.RelInputs(inputs.d[:, :60], inputs.delta[:, :60], inputs.u_prev[:, :60])
    for name in nr.NUMPY_FILTERS:
        a = nr.run_numpy_filter(name, prm.filt, small, sc.dt)
        b = nr.run_numpy_filter_loop_per_trial(name, prm.filt, small, sc.dt)
        for k in ("x", "P", "nis"):
            np.testing.assert_allclose(a[k], b[k], rtol=1e-12, atol=1e-15)
        np.testing.assert_array_equal(a["updated"], b["updated"])
        # one unbatched trial gives the same as row 0
        c = nr.run_numpy_filter(name, prm.filt, relative_kf.RelInputs(
            small.d[0], small.delta[0], small.u_prev[0]), sc.dt)
        np.testing.assert_allclose(c["x"], a["x"][0], rtol=1e-12, atol=1e-15)


def test_status_codes_agree():
    assert nr.STATUS_OK == relative_kf.STATUS_OK
    assert nr.STATUS_NO_PREVIOUS_RANGE == relative_kf.STATUS_NO_PREVIOUS_RANGE
    assert nr.STATUS_NONFINITE_INPUT == relative_kf.STATUS_NONFINITE_INPUT
    assert set(nr.NUMPY_FILTERS) == set(rf.FILTERS)


@pytest.mark.parametrize("module", ["numpy_filters", "numpy_world", "numpy_loop", "numpy_batched_loop"])
def test_numpy_reference_imports_no_jax(module):
    import ast
    import importlib
    import inspect

    tree = ast.parse(inspect.getsource(importlib.import_module(f"circumnav_jax.reference.{module}")))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            names.add((node.module or "").split(".")[0])
    assert "jax" not in names, names
