"""The open-loop multi-agent simulation, the network estimation step and the dkf-occlusion study."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from circumnav_jax.estimation import network_estimation as ce
from circumnav_jax.estimation import event_triggered_dkf as dkf
from circumnav_jax.agent import topology
from circumnav_jax.sim import open_loop as ols
from circumnav_jax.sim import visibility
from circumnav_jax.experiment.montecarlo import run_trials
from circumnav_jax.sim.scenario import Scenario, default_params
from circumnav_jax.sim.open_loop import default_open_loop_params
from circumnav_jax.studies import dkf_occlusion as study
from circumnav_jax.studies.dkf_occlusion import study as dk_run

SC = study.default_scenario()
PARAMS = default_params()


@pytest.fixture(scope="module")
def still_trial():
    ol = study.variant_params("still", SC, PARAMS)
    return jax.jit(lambda k: ols.simulate_open_loop(k, SC, PARAMS, ol))(jax.random.PRNGKey(3))


def _intervals(hidden):
    edges = np.flatnonzero(np.diff(np.concatenate([[0], hidden.astype(int), [0]])))
    return list(zip(edges[::2], edges[1::2]))


def test_the_box_hides_the_target_from_one_quadrotor_at_a_time(still_trial):
    vis = np.asarray(still_trial.visible)
    assert not np.any(~vis[:, 0] & ~vis[:, 1])  # never both hidden
    t = (np.arange(vis.shape[0]) + 1) * SC.dt
    centres = study.occlusion_centres(default_open_loop_params().phase0, 30.0, 0.0, 120.0)
    for i in range(2):
        iv = _intervals(~vis[:, i])
        assert len(iv) == 4, iv  # one occlusion a revolution (120 s, starting visible)
        for a, b in iv:
            dur = (b - a) * SC.dt
            assert 5.0 <= dur <= 10.0, dur  # the issue's 5-10 s
            mid = 0.5 * (t[a] + t[b - 1])
            assert np.min(np.abs(centres - mid)) < 0.5  # where the nominal geometry puts it
    # q is NaN exactly when hidden; R_q is the model at the measured range
    q = np.asarray(still_trial.q)
    assert np.array_equal(np.isnan(q[..., 0]), ~vis)
    r2 = np.sum(np.nan_to_num(q) ** 2, -1)
    expect = (0.05 + 0.01 * r2) ** 2
    np.testing.assert_allclose(np.asarray(still_trial.R_q)[..., 0, 0][vis], expect[vis], rtol=1e-12)


def test_stereo_noise_matches_its_model(still_trial):
    # error / sigma over ~1900 visible samples per axis: std 1 within 5 % (se of a std ~ 1/sqrt(2n) ~ 1.2 %)
    vis = np.asarray(still_trial.visible)
    rel = np.asarray(still_trial.x_quads[..., :2] - still_trial.x_target[:, None, :2])
    sig = 0.05 + 0.01 * np.sum(rel ** 2, -1)
    z = (np.asarray(still_trial.q) - rel)[vis] / sig[vis][:, None]
    assert abs(z.std() - 1.0) < 0.05 and abs(z.mean()) < 0.05


def test_walking_target_script_and_truth():
    ol = study.variant_params("walking", SC, PARAMS)
    tp = ol.target
    t_turn = float(tp.turn_times[0])
    v_before, _ = ols.target_script(jnp.asarray(t_turn - 1.5), tp)
    v_after, _ = ols.target_script(jnp.asarray(t_turn + 1.5), tp)
    v_second, _ = ols.target_script(jnp.asarray(float(tp.turn_times[1]) + 1.5), tp)
    np.testing.assert_allclose(v_before, [0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(v_after, [0.0, 0.5], atol=1e-12)  # turned left by 90 deg
    np.testing.assert_allclose(v_second, [0.5, 0.0], atol=1e-12)  # and back right
    # the acceleration is the derivative of the velocity (central difference)
    h = 1e-5
    t = jnp.asarray(t_turn + 0.3)
    _, a = ols.target_script(t, tp)
    vp, _ = ols.target_script(t + h, tp)
    vm, _ = ols.target_script(t - h, tp)
    np.testing.assert_allclose(a, (vp - vm) / (2 * h), rtol=1e-6)
    tr = ols.simulate_open_loop(jax.random.PRNGKey(0), SC, PARAMS, ol)
    speed = np.linalg.norm(np.asarray(tr.x_target[:, 2:]), axis=-1)
    assert abs(np.median(speed) - 0.5) < 0.02
    # the quadrotors stay on their 2 m circle about the moving target
    rho = np.linalg.norm(np.asarray(tr.x_quads[..., :2] - tr.x_target[:, None, :2]), axis=-1)
    assert np.all(np.abs(rho - 2.0) < 0.5) and abs(np.median(rho) - 2.0) < 0.05


def test_relative_inputs_index_ordered_pairs():
    n = 3
    nbr = topology.neighbour_table(n)
    links, link_of = topology.link_table(n)
    d = jnp.asarray([10.0, 20.0, 30.0])  # links (0,1), (0,2), (1,2)
    delta = jnp.asarray([[1.0, 0.0], [0.0, 2.0], [3.0, 3.0]])
    u = 2.0 * delta
    inp = ce.relative_inputs(d, link_of, nbr, delta, u)
    np.testing.assert_array_equal(np.asarray(links), [[0, 1], [0, 2], [1, 2]])
    np.testing.assert_array_equal(inp.d, [[10, 20], [10, 30], [20, 30]])
    np.testing.assert_array_equal(inp.delta[1, 1], delta[1] - delta[2])
    np.testing.assert_array_equal(inp.u_prev[2, 0], u[2] - u[0])


def _network_inputs(n=3, seed=0):
    rng = np.random.default_rng(seed)
    states = dkf.DkfState(jnp.asarray(rng.normal(size=(n, 4))), jnp.broadcast_to(0.5 * jnp.eye(4), (n, 4, 4)))
    q = rng.normal(size=(n, 2))
    q[0] = np.nan  # agent 0 does not see the target
    R = jnp.broadcast_to(0.01 * jnp.eye(2), (n, 2, 2))
    u = jnp.asarray(rng.normal(size=(n, 2)))
    rel_x = jnp.asarray(rng.normal(size=(n, n - 1, 4)))
    rel_P = jnp.broadcast_to(0.1 * jnp.eye(4), (n, n - 1, 4, 4))
    return states, jnp.asarray(q), R, u, rel_x, rel_P


def test_network_without_messages_is_the_local_kf():
    states, q, R, u, rx, rP = _network_inputs()
    nbr = topology.neighbour_table(3)
    params = dkf.DkfParams(q=np.full(4, 1e-3), epsilon=np.asarray(0.5))
    none = jnp.zeros((3, 2), bool)
    a, ia, _ = ce.target_step(dkf.event_triggered_dkf(), states, q, R, u, rx, rP, nbr, none, params)
    b, ib, _ = ce.target_step(dkf.local_kf(), states, q, R, u, rx, rP, nbr, jnp.ones((3, 2), bool), params)
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-15)
    np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-15)
    assert list(np.asarray(ia.mode)) == [dkf.MODE_PREDICT_ONLY, dkf.MODE_DIRECT, dkf.MODE_DIRECT]
    # with messages, agent 0 falls back on its neighbours' indirect measurements
    ones = jnp.ones((3, 2), bool)
    _, ic, msg = ce.target_step(dkf.event_triggered_dkf(), states, q, R, u, rx, rP, nbr, ones, params)
    assert int(ic.mode[0]) == dkf.MODE_INDIRECT and int(ic.n_indirect[0]) == 2
    # the messages are the priors of eq:predictDKF and the raw measurements
    prior = dkf.predict(jax.tree_util.tree_map(lambda v: v[1], states), u[1], params, 0.1)
    np.testing.assert_allclose(msg.x_prior[1], prior.x, rtol=1e-14)
    # a lost packet (link 0 -> its first neighbour) leaves that neighbour out
    lossy = ones.at[0, 0].set(False)
    _, il, _ = ce.target_step(dkf.event_triggered_dkf(), states, q, R, u, rx, rP, nbr, lossy, params)
    assert int(il.n_indirect[0]) == 1


def _run(ol, n_trials, seed, sc=None, chunk=None):
    sc = sc or SC
    dp = study.dkf_params(PARAMS, sc.dt)
    return run_trials(lambda k, p, o, d: study.trial(k, p, o, d, sc), jax.random.PRNGKey(seed), n_trials,
                      PARAMS, ol, dp, chunk_size=chunk, progress=False)


def test_with_every_quadrotor_seeing_the_dkf_is_within_a_measured_factor_of_the_oracle():
    """No occluders, 8 trials x 60 s. Measured (seeds 0-2): event DKF / oracle 2.37-2.61,
    CI DKF / oracle 1.43-1.51, local KF / oracle 1.42-1.51 (two direct measurements vs one:
    sqrt(2) ~ 1.41 is the ideal). Asserted: the oracle is the lower bound, the CI variant
    within 1.8x, the literal DKF within 3.2x (its consensus on biased neighbour priors costs
    it, see the study's report)."""
    sc = Scenario(n_agents=2, n_steps=600, dt=0.1, burn_in_s=30.0, record_every=2)
    ol = study.variant_params("still", sc, PARAMS)._replace(occluders=visibility.no_occluders())
    s = dk_run._variant_summary(_run(ol, 8, 5, sc), 8, 2)
    assert s["occluded_share"] == 0.0 and s["indirect_share"] == 0.0
    c = s["rmse_visible"]["centralized_kf"]
    ratio = {m: s["rmse_visible"][m] / c for m in study.METHODS}
    assert all(r > 1.0 for m, r in ratio.items() if m != "centralized_kf"), ratio
    assert ratio["ci_dkf"] < 1.8 and ratio["local_kf"] < 1.8 and ratio["event_dkf"] < 3.2, ratio


def test_trial_numbers_do_not_depend_on_the_chunk_size():
    ol = study.variant_params("walking", SC, PARAMS)
    sc = Scenario(n_agents=2, n_steps=200, dt=0.1, burn_in_s=5.0, record_every=2)
    a = _run(ol, 3, 1, sc, chunk=3)
    b = _run(ol, 3, 1, sc, chunk=2)
    # as in test_montecarlo: the same draws; only XLA's vector width differs between chunk
    # shapes, so last-bit rounding (1e-12 relative in float64; err_t is stored as float32)
    for m in ("event_dkf", "centralized_kf"):
        np.testing.assert_allclose(a[m]["sse_occ"], b[m]["sse_occ"], rtol=1e-12)
        np.testing.assert_allclose(a[m]["err_t"], b[m]["err_t"], rtol=1e-6)


def test_small_study_summary_has_the_issue_keys(tmp_path):
    sc = Scenario(n_agents=2, n_steps=450, dt=0.1, burn_in_s=10.0, record_every=2)
    s = study.run(study.StudyConfig(trials=4, sensitivity_trials=2, progress=False), out_dir=str(tmp_path),
                  scenario=sc)
    out = study.main_summary(s)
    for k in ("rmse_visible", "rmse_occluded", "anees"):
        assert set(study.METHODS) <= set(out[k]) and set(study.METHODS) <= set(out["walking"][k])
        assert all(np.isfinite(v) for v in out[k].values())
    lo, hi = out["anees_bounds"]
    assert 0 < lo < 2 < hi and 0 < out["indirect_share"] < 1
    assert set(out["visible_diff_event_minus_always"]) >= {"mean", "ci"} and out["seconds"] > 0
    for f in s["figures"]:
        assert (tmp_path / f).stat().st_size > 0
    assert "fig7_still.png" in s["figures"] and "error_since_occlusion.png" in s["figures"]
    assert (tmp_path / "report.md").read_text().count("|") > 50
