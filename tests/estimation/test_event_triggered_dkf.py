"""Event-triggered DKF (paper Sec. IV-B) and its local / always-fuse / CI baselines, one agent.

The network step, the centralized bound and the occlusion study: tests/test_dkf_occlusion.py;
the numpy oracle: tests/test_oracle.py.
"""

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.estimation import event_triggered_dkf as dkf

DT = 0.1
PARAMS = dkf.DkfParams(q=np.full(4, 1e-3), epsilon=np.asarray(0.3))


def _state(x=(1.0, 2.0, 0.1, -0.1), p=0.5):
    return dkf.DkfState(jnp.asarray(x), p * jnp.eye(4))


def _inputs(q=(1.1, 1.9), r=0.01):
    return dkf.DkfInputs(q=jnp.asarray(q, dtype=jnp.float64), R_q=r * jnp.eye(2), u_prev=jnp.asarray([0.2, 0.0]))


def _neighbours(n=2, mask=(True, True), q=None, seed=0):
    rng = np.random.default_rng(seed)
    qq = rng.normal(size=(n, 2)) if q is None else np.asarray(q, float)
    return dkf.DkfNeighbours(
        mask=jnp.asarray(mask), q=jnp.asarray(qq), R_q=jnp.broadcast_to(0.02 * jnp.eye(2), (n, 2, 2)),
        x_prior=jnp.asarray(rng.normal(size=(n, 4))), P_prior=jnp.broadcast_to(0.3 * jnp.eye(4), (n, 4, 4)),
        x_rel=jnp.asarray(rng.normal(size=(n, 4))), P_rel=jnp.broadcast_to(0.1 * jnp.eye(4), (n, 4, 4)))


def test_no_neighbours_reduces_exactly_to_local_kf():
    nb = _neighbours(mask=(False, False))
    for q in ((1.1, 1.9), (np.nan, np.nan)):
        a, ia = dkf.event_triggered_dkf(DT).step(_state(), _inputs(q), nb, PARAMS)
        b, ib = dkf.local_kf(DT).step(_state(), _inputs(q), _neighbours(), PARAMS)  # local ignores them
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-15)
        np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-15)
        assert int(ia.mode) == int(ib.mode)


def test_local_kf_equals_the_textbook_kf_update():
    f = dkf.local_kf(DT)
    prior = f.predict(_state(), _inputs().u_prev, PARAMS)
    post, info = f.update(prior, _inputs(), _neighbours(mask=(False, False)), PARAMS)
    C = np.hstack([np.eye(2), np.zeros((2, 2))])
    Pm, xb = np.asarray(prior.P), np.asarray(prior.x)
    S = C @ Pm @ C.T + 0.01 * np.eye(2)
    K = Pm @ C.T @ np.linalg.inv(S)
    x = xb + K @ (np.array([1.1, 1.9]) - C @ xb)
    P = (np.eye(4) - K @ C) @ Pm
    np.testing.assert_allclose(post.x, x, rtol=1e-10)
    np.testing.assert_allclose(post.P, P, rtol=1e-10, atol=1e-14)
    assert int(info.mode) == dkf.MODE_DIRECT
    # prediction eq:predictDKF: p + dt v, v + dt u
    np.testing.assert_allclose(prior.x, [1.01, 1.99, 0.12, -0.1], rtol=1e-12)


def test_nobody_sees_and_no_messages_predicts_only():
    f = dkf.event_triggered_dkf(DT)
    prior = f.predict(_state(), _inputs().u_prev, PARAMS)
    post, info = f.update(prior, _inputs((np.nan, np.nan)), _neighbours(mask=(False, False)), PARAMS)
    assert int(info.mode) == dkf.MODE_PREDICT_ONLY and float(info.nis) == 0.0
    np.testing.assert_array_equal(post.x, prior.x)
    np.testing.assert_array_equal(post.P, prior.P)
    # neighbours present but none sees the target: consensus only, still finite
    post, info = f.update(prior, _inputs((np.nan, np.nan)), _neighbours(q=np.full((2, 2), np.nan)), PARAMS)
    assert int(info.mode) == dkf.MODE_CONSENSUS_ONLY and np.all(np.isfinite(post.x))


def test_indirect_measurement_is_used_only_when_occluded():
    truth = np.array([1.0, 2.0])
    # neighbour j sees q_j0 = p_j - p_0 and i knows p_ij exactly: z^j = q_j0 + p_ij = p_i - p_0
    p_ij = np.array([0.5, -1.5])
    nb = _neighbours(n=1, mask=(True,), q=[truth - p_ij])
    nb = nb._replace(x_rel=jnp.asarray([[*p_ij, 0.0, 0.0]]), P_rel=1e-6 * jnp.eye(4)[None],
                     x_prior=jnp.asarray([[*(truth - p_ij), 0.0, 0.0]]))
    state = _state(x=(0.0, 0.0, 0.0, 0.0), p=4.0)
    f = dkf.event_triggered_dkf(DT)
    post, info = f.step(state, _inputs((np.nan, np.nan))._replace(u_prev=jnp.zeros(2)), nb, PARAMS)
    assert int(info.mode) == dkf.MODE_INDIRECT and int(info.n_indirect) == 1
    assert np.linalg.norm(np.asarray(post.x[:2]) - truth) < 0.1 * np.linalg.norm(truth)
    # visible to i: the direct measurement wins and the neighbour's measurement is not used
    post_d, info_d = f.step(state, _inputs(tuple(truth)), nb, PARAMS)
    assert int(info_d.mode) == dkf.MODE_DIRECT and int(info_d.n_indirect) == 0
    # always-fuse uses both
    _, info_a = dkf.always_fuse_dkf(DT).step(state, _inputs(tuple(truth)), nb, PARAMS)
    assert int(info_a.mode) == dkf.MODE_DIRECT and int(info_a.n_indirect) == 1


def test_missing_or_nonfinite_neighbour_message_is_ignored():
    f = dkf.event_triggered_dkf(DT)
    nb = _neighbours()
    bad = nb._replace(x_prior=nb.x_prior.at[1].set(np.nan))
    only_first = nb._replace(mask=jnp.asarray([True, False]))
    a, _ = f.step(_state(), _inputs((np.nan, np.nan)), bad, PARAMS)
    b, _ = f.step(_state(), _inputs((np.nan, np.nan)), only_first, PARAMS)
    np.testing.assert_allclose(a.x, b.x, atol=1e-14)
    assert np.all(np.isfinite(np.asarray(a.P)))


def test_jit_and_vmap_over_agents():
    f = dkf.event_triggered_dkf(DT)
    states = dkf.DkfState(jnp.zeros((3, 4)), jnp.broadcast_to(jnp.eye(4), (3, 4, 4)))
    inputs = dkf.DkfInputs(q=jnp.asarray([[1.0, 1.0], [np.nan, np.nan], [0.5, 0.2]]),
                           R_q=jnp.broadcast_to(0.01 * jnp.eye(2), (3, 2, 2)), u_prev=jnp.zeros((3, 2)))
    nbs = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (3,) + a.shape), _neighbours())
    post, info = jax.jit(jax.vmap(f.step, in_axes=(0, 0, 0, None)))(states, inputs, nbs, PARAMS)
    assert post.x.shape == (3, 4) and list(np.asarray(info.mode)) == [0, 1, 0]


def test_covariance_intersection_variant():
    f = dkf.ci_dkf(DT)
    # with no neighbours it is the local KF
    a, _ = f.step(_state(), _inputs(), _neighbours(mask=(False, False)), PARAMS)
    b, _ = dkf.local_kf(DT).step(_state(), _inputs(), _neighbours(), PARAMS)
    np.testing.assert_allclose(a.x, b.x, atol=1e-12)
    np.testing.assert_allclose(a.P, b.P, atol=1e-12)
    # fusing with neighbours never claims more information than the sum of the parts and is PD
    post, _ = f.step(_state(), _inputs(), _neighbours(), PARAMS)
    ev = np.linalg.eigvalsh(np.asarray(post.P))
    assert np.all(ev > 0)
    lit, _ = dkf.event_triggered_dkf(DT).step(_state(), _inputs(), _neighbours(), PARAMS)
    assert np.trace(np.asarray(post.P)) >= np.trace(np.asarray(lit.P))  # CI is the more cautious


def test_centralized_kf_fuses_every_visible_measurement():
    from circumnav_jax.estimation import centralized_kf as ckf

    s = ckf.init(jnp.zeros(4), 10.0 * jnp.eye(4))
    p_true = jnp.asarray([[2.0, 0.0], [-2.0, 0.0]])
    p0 = np.array([0.3, -0.2])
    q = p_true - p0
    R = jnp.broadcast_to(1e-4 * jnp.eye(2), (2, 2, 2))
    s1, info = ckf.step(s, q, R, p_true, np.full(4, 1e-3), DT)
    assert int(info.n_used) == 2 and np.allclose(s1.x[:2], p0, atol=1e-3)
    s2, info = ckf.step(s, q.at[0].set(jnp.nan), R, p_true, np.full(4, 1e-3), DT)
    assert int(info.n_used) == 1 and np.trace(np.asarray(s2.P)) > np.trace(np.asarray(s1.P))
    s3, info = ckf.step(s, jnp.full((2, 2), jnp.nan), R, p_true, np.full(4, 1e-3), DT)
    assert not bool(info.updated) and np.all(np.isfinite(np.asarray(s3.x)))
    np.testing.assert_allclose(ckf.relative_estimate(s1, jnp.asarray([2.0, 0.0, 0.0, 0.0]))[:2],
                               p_true[0] - p0, atol=1e-3)


def _random_case(rng, n=3):
    A = rng.normal(size=(4, 4))
    q_own = rng.normal(size=2) if rng.uniform() < 0.5 else np.full(2, np.nan)
    nb = dict(
        mask=rng.uniform(size=n) < 0.8,
        q=np.where(rng.uniform(size=(n, 1)) < 0.6, rng.normal(size=(n, 2)), np.nan),
        R_q=np.stack([0.01 * np.eye(2) + 0.005 * np.diag(rng.uniform(size=2)) for _ in range(n)]),
        x_prior=rng.normal(size=(n, 4)),
        P_prior=np.stack([(lambda B: B @ B.T + 0.1 * np.eye(4))(rng.normal(size=(4, 4)) * 0.3) for _ in range(n)]),
        x_rel=rng.normal(size=(n, 4)),
        P_rel=np.stack([(lambda B: B @ B.T + 0.05 * np.eye(4))(rng.normal(size=(4, 4)) * 0.2) for _ in range(n)]),
    )
    return dict(x=rng.normal(size=4), P=A @ A.T * 0.1 + 0.2 * np.eye(4), q_own=q_own,
                R_own=0.02 * np.eye(2), u_prev=rng.normal(size=2), nb=nb)


def test_matches_the_numpy_oracle_for_every_mode():
    """JAX vs circumnav_jax.reference.numpy_filters.dkf_step_numpy on 40 random cases per mode
    (random visibility, missing messages), f64, |diff| <= 1e-12 + 1e-9 |oracle|."""
    from circumnav_jax.reference import numpy_filters as nr

    rng = np.random.default_rng(7)
    filters = {"event": dkf.event_triggered_dkf(DT), "always": dkf.always_fuse_dkf(DT),
               "local": dkf.local_kf(DT), "ci": dkf.ci_dkf(DT)}
    steps = {m: jax.jit(f.step) for m, f in filters.items()}
    for _ in range(40):
        c = _random_case(rng)
        nbj = dkf.DkfNeighbours(**{k: jnp.asarray(v) for k, v in c["nb"].items()})
        inp = dkf.DkfInputs(jnp.asarray(c["q_own"]), jnp.asarray(c["R_own"]), jnp.asarray(c["u_prev"]))
        for mode, step in steps.items():
            post, info = step(dkf.DkfState(jnp.asarray(c["x"]), jnp.asarray(c["P"])), inp, nbj, PARAMS)
            x, P, code = nr.dkf_step_numpy(mode, c["x"], c["P"], c["q_own"], c["R_own"], c["u_prev"], c["nb"],
                                           PARAMS.q, float(PARAMS.epsilon), DT)
            np.testing.assert_allclose(post.x, x, rtol=1e-9, atol=1e-12, err_msg=mode)
            np.testing.assert_allclose(post.P, P, rtol=1e-9, atol=1e-12, err_msg=mode)
            assert int(info.mode) == code, mode
