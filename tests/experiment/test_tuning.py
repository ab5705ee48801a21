"""Gain tuning through the closed loop (circumnav_jax.experiment.tuning), at small size, on the
circumnavigation study's tuning problem; the tuned-parameter file (circumnav_jax.agent.tuned_file).

One Tuner (every tunable parameter, a 3 s horizon, 4 trials) is compiled once for the module
and serves the finite-difference check, the grid-search comparison and the resume test.
"""

import json

import jax
import numpy as np
import pytest

from circumnav_jax.agent import tuned_file as tf
from circumnav_jax.experiment import tuning as tu
from circumnav_jax.studies.circumnavigation import tuning as cnt
from circumnav_jax.studies.registry import TUNING_STUDIES, tuning_study

HORIZON_S = 3.0
TRIALS = 4


@pytest.fixture(scope="module")
def tuner():
    return tu.Tuner(cnt.problem(horizon_s=HORIZON_S), tuple(tu.TUNABLE), TRIALS)


def test_gradient_matches_central_differences(tuner):
    """Reverse mode through the whole loop vs central differences (float64, h = 1e-5 in the
    unconstrained coordinates) for every tunable parameter, at a point off the defaults.
    Tolerance: relative 1e-4 (the issue's), plus an absolute 1e-10 floor for derivatives
    that are zero or at the differences' round-off (eps * J / h ~ 1e-12 here)."""
    z = tuner.z0() + 0.05 * np.arange(len(tuner.names)) / len(tuner.names)
    res = tu.gradient_check(tuner, z, jax.random.PRNGKey(3), h=1e-5)
    for name, (ad, fd, _) in res.items():
        assert abs(ad - fd) <= 1e-4 * abs(fd) + 1e-10, (name, ad, fd)
    # the gradient is informative for the gains and the filter parameters (not vanishing) ...
    for name in ("kp", "kv", "k_rho", "U1", "g", "a", "q_scale", "sigma_star_scale", "sigma_delta_scale"):
        assert abs(res[name][0]) > 1e-7, (name, res[name])
    # ... and exactly zero for the yaw gain: yaw acts only through visibility, which is
    # piecewise constant (the documented limit of the pathwise gradient)
    assert res["k_psi"][0] == 0.0


def test_surrogate_tracks_exact_loss(tuner):
    """The smooth saturation (p = 20) changes the objective by under 5 % (its largest
    deviation from the clip is 3.4 %, at ||u|| = U, and only saturated steps see it), and
    ranks two parameter points the same way as the exact loss."""
    key = jax.random.PRNGKey(11)
    z0 = tuner.z0()
    z1 = z0.copy()
    z1[tuner.names.index("kp")] += 0.7
    e0, s0 = (np.mean(tuner.evaluate(z0, key, TRIALS, smooth=s)[0]) for s in (False, True))
    e1, s1 = (np.mean(tuner.evaluate(z1, key, TRIALS, smooth=s)[0]) for s in (False, True))
    assert abs(s0 / e0 - 1) < 0.05 and abs(s1 / e1 - 1) < 0.05, (e0, s0, e1, s1)
    assert (e1 < e0) == (s1 < s0)


def test_optimiser_reaches_grid_best(tuner):
    """On fixed trials, Adam over (kp, kv) reaches the best loss of a dense 9 x 9 grid (z
    offsets -1.5..1.5, i.e. 0.22x..4.5x the defaults) within 5 %."""
    key = jax.random.PRNGKey(5)
    zs = np.linspace(-1.5, 1.5, 9)
    g = tu.grid_search(tuner, key, TRIALS, {"kp": zs, "kv": zs})
    z, losses = tu.minimise(tuner, key, 60, free=("kp", "kv"), learning_rate=0.1)
    assert min(losses) <= 1.05 * g["best"], (min(losses), g["best"], tuner.values(z))
    assert losses[-1] < losses[0]
    # only the free parameters moved
    moved = [n for n, a, b in zip(tuner.names, z, tuner.z0()) if a != b]
    assert set(moved) <= {"kp", "kv"}


def test_interrupted_tuning_resumes_identically(tuner, tmp_path):
    """Stop after 3 of 6 steps (checkpoint at the step-2 validation), re-run: the same loss
    curve, chosen step and tuned values as an uninterrupted run."""
    cfg = tu.TuneConfig(names=tuner.names, horizon_s=HORIZON_S, steps=6, trials=TRIALS, validation_trials=TRIALS,
                        test_trials=TRIALS, eval_every=2, patience=10, learning_rate=0.1)
    full = tu.tune(cfg, cnt.TUNING, out=str(tmp_path / "full.json"), progress=False, tuner=tuner,
                   evaluate_variants=False)
    part = tmp_path / "part.json"
    r = tu.tune(cfg, cnt.TUNING, out=str(part), progress=False, tuner=tuner, evaluate_variants=False, stop_after=3)
    assert r == {"interrupted_at": 3} and not part.exists()
    resumed = tu.tune(cfg, cnt.TUNING, out=str(part), progress=False, tuner=tuner, evaluate_variants=False)
    assert resumed["resumed_from"] == 2
    assert resumed["loss_curve"] == full["loss_curve"]
    assert resumed["values"] == full["values"] and resumed["best_step"] == full["best_step"]
    assert resumed["heldout_improvement"] == full["heldout_improvement"]
    # the file is complete and loadable; a different configuration refuses the checkpoint
    d = tf.load_tuned(str(part))
    assert d["provenance"]["fingerprint"] == cfg.fingerprint() and d["config"]["steps"] == 6
    with pytest.raises(ValueError, match="different tuning configuration"):
        tu.tune(tu.TuneConfig(**{**cfg.__dict__, "steps": 7}), cnt.TUNING, out=str(part), progress=False,
                tuner=tuner, evaluate_variants=False)
    with pytest.raises(ValueError, match="tunes on"):  # the configuration names the study it tunes on
        tu.tune(tu.TuneConfig(**{**cfg.__dict__, "scenario": "other"}), cnt.TUNING, progress=False, tuner=tuner)


def test_paired_improvement_ci():
    rng = np.random.default_rng(0)
    a = 1.0 + 0.1 * rng.standard_normal(400)
    b = 0.8 * a + 0.01 * rng.standard_normal(400)
    r = tu.paired_improvement(a, b)
    assert r["ci"][0] < 0.2 < r["ci"][1] and r["ci"][1] - r["ci"][0] < 0.01
    r0 = tu.paired_improvement(a, a + 0.01 * rng.standard_normal(400))
    assert r0["ci"][0] < 0 < r0["ci"][1]


def test_bad_configuration_is_named():
    with pytest.raises(ValueError, match="unknown tunable parameter 'kq'"):
        tf.canonical_names("kp,kq")
    with pytest.raises(ValueError, match="given twice"):
        tf.canonical_names("krho,k_rho")
    assert tf.canonical_names("kp, krho,U1") == ("kp", "k_rho", "U1")
    with pytest.raises(ValueError, match="horizon_s"):
        cnt.problem(horizon_s=0.35)
    with pytest.raises(ValueError, match="unknown tuning scenario 'nope'; available: circumnavigation"):
        tuning_study("nope")
    assert TUNING_STUDIES == {"circumnavigation": cnt.TUNING} and list(cnt.EVAL_VARIANTS)[0] == "held-out"
    with pytest.raises(ValueError, match="unknown target filter"):
        tu.Tuner(cnt.problem(horizon_s=1.0), ("kp",), 2, target_filter="nope")
    with pytest.raises(ValueError, match="unknown optax optimizer"):
        tu._optimizer(tu.TuneConfig(optimizer="nosuch"))


def test_tuned_file_applies_and_is_checked(tmp_path):
    from circumnav_jax.sim.scenario import default_params
    from circumnav_jax.studies import circumnavigation as cn

    params = default_params()
    cl = cn.scenario_params(3, 1, params, np.float64, n_slots=3)
    p = tmp_path / "t.json"
    p.write_text(json.dumps({"format": "circumnav-tuned/1", "values": {"kp": 2.5, "a": 0.2, "q_scale": 3.0}}))
    t = tf.load_tuned(str(p))
    p2, cl2 = tf.apply_tuned(t, params, cl)
    assert float(cl2.control.kp) == 2.5 and float(p2.filt.a) == 0.2
    np.testing.assert_array_equal(p2.filt.q, 3.0 * np.asarray(params.filt.q))
    assert float(cl2.control.kv) == float(cl.control.kv)  # untouched
    p3, cl3 = tf.apply_tuned(t, params)  # a study without a closed loop: filter values only
    assert cl3 is None and float(p3.filt.a) == 0.2
    for bad, msg in (({"format": "x"}, "not a circumnav tuned-parameter file"),
                     ({"format": "circumnav-tuned/1", "values": {"zz": 1.0}}, "unknown tuned parameter"),
                     ({"format": "circumnav-tuned/1", "values": {"a": 1.5}}, "not a valid value"),
                     ({"format": "circumnav-tuned/1", "values": {"kp": -1.0}}, "not a valid value")):
        p.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=msg):
            tf.load_tuned(str(p))
    with pytest.raises(FileNotFoundError, match="not found"):
        tf.load_tuned(str(tmp_path / "missing.json"))
    # the tuning module re-exports the file's API
    assert tu.load_tuned is tf.load_tuned and tu.apply_tuned is tf.apply_tuned and tu.TUNABLE is tf.TUNABLE


def test_grad_cost_measures_both_interleaved(enable_x64):
    """circumnav bench --tuning-horizon: the tuner's gradient step and forward evaluation,
    timed alternately; the ratio is the one of the medians (structure only: no timing is
    asserted)."""
    r = tu.grad_cost(cnt.TUNING, horizon_s=1.0, trials=2, repeats=3, names=("kp", "kv"))
    assert r["steps"] == 10 and r["trials"] == 2 and r["names"] == ["kp", "kv"]
    assert len(r["grad_step_seconds"]) == len(r["forward_seconds"]) == 3
    assert r["grad_cost_ratio"] == r["grad_step_seconds_median"] / r["forward_seconds_median"]
    assert all(t > 0 for t in r["grad_step_seconds"] + r["forward_seconds"])
    with pytest.raises(ValueError, match="repeats"):
        tu.grad_cost(cnt.TUNING, horizon_s=1.0, trials=2, repeats=0)
