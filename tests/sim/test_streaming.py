"""Random streams and the streaming closed loop: the same numbers however the trials are batched,
the in-loop draws equal the stacked ones, and metrics reduced inside the loop equal the same
metrics computed from full per-step records."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from circumnav_jax.sim import closed_loop as cl
from circumnav_jax.numerics import random_streams as rs
from circumnav_jax.numerics import vecmath
from circumnav_jax.experiment.montecarlo import trial_keys
from circumnav_jax.sim.scenario import Scenario, default_params
from circumnav_jax.studies import circumnavigation as cn
from circumnav_jax.studies.circumnavigation import per_trial as cn_trial


def test_threefry_matches_jax_primitive_bit_for_bit():
    from jax.extend.random import threefry2x32_p

    rng = np.random.default_rng(0)
    a = [jnp.asarray(rng.integers(0, 2 ** 32, size=257, dtype=np.uint64).astype(np.uint32)) for _ in range(4)]
    for x, y in zip(threefry2x32_p.bind(*a), rs.threefry2x32(*a)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_words_do_not_depend_on_the_batch_shape():
    keys = trial_keys(jax.random.PRNGKey(3), 0, 6)
    batched = rs.words(rs.key_words(keys), 7, 33)  # (33, 6)
    for t in range(6):
        np.testing.assert_array_equal(np.asarray(batched[:, t]), np.asarray(rs.words(rs.key_words(keys[t]), 7, 33)))
    # another step or stream gives other words
    assert not np.array_equal(np.asarray(rs.words(rs.key_words(keys[0]), 8, 33)), np.asarray(batched[:, 0]))
    assert not np.array_equal(np.asarray(rs.words(rs.key_words(keys[0]), 7, 33, stream=1)), np.asarray(batched[:, 0]))


def test_normals_and_events_have_the_stated_distribution():
    """2e5 draws: mean within 5 standard errors of 0 (5 / sqrt(2e5) = 0.011), variance of 1
    within 0.02 (its standard error is sqrt(2 / 2e5) = 0.003), and a Bernoulli(0.1) event
    rate within 5 standard errors (0.0034) with sizes uniform on [0.5, 2.5] (mean 1.5 +- 0.02)."""
    w = rs.words(rs.key_words(jax.random.PRNGKey(0)), 0, 200000)
    z = np.asarray(rs.normals(w, jnp.float64))
    assert abs(z.mean()) < 0.011 and abs(z.var() - 1.0) < 0.02
    assert np.all(np.isfinite(z)) and np.abs(z).max() < 6.8
    e = np.asarray(rs.bernoulli_uniform(w[:100000], 0.1, 0.5, 2.5, jnp.float64))
    hit = e > 0
    assert abs(hit.mean() - 0.1) < 0.0034
    assert e[hit].min() >= 0.5 and e[hit].max() <= 2.5 and abs(e[hit].mean() - 1.5) < 0.02


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_box_muller_polynomials_match_libm(dtype):
    """log and sin/cos(2 pi u) of the Box-Muller step are polynomials here (they vectorise);
    on every uniform they can produce (1e6 random words and the extremes) they equal numpy's
    libm results to a few ulp: |error| <= 4 eps (sin, cos: absolute, the reference's own
    argument 2 pi u is rounded; log: relative, plus 4 eps absolute near u = 1)."""
    w = np.random.default_rng(0).integers(0, 2 ** 32, 10 ** 6, dtype=np.uint64).astype(np.uint32)
    w = np.concatenate([w, np.array([0, 1, 2 ** 30, 2 ** 31, 3 * 2 ** 30, 2 ** 32 - 1], np.uint32)])
    u = rs.uniforms(jnp.asarray(w), dtype)
    eps = np.finfo(dtype).eps
    un = np.asarray(u, np.float64)
    sin, cos = (np.asarray(a, np.float64) for a in vecmath.sincos_2pi(u))
    assert np.max(np.abs(sin - np.sin(2 * np.pi * un))) <= 4 * eps
    assert np.max(np.abs(cos - np.cos(2 * np.pi * un))) <= 4 * eps
    ref = np.log(un)
    err = np.abs(np.asarray(vecmath.log(u), np.float64) - ref)
    assert np.all(err <= 4 * eps * np.abs(ref) + 4 * eps)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_sincos_matches_libm(dtype):
    """vecmath.sincos on angles up to 1e5 rad (phases predicted far ahead reach 2e4): |error|
    <= 4 eps + |x| eps / 4 against libm in float64 (float32: 4 eps + |x| eps, its reduction
    constants being float32-rounded), and its derivative is cos resp. -sin."""
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-7, 7, 10 ** 5), rng.uniform(-1e5, 1e5, 10 ** 5), [0.0, np.pi / 4, np.pi, -np.pi]])
    x = x.astype(dtype)
    eps = np.finfo(dtype).eps
    xs = np.asarray(x, np.float64)
    sin, cos = (np.asarray(a, np.float64) for a in vecmath.sincos(jnp.asarray(x)))
    bound = 4 * eps + np.abs(xs) * eps * (0.25 if dtype == np.float64 else 1.0)
    assert np.all(np.abs(sin - np.sin(xs)) <= bound) and np.all(np.abs(cos - np.cos(xs)) <= bound)
    ds = jax.vmap(jax.grad(lambda v: vecmath.sincos(v)[0]))(jnp.asarray(x[:1000]))
    np.testing.assert_allclose(np.asarray(ds, np.float64), np.cos(xs[:1000]), atol=8 * eps)


SC = Scenario(n_agents=3, n_steps=60, dt=0.1, burn_in_s=1.0, record_every=5)


def _case():
    params = default_params()
    c = cn.scenario_params(3, 1, params, np.float64, n_slots=3)
    c = c._replace(fail_time=np.array([np.inf, 3.0, np.inf]), comm=c.comm._replace(loss=np.asarray(0.2)))
    return params, c


def test_batched_loop_equals_single_trials_and_the_stacked_noise():
    params, c = _case()
    keys = trial_keys(jax.random.PRNGKey(1), 0, 3)
    batch = jax.jit(lambda k: cl.simulate_closed_loop(k, SC, params, c))(keys)
    for t in range(3):
        one = jax.jit(lambda k: cl.simulate_closed_loop(k, SC, params, c))(keys[t])
        given = jax.jit(lambda nz: cl.run_closed_loop(nz, SC, params, c))(cl.draw_loop_noise(keys[t], SC, params))
        for f in ("x_quads", "p_i0_hat", "u", "theta", "n_live"):
            np.testing.assert_allclose(np.asarray(getattr(batch, f))[t], np.asarray(getattr(one, f)), rtol=1e-12,
                                       atol=1e-12, err_msg=f)
            np.testing.assert_allclose(np.asarray(getattr(given, f)), np.asarray(getattr(one, f)), rtol=1e-12,
                                       atol=1e-12, err_msg=f)


def test_streaming_reduce_and_coarse_records_equal_the_full_records():
    params, c = _case()
    keys = trial_keys(jax.random.PRNGKey(2), 0, 4)

    def upd(acc, v, k):
        rel = v.x_quads[:, :2] - v.x_target[None, :2]
        return {"sq": acc["sq"] + jnp.sum(jnp.where(v.alive, jnp.sum(rel * rel, -1), 0.0)),
                "max_u": jnp.maximum(acc["max_u"], jnp.max(jnp.abs(v.u))), "last_k": k}

    acc0 = {"sq": 0.0, "max_u": 0.0, "last_k": 0}
    acc, rec = jax.jit(lambda k: cl.simulate_closed_loop(k, SC, params, c, reduce=(acc0, upd),
                                                         record=lambda v: v.theta, record_every=5))(keys)
    full = jax.jit(lambda k: cl.simulate_closed_loop(k, SC, params, c))(keys)
    rel = np.asarray(full.x_quads)[..., :2] - np.asarray(full.x_target)[:, :, None, :2]
    sq = np.sum(np.where(np.asarray(full.alive), np.sum(rel * rel, -1), 0.0), axis=(1, 2))
    np.testing.assert_allclose(np.asarray(acc["sq"]), sq, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(acc["max_u"]), np.abs(np.asarray(full.u)).max(axis=(1, 2, 3)), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(acc["last_k"]), SC.n_steps - 1)
    np.testing.assert_allclose(np.asarray(rec), np.asarray(full.theta)[:, 4::5], rtol=1e-12, atol=1e-12)


def _reference_metrics(rec, c, sc):
    """The circumnavigation metrics from full per-step records (the study's definitions)."""
    dt, T = sc.dt, sc.n_steps
    t = (np.arange(T) + 1) * dt
    live = np.asarray(rec.alive)
    xq, xt = np.asarray(rec.x_quads), np.asarray(rec.x_target)
    rel = xq[..., :2] - xt[:, None, :2]
    r_err = np.sqrt(np.sum(rel * rel, -1)) - float(c.control.rho)
    spacing = np.asarray(jax.vmap(cn_trial._spacing_error_deg)(jnp.asarray(rel), jnp.asarray(live)))
    fail = np.asarray(c.fail_time)
    t_fail = np.min(np.where(fail > 0, fail, np.inf))
    t0 = t_fail if np.isfinite(t_fail) else 0.0
    w = live & (t >= cn.STEADY_S)[:, None]
    hold = int(round(cn.HOLD_S / dt))
    ok = spacing < cn.REFORM_TOL_DEG
    reform = np.inf
    for j in range(T - hold + 1):
        if t[j] > t0 and ok[j:j + hold].all():
            reform = t[j] - t0
            break
    est = np.sum((np.asarray(rec.p_i0_hat) - rel) ** 2, -1)
    return {"radius_rms": np.sqrt(np.sum(r_err ** 2 * w) / max(w.sum(), 1)), "reform": reform,
            "target_mse": np.sum(est * w) / max(w.sum(), 1)}


def test_circumnavigation_streaming_metrics_equal_the_record_based_ones():
    """A short failure scenario (re-formation inside the horizon) with the study's definitions
    scaled down: steady after 2 s, hold 1 s (the module constants are patched for the test)."""
    params, c = _case()
    sc = Scenario(n_agents=3, n_steps=120, dt=0.1, burn_in_s=1.0, record_every=5)
    keys = trial_keys(jax.random.PRNGKey(5), 0, 3)
    mp = pytest.MonkeyPatch()
    for mod in (cn, cn_trial):  # the study's face and the module whose trial reads them
        mp.setattr(mod, "STEADY_S", 2.0)
        mp.setattr(mod, "HOLD_S", 1.0)
        mp.setattr(mod, "REFORM_TOL_DEG", 25.0)
    try:
        out = jax.jit(lambda k: cn.trial(k, params, c, sc, "ci_dkf"))(keys)
        full = jax.jit(lambda k: cl.simulate_closed_loop(k, sc, params, c))(keys)
        for t in range(3):
            ref = _reference_metrics(jax.tree_util.tree_map(lambda a: a[t], full), c, sc)
            for m, v in ref.items():
                np.testing.assert_allclose(float(np.asarray(out[m])[t]), v, rtol=1e-10, atol=1e-12, err_msg=m)
        assert np.isfinite(np.asarray(out["reform"])).any()  # the event-time branch is exercised
    finally:
        mp.undo()


@pytest.mark.parametrize("tau, gain", [(0.0, 1.0), (0.2, 0.8)])
def test_the_autopilot_response_is_a_first_order_lag_of_the_command(tau, gain):
    """With the disturbance off, each live quadrotor's velocity step is dt a_k, and the realised
    acceleration a_k = a_(k-1) + dt / (tau + dt) (gain u_(k-1) - a_(k-1)) of the command the
    agent computed the step before (rel. 1e-9 of the command's scale; float64 differencing of
    v); tau 0, gain 1 (the default) is the command itself."""
    params = default_params()
    params = params._replace(noise=params.noise._replace(accel_sigma=np.asarray(0.0)))
    c = cn.scenario_params(3, None, params, np.float64, n_slots=3)
    c = c._replace(response_tau=np.asarray(tau), response_gain=np.asarray(gain))
    rec = jax.jit(lambda k: cl.simulate_closed_loop(k, SC, params, c))(jax.random.PRNGKey(4))
    v = np.asarray(rec.x_quads)[..., 2:]  # (T, N, 2)
    u = np.asarray(rec.u)
    a = np.diff(v, axis=0) / SC.dt  # a[k - 1] = a_k, k = 1 .. T-1
    beta = SC.dt / (tau + SC.dt)
    want = a[:-1] + beta * (gain * u[1:-1] - a[:-1])  # a_(k+1) from a_k and u_k
    scale = np.abs(u).max()
    assert scale > 0.1  # the formation is manoeuvring: the check has something to check
    np.testing.assert_allclose(a[1:], want, atol=1e-9 * scale)
    if tau == 0.0:
        np.testing.assert_allclose(a, u[:-1], atol=1e-9 * scale)


def test_the_forward_stores_at_five_agents_change_no_value(monkeypatch):
    """The closed loop at N = 5, where the phases' sine and cosine and the relayed phase
    tables are stored once (control.oscillator.STORE_SINCOS_FROM, agent.phases._stored_tables),
    against the same loop with neither: the benchmark's three running sums agree to 1e-12
    relative (only FMA contraction at the kernel boundaries may move the last bits)."""
    from circumnav_jax.agent import phases
    from circumnav_jax.bench.closed_loop import _reduce, closed_loop_case
    from circumnav_jax.control import oscillator

    sc, params, clp = closed_loop_case(5, 20, np.float64)
    keys = trial_keys(jax.random.PRNGKey(2), 0, 4)
    red = (jnp.zeros(3), _reduce(clp.control.rho))

    def sums():
        return np.asarray(jax.jit(lambda k, p, c: cl.simulate_closed_loop(k, sc, p, c, reduce=red)[0])(
            keys, params, clp))

    shipped = sums()
    monkeypatch.setattr(oscillator, "STORE_SINCOS_FROM", 10 ** 6)
    monkeypatch.setattr(phases, "_stored_tables", lambda table, age, one: (table, age))
    plain = sums()
    assert np.all(np.isfinite(shipped)) and np.all(shipped[:, 2] > 0)
    np.testing.assert_allclose(shipped, plain, rtol=1e-12, atol=0)
