"""The closed-loop benchmark baselines (:mod:`circumnav_jax.reference.numpy_batched_loop`) against the
per-trial NumPy oracle :func:`circumnav_jax.reference.numpy_loop.closed_loop_numpy`.

Scenario of ``test_formation_control.py::test_closed_loop_matches_the_numpy_oracle``: 3
quadrotors, a walking target, two circular occluders, 30 % packet loss, one failure at
1.5 s, 40 steps (4 s), float64, B = 4 trials drawn by ``vmap(draw_loop_noise)``.

Tolerances (elementwise, rtol = atol):
* batched NumPy vs per-trial NumPy, 1e-9: the same equations in a different arithmetic
  order (closed-form 4x4 / 3x3 / 2x2 inverses instead of LAPACK, the Joseph form through the
  structure of H, sums over neighbours vectorised), so the two differ by rounding only
  (measured ~4e-14 over 40 steps); 1e-9 is the JAX-vs-oracle tolerance of the closed loop.
* filterpy vs per-trial NumPy, 1e-8: filterpy's predict and Joseph update are not
  symmetrised and invert S with inv (the oracle symmetrises and solves), and the DKF's own
  stereo update is a Kalman-gain (covariance-form) update where the oracle inverts the
  information matrix; these rounding differences pass through the feedback loop (control,
  yaw, hence visibility) for 40 steps, so one decade of slack over 1e-9 is allowed
  (measured ~2e-14).

float64 comes from the session fixture in conftest.py.
"""

import jax
import numpy as np
import pytest

from circumnav_jax.sim import closed_loop as cl
from circumnav_jax.reference import numpy_batched_loop as nbl
from circumnav_jax.reference import numpy_loop as nrl
from circumnav_jax.sim.scenario import Scenario, default_params

KEYS = ("x_quads", "x_target", "u", "theta", "p_i0_hat")
DT = 0.1


def _oracle_scenario():
    sc = Scenario(n_agents=3, n_steps=40, dt=DT, burn_in_s=1.0)
    params = default_params()
    c = cl.default_closed_loop_params(3)
    c = c._replace(path=c.path._replace(waypoints=np.array([[0.0, 0.0], [-10.0, 2.0]]), speed=np.asarray(0.5)),
                   comm=c.comm._replace(loss=np.asarray(0.3)), fail_time=np.array([np.inf, 1.5, np.inf]),
                   occluders=c.occluders._replace(circles=np.array([[1.5, 0.0, 0.4], [-1.0, 1.5, 0.5]])))
    return sc, params, c


def _batched_noise(sc, params, n_trials, seed):
    keys = jax.random.split(jax.random.PRNGKey(seed), n_trials)
    noise = jax.jit(jax.vmap(lambda k: cl.draw_loop_noise(k, sc, params)))(keys)  # jit: half the eager time
    return jax.tree_util.tree_map(np.asarray, noise)


def _trial(noise, b):
    return jax.tree_util.tree_map(lambda a: a[b], noise)


@pytest.fixture(scope="module")
def case():
    sc, params, c = _oracle_scenario()
    noise = _batched_noise(sc, params, 4, 4)
    refs = [nrl.closed_loop_numpy(_trial(noise, b), sc, params, c) for b in range(4)]
    return sc, params, c, noise, refs


def test_batched_matches_the_per_trial_oracle(case):
    sc, params, c, noise, refs = case
    out = nbl.closed_loop_numpy_batched(noise, sc, params, c)
    for k in KEYS:
        assert out[k].shape == (4,) + refs[0][k].shape, k
    for b, ref in enumerate(refs):
        for k in KEYS:
            np.testing.assert_allclose(out[k][b], ref[k], rtol=1e-9, atol=1e-9, err_msg=f"{k}, trial {b}")
    # the branches are exercised: failure (frozen quadrotor), and trials that differ
    assert np.all(out["x_quads"][:, -1, 1, 2:] == 0.0)
    assert not np.allclose(out["x_quads"][0], out["x_quads"][1])


def test_filterpy_matches_the_per_trial_oracle(case):
    sc, params, c, noise, refs = case
    out = nbl.closed_loop_filterpy(_trial(noise, 0), sc, params, c)
    for k in KEYS:
        np.testing.assert_allclose(out[k], refs[0][k], rtol=1e-8, atol=1e-8, err_msg=k)


def test_six_agents_with_boxes_and_a_sparse_graph():
    """N = 6, 20 steps, B = 2: a box and a circle occluder, one missing link, 30 % loss, two
    failures and one absent agent (fail_time <= 0): batched (1e-9) and filterpy (1e-8)."""
    N = 6
    sc = Scenario(n_agents=N, n_steps=20, dt=DT, burn_in_s=1.0)
    params = default_params()
    c = cl.default_closed_loop_params(N)
    adj = 1.0 - np.eye(N)
    adj[0, 3] = adj[3, 0] = 0.0
    c = c._replace(path=c.path._replace(waypoints=np.array([[0.0, 0.0], [-10.0, 2.0]]), speed=np.asarray(0.5)),
                   comm=c.comm._replace(adjacency=adj, loss=np.asarray(0.3)),
                   fail_time=np.array([np.inf, 1.0, np.inf, 1.5, np.inf, -1.0]),
                   occluders=c.occluders._replace(circles=np.array([[1.5, 0.0, 0.4]]),
                                                  boxes=np.array([[-1.0, 1.5, 0.6, 0.3, 0.4],
                                                                  [0.5, -2.0, 0.5, 0.2, -0.3]])))
    noise = _batched_noise(sc, params, 2, 5)
    out = nbl.closed_loop_numpy_batched(noise, sc, params, c)
    for b in range(2):
        ref = nrl.closed_loop_numpy(_trial(noise, b), sc, params, c)
        for k in KEYS:
            np.testing.assert_allclose(out[k][b], ref[k], rtol=1e-9, atol=1e-9, err_msg=f"{k}, trial {b}")
        if b == 0:
            fpy = nbl.closed_loop_filterpy(_trial(noise, b), sc, params, c)
            for k in KEYS:
                np.testing.assert_allclose(fpy[k], ref[k], rtol=1e-8, atol=1e-8, err_msg=f"filterpy {k}")


def test_small_inverses_match_linalg():
    rng = np.random.default_rng(0)
    for n, inv in ((2, nbl.inv2), (3, nbl.inv3), (4, nbl.inv4)):
        X = rng.normal(size=(5, 7, n, n + 2))
        P = X @ np.swapaxes(X, -1, -2) + 0.1 * np.eye(n)
        np.testing.assert_allclose(inv(P), np.linalg.inv(P), rtol=1e-10, atol=1e-12, err_msg=str(n))


def test_in_place_algorithm_1_matches_the_oracle():
    """The batched loop's in-place Algorithm 1 against numpy_reference.uwb_filter_period_numpy
    over 30 periods with outliers, whole-NaN periods, isolated NaN samples and resets."""
    from circumnav_jax.reference import numpy_filters as nr

    rng = np.random.default_rng(1)
    B, L, R, sig, beta, reset_after = 8, 6, 20, 0.1, 0.6, 5
    d_ref = np.full((B, L), np.nan)
    n_ref = np.zeros((B, L), np.int32)
    d_new, n_new = d_ref.copy(), n_ref.copy()
    for t in range(30):
        raw = 3.0 + 0.05 * t + sig * rng.normal(size=(B, L, R))
        raw += np.where(rng.uniform(size=raw.shape) < 0.2, rng.uniform(0.5, 3.0, raw.shape), 0.0)
        raw[rng.uniform(size=raw.shape) < 0.05] = np.nan
        raw[:, 0] = np.nan if t < 3 else raw[:, 0]  # link 0 silent at the start
        d_ref, n_ref, dk_ref, _ = nr.uwb_filter_period_numpy(d_ref, n_ref, raw, sig, beta, reset_after)
        dk = nbl._uwb_period_batched(d_new, n_new, raw, sig, beta, reset_after)
        np.testing.assert_array_equal(dk, dk_ref)
        np.testing.assert_array_equal(n_new, n_ref)
