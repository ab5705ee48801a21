"""Monte-Carlo engine: trial t is keyed by fold_in(key, t), so results do not depend on
the chunk size (or padding of the last chunk); the study's methods share noise draws
(every method's numbers are those of the method run alone on the trial's measurements)."""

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


# one unbatched simulation, compiled once for the tests that rebuild a trial's measurements
_simulate = jax.jit(lambda key, params: simulate_circle_pair(key, SC, params))


@pytest.fixture(scope="module")
def reference():
    return run_trials(_trial, jax.random.PRNGKey(3), 7, default_params(), chunk_size=7, progress=False)


@pytest.mark.parametrize("chunk", [1, 3, 4])
def test_results_do_not_depend_on_chunk_size(reference, chunk):
    """Chunks of 1, 3 and 4 trials (the last one padded) give the 7-chunk run's numbers."""
    # tolerance: identical per-trial programs; only the XLA vector width may differ
    # between chunk shapes, so allow last-bit rounding (1e-12 relative), not a different draw
    got = run_trials(_trial, jax.random.PRNGKey(3), 7, default_params(), chunk_size=chunk, progress=False)
    for k in reference:
        np.testing.assert_allclose(got[k], reference[k], rtol=1e-12, atol=1e-12)


def test_trial_t_uses_fold_in(reference):
    """Trial 5 of the run is the simulation of fold_in(key, 5) with each filter run on it by
    itself (ranges and final states, 1e-12: separately compiled, unbatched programs), and
    trial_keys(key, 2, 3)[1] is fold_in(key, 3)."""
    key = jax.random.PRNGKey(3)
    params = default_params()
    tr = _simulate(jax.random.fold_in(key, 5), params)
    finals = jax.jit(lambda inp: {m: run_filter(make_filter(m, SC.dt), params.filt, inp, lambda s, i, e: s.x)[1][-1]
                                  for m in ("kf", "modified_kf")})(tr.inputs)
    np.testing.assert_allclose(np.asarray(tr.inputs.d), reference["d"][5], rtol=1e-12, atol=1e-12)
    for m in ("kf", "modified_kf"):
        np.testing.assert_allclose(np.asarray(finals[m]), reference[m][5], rtol=1e-12, atol=1e-12, err_msg=m)
    k = trial_keys(key, 2, 3)  # trials 2, 3, 4
    assert np.array_equal(np.asarray(k[1]), np.asarray(jax.random.fold_in(key, 3)))


def test_different_trials_differ(reference):
    """Distinct trials get distinct draws: the ranges of trials 0 and 1 differ."""
    assert not np.allclose(reference["d"][0], reference["d"][1])


def test_study_methods_share_draws():
    """Common random numbers in the relative-localization study's trial function, checked on
    the draws themselves: for trials 0 and 1 of a run, every method's recorded estimates
    equal that method run on its own on the measurements simulate_circle_pair(fold_in(key, t))
    (1e-12: separately compiled programs), and the recorded truth and range error are those
    of that simulation. So each method sees exactly trial t's draws, adding or removing a
    method cannot change another's numbers, and the study's paired differences compare
    methods on identical measurements. Control: fed trial 1's measurements, each method is
    off trial 0's estimates by 0.46-0.68 m (measured), so the check tells draws apart; it
    asserts > 1e-2 m."""
    from circumnav_jax.studies.relative_localization.per_trial import trial
    from circumnav_jax.studies.relative_localization.setup import METHODS, method_filter_params

    params = default_params()
    key = jax.random.PRNGKey(21)
    n = 2
    res = run_trials(lambda k, p: trial(k, p, SC), key, n, params, chunk_size=n, progress=False)
    fparams = method_filter_params(params)
    every = SC.record_every

    @jax.jit
    def alone(inputs):  # each method by itself on given measurements: its estimates on the coarse grid
        return {m: run_filter(make_filter(m, SC.dt), fparams[m], inputs, lambda s, i, e: s.x[:2])[1][every - 1::every]
                for m in METHODS}

    trs = [_simulate(jax.random.fold_in(key, t), params) for t in range(n)]
    own = [jax.device_get(alone(tr.inputs)) for tr in trs]
    for t, tr in enumerate(trs):
        d_err = np.sqrt(np.mean((np.asarray(tr.inputs.d)[1:] - np.asarray(tr.d_true)[1:]) ** 2))
        np.testing.assert_allclose(res["uwb"]["d_err"][t], d_err, rtol=1e-12, err_msg=f"trial {t}")
        np.testing.assert_allclose(res["truth"]["p_t"][t], np.asarray(tr.p_ij)[every - 1::every], rtol=1e-12,
                                   atol=1e-12)
        for m in METHODS:
            np.testing.assert_allclose(res[m]["p_hat_t"][t], own[t][m], rtol=1e-12, atol=1e-12,
                                       err_msg=f"{m}, trial {t}")
    for m in METHODS:  # the control
        gap = np.max(np.abs(own[1][m] - res[m]["p_hat_t"][0]))
        assert gap > 1e-2, (m, gap)


def test_bad_trial_count():
    """n_trials = 0 is refused with an error naming it."""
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


def _tiny(key, scale):
    return {"x": scale * jax.random.normal(key)}


def test_progress_bar_shows_compiling_and_the_count_also_for_a_single_chunk(capsys):
    """progress=True: a bar even for one chunk, with the status "compiling" until the first
    chunk returns and the final count; progress=False and the default (stderr captured, no
    Jupyter kernel): no bar."""
    out = run_trials(_tiny, jax.random.PRNGKey(0), 3, np.float64(2.0), chunk_size=3, progress=True, desc="tiny")
    err = capsys.readouterr().err
    assert out["x"].shape == (3,)
    assert "tiny" in err and "compiling" in err and "1/1" in err
    assert "compiling" not in err.rstrip().split("\r")[-1]  # cleared once the chunk returned
    run_trials(_tiny, jax.random.PRNGKey(0), 4, np.float64(2.0), chunk_size=2, progress=True, desc="tiny")
    assert "2/2" in capsys.readouterr().err
    run_trials(_tiny, jax.random.PRNGKey(0), 3, np.float64(2.0), chunk_size=3, progress=False)
    run_trials(_tiny, jax.random.PRNGKey(0), 3, np.float64(2.0), chunk_size=3)
    assert capsys.readouterr().err == ""


def test_progress_default_follows_the_terminal_and_jupyter(monkeypatch):
    import sys
    import types

    from circumnav_jax.experiment.montecarlo import in_jupyter_kernel, show_progress

    class Stream:
        def __init__(self, tty):
            self.tty = tty

        def isatty(self):
            return self.tty

        def write(self, s):
            return len(s)

    assert show_progress(True) and not show_progress(False)
    monkeypatch.delitem(sys.modules, "ipykernel", raising=False)
    monkeypatch.setattr(sys, "stderr", Stream(True))
    assert show_progress(None)
    monkeypatch.setattr(sys, "stderr", Stream(False))
    assert not show_progress(None) and not in_jupyter_kernel()
    shell = types.SimpleNamespace(kernel=object())  # what get_ipython() returns inside a kernel
    monkeypatch.setitem(sys.modules, "ipykernel", types.ModuleType("ipykernel"))
    monkeypatch.setitem(sys.modules, "IPython", types.SimpleNamespace(get_ipython=lambda: shell))
    assert in_jupyter_kernel() and show_progress(None)
    monkeypatch.setitem(sys.modules, "IPython", types.SimpleNamespace(get_ipython=lambda: None))  # IPython, no kernel
    assert not in_jupyter_kernel() and not show_progress(None)
