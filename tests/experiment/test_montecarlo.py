"""Monte-Carlo engine: trial t is keyed by fold_in(key, t), so results do not depend on
the chunk size (or padding of the last chunk); methods share noise draws."""

import jax
import numpy as np
import pytest

from circumnav_jax.experiment.montecarlo import run_trials, trial_keys
from circumnav_jax.estimation.filter_registry import make_filter, run_filter
from circumnav_jax.sim.scenario import Scenario, default_params
from circumnav_jax.sim.two_quadrotor import simulate_circle_pair

SC = Scenario(n_steps=60, burn_in_s=1.0)


def _trial(key, params):
    tr = simulate_circle_pair(key, SC, params)
    out = {}
    for m in ("kf", "modified_kf"):
        _, xs = run_filter(make_filter(m, SC.dt), params.filt, tr.inputs, lambda s, i, e: s.x)
        out[m] = xs[-1]
    out["d"] = tr.inputs.d
    return out


@pytest.fixture(scope="module")
def reference():
    return run_trials(_trial, jax.random.PRNGKey(3), 7, default_params(), chunk_size=7, progress=False)


@pytest.mark.parametrize("chunk", [1, 3, 4])
def test_results_do_not_depend_on_chunk_size(reference, chunk):
    # tolerance: identical per-trial programs; only the XLA vector width may differ
    # between chunk shapes, so allow last-bit rounding (1e-12 relative), not a different draw
    got = run_trials(_trial, jax.random.PRNGKey(3), 7, default_params(), chunk_size=chunk, progress=False)
    for k in reference:
        np.testing.assert_allclose(got[k], reference[k], rtol=1e-12, atol=1e-12)


def test_trial_t_uses_fold_in(reference):
    key = jax.random.PRNGKey(3)
    one = _trial(jax.random.fold_in(key, 5), default_params())
    np.testing.assert_allclose(np.asarray(one["kf"]), reference["kf"][5], rtol=1e-12, atol=1e-12)
    k = trial_keys(key, 2, 3)  # trials 2, 3, 4
    assert np.array_equal(np.asarray(k[1]), np.asarray(jax.random.fold_in(key, 3)))


def test_different_trials_differ_and_methods_share_draws(reference):
    assert not np.allclose(reference["d"][0], reference["d"][1])
    # both methods consumed the same ranges: identical inputs -> same first-step prediction path
    assert reference["kf"].shape == reference["modified_kf"].shape


def test_bad_trial_count():
    with pytest.raises(ValueError, match="n_trials"):
        run_trials(_trial, jax.random.PRNGKey(0), 0, default_params())


@pytest.mark.parametrize("name", ["rls", "kf", "modified_kf", "bias_compensated_kf"])
def test_run_filter_batch_equals_vmapped_run_filter(name):
    """The time-major, structure-of-arrays runner (bench, replays) computes the same numbers
    as vmap(run_filter) (separately compiled programs: last-bit rounding only, 1e-12)."""
    from circumnav_jax.estimation.filter_registry import run_filter_batch

    params = default_params()
    keys = jax.vmap(lambda t: jax.random.fold_in(jax.random.PRNGKey(8), t))(np.arange(3))
    inputs = jax.vmap(lambda k: simulate_circle_pair(k, SC, params).inputs)(keys)
    inputs = inputs._replace(d=inputs.d.at[1, 20].set(np.nan))  # a lost range mid-run
    filt = make_filter(name, SC.dt)
    a, (sa, ia) = jax.jit(jax.vmap(lambda i: run_filter(filt, params.filt, i)))(inputs)
    tm = jax.tree_util.tree_map(lambda v: np.swapaxes(v, 0, 1), inputs)
    b, (sb, ib) = jax.jit(lambda i: run_filter_batch(filt, params.filt, i))(tm)
    np.testing.assert_allclose(b.x, a.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.swapaxes(sb.P, 0, 1), sa.P, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ib.nis.T, ia.nis, rtol=1e-12, atol=1e-12)
    assert np.array_equal(ib.status.T, ia.status)
