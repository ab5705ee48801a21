"""Formation and yaw control (eq:oscillator ... eq:yawcontrol) and the closed loop."""

import inspect

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from circumnav_jax.control import formation, oscillator, yaw
from circumnav_jax.control.params import default_control_params
from circumnav_jax.numerics.angles import wrap_angle
from circumnav_jax.sim import closed_loop as cl
from circumnav_jax.sim.scenario import Scenario, default_params

CP = default_control_params()
DT = 0.1


def _oscillators(theta0, steps, n_live_of=None, alive=None):
    """All-to-all oscillators with exact phases; n_live_of(k) gives the live count at step k."""
    N = len(theta0)
    nbr = np.array([[j for j in range(N) if j != i] for i in range(N)])
    alive = np.ones(N, bool) if alive is None else np.asarray(alive)

    def step(th, _):
        n_live = int(alive.sum())
        new = jax.vmap(lambda ti, tj, aj: oscillator.oscillator_step(ti, tj, aj, n_live, CP, DT))(th, th[nbr], alive[nbr])
        return new, None

    return np.asarray(jax.lax.scan(step, jnp.asarray(theta0), None, length=steps)[0])


def _gap_error_deg(theta):
    a = np.sort(np.mod(theta, 2 * np.pi))
    gaps = np.diff(np.concatenate([a, [a[0] + 2 * np.pi]]))
    return np.degrees(np.max(np.abs(gaps - 2 * np.pi / len(theta))))


def test_gain_vector_follows_the_live_count():
    np.testing.assert_array_equal(oscillator.oscillator_gains(2, 4, 1.0), [1, 0, 0, 0])
    np.testing.assert_array_equal(oscillator.oscillator_gains(3, 4, 1.0), [1, 0, 0, 0])
    np.testing.assert_array_equal(oscillator.oscillator_gains(4, 4, 1.0), [1, 1, 0, 0])
    np.testing.assert_array_equal(oscillator.oscillator_gains(5, 5, 2.0), [2, 2, 0, 0, 0])


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_splay_convergence_from_random_phases(n):
    rng = np.random.default_rng(n)
    for _ in range(3):
        th = _oscillators(rng.uniform(-np.pi, np.pi, n), 600)  # 60 s
        assert _gap_error_deg(th) < 0.5


def test_three_to_two_after_a_failure_ends_antipodal():
    th3 = _oscillators(np.array([0.1, 0.5, 2.0]), 600)
    assert _gap_error_deg(th3) < 0.5
    # agent 2 fails: the others re-derive N = 2 and G = (g, 0)
    th2 = _oscillators(th3, 600, alive=[True, True, False])[:2]
    assert abs(np.degrees(abs(wrap_angle(th2[0] - th2[1]))) - 180.0) < 0.5
    # pitfall 1: a stale gain vector with a positive second harmonic (G = (g, g), computed
    # for a larger N) stalls the pair: sin(phi) (1 + cos(phi)) has a double root at pi, so it
    # creeps (measured: still ~10 deg off after 60 s) where the re-derived gains are exact
    nbr = np.array([[1], [0]])

    def stale(th, _):
        return jax.vmap(lambda ti, tj: oscillator.oscillator_step(ti, tj, jnp.ones(1, bool), 4, CP, DT))(th, th[nbr]), None

    th_bad = np.asarray(jax.lax.scan(stale, jnp.asarray(th3[:2]), None, length=600)[0])
    assert abs(np.degrees(abs(wrap_angle(th_bad[0] - th_bad[1]))) - 180.0) > 5.0


@settings(max_examples=50, deadline=None)
@given(st.floats(0.01, 10.0), st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=2))
def test_saturation_bounds_the_norm(U, u):
    s = np.asarray(formation.saturate(U, jnp.asarray(u)))
    assert np.linalg.norm(s) <= U * (1 + 1e-12)
    if np.linalg.norm(u) <= U:
        np.testing.assert_allclose(s, u, rtol=1e-12, atol=1e-150)  # ||u|| < 1e-154: ||u||^2 underflows to 0, s = 0
    assert np.all(np.isfinite(np.asarray(jax.grad(lambda v: jnp.sum(formation.saturate(1.0, v)))(jnp.zeros(2)))))


def test_desired_velocity_moves_the_desired_position_one_step():
    # pitfall 7: v*_i0 = (R_dtheta - I) p*_i0 / dt, so p*(theta + dtheta) = p*(theta) + dt v*(theta)
    theta = 0.7
    p, v = formation.desired_states(jnp.asarray(theta), CP, DT)
    p_next, _ = formation.desired_states(jnp.asarray(theta + 2 * np.pi * DT / float(CP.period)), CP, DT)
    np.testing.assert_allclose(p + DT * v, p_next, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(p), float(CP.rho), rtol=1e-12)


def test_yaw_error_is_wrapped_across_pi():
    # target straight behind the yaw: psihat = pi - 0.1 seen from psi = -pi + 0.1 is 0.2 rad away, not 2 pi - 0.2
    psihat = np.pi - 0.1
    p_i0 = -jnp.array([np.cos(psihat), np.sin(psihat)])  # the target lies along psihat from the quad
    u, ph = yaw.yaw_control(jnp.asarray(-np.pi + 0.1), p_i0, CP)
    np.testing.assert_allclose(ph, psihat, rtol=1e-12)
    np.testing.assert_allclose(u, -float(CP.k_psi) * 0.2, rtol=1e-9)


def test_controller_signatures_take_no_truth():
    allowed = {"state", "prior", "meas", "inbox", "index", "nbr_row", "rel_filter", "dkf_filter", "filt_params",
               "dkfp", "cp", "timeout_steps", "dt", "sharpness",
               "running"}  # the simulator's failure flag: only a stopped agent's own filters are kept
    assert set(inspect.signature(cl.agent_update).parameters) <= allowed
    assert set(cl.OwnMeasurements._fields) == {"d", "delta", "psi", "q", "R_q"}
    assert set(cl.Message._fields) == {"theta", "u_prev", "delta", "prior", "q", "R_q", "phase_table", "phase_age"}


@pytest.fixture(scope="module")
def loop_runs():
    """N = 3 walking target (45 s): default, a failure at 20 s, total loss on link 0 <-> 1."""
    sc = Scenario(n_agents=3, n_steps=450, dt=DT, burn_in_s=10.0)
    params = default_params()
    base = cl.default_closed_loop_params(3)
    base = base._replace(path=base.path._replace(waypoints=np.array([[5.0, 0.0], [-10.0, 0.0]]), speed=np.asarray(0.5)))
    adj = np.ones((3, 3)) - np.eye(3)
    loss = np.zeros((3, 3))
    loss[0, 1] = loss[1, 0] = 1.0
    variants = {
        "default": base,
        "failure": base._replace(fail_time=np.array([np.inf, 20.0, np.inf])),
        "lossy": base._replace(comm=base.comm._replace(adjacency=adj, loss=loss)),
    }
    f = jax.jit(lambda k, c: cl.simulate_closed_loop(k, sc, params, c))
    return {k: f(jax.random.PRNGKey(1), v) for k, v in variants.items()}, base


def _rel(rec):
    x = np.asarray(rec.x_quads)[..., :2] - np.asarray(rec.x_target)[:, None, :2]
    return x


def test_closed_loop_forms_and_saturation_holds_every_step(loop_runs):
    runs, base = loop_runs
    rec = runs["default"]
    rel = _rel(rec)
    r = np.linalg.norm(rel, axis=-1)
    assert np.sqrt(np.mean((r[200:] - 3.0) ** 2)) < 0.35
    assert _gap_error_deg(np.arctan2(rel[-1, :, 1], rel[-1, :, 0])) < 20.0
    # saturation: ||u - feed-forward|| <= U1 + U2 at every step; u1, u2 as computed
    u = np.asarray(rec.u)
    ff_norm = float(CP.rho) * (2 * np.sin(np.pi * DT / 30.0)) ** 2 / DT ** 2
    assert np.all(np.linalg.norm(u, axis=-1) <= float(CP.u1_max) + float(CP.u2_max) + ff_norm + 1e-9)
    assert np.all(np.isfinite(u))


def test_failure_three_to_two_ends_antipodal(loop_runs):
    runs, _ = loop_runs
    rec = runs["failure"]
    alive = np.asarray(rec.alive)
    assert alive[-1].tolist() == [True, False, True]
    n_live = np.asarray(rec.n_live)
    assert n_live[-1, 0] == 2 and n_live[-1, 2] == 2  # detected by the timeout, N re-derived
    rel = _rel(rec)[-1]
    gap = np.degrees(abs(wrap_angle(np.arctan2(rel[0, 1], rel[0, 0]) - np.arctan2(rel[2, 1], rel[2, 0]))))
    assert abs(gap - 180.0) < 20.0, gap


def test_total_loss_on_one_link_degrades_but_does_not_break(loop_runs):
    runs, _ = loop_runs
    rec = runs["lossy"]
    n_live = np.asarray(rec.n_live)
    # 0 and 1 cannot hear each other, but learn each other's phase through 2 (relayed)
    assert np.all(n_live[-1] == 3)
    rel = _rel(rec)
    r = np.linalg.norm(rel, axis=-1)
    assert np.all(np.isfinite(np.asarray(rec.p_i0_hat)))
    assert np.sqrt(np.mean((r[200:] - 3.0) ** 2)) < 0.5
    d = np.linalg.norm(np.asarray(rec.x_quads)[:, :, None, :2] - np.asarray(rec.x_quads)[:, None, :, :2], axis=-1)
    assert np.min(d[:, [0, 0, 1], [1, 2, 2]]) > 0.5


def test_closed_loop_matches_the_numpy_oracle():
    """JAX loop vs circumnav_jax.reference.numpy_loop on the same random numbers: 3
    quadrotors, a walking target, an occluder, 30 % packet loss, one failure at 1.5 s;
    40 steps (4 s), float64, 1e-9."""
    from circumnav_jax.reference import numpy_loop as nrl

    sc = Scenario(n_agents=3, n_steps=40, dt=DT, burn_in_s=1.0)
    params = default_params()
    c = cl.default_closed_loop_params(3)
    c = c._replace(path=c.path._replace(waypoints=np.array([[0.0, 0.0], [-10.0, 2.0]]), speed=np.asarray(0.5)),
                   comm=c.comm._replace(loss=np.asarray(0.3)), fail_time=np.array([np.inf, 1.5, np.inf]),
                   occluders=c.occluders._replace(circles=np.array([[1.5, 0.0, 0.4], [-1.0, 1.5, 0.5]])))
    noise = cl.draw_loop_noise(jax.random.PRNGKey(4), sc, params)
    rec = jax.jit(lambda nz: cl.run_closed_loop(nz, sc, params, c))(noise)
    ref = nrl.closed_loop_numpy(jax.tree_util.tree_map(np.asarray, noise), sc, params, c)
    assert np.any(~np.asarray(rec.visible)) and not np.all(np.asarray(rec.alive))  # the branches are exercised
    for k in ("x_quads", "x_target", "u", "theta", "p_i0_hat"):
        np.testing.assert_allclose(np.asarray(getattr(rec, k)), ref[k], rtol=1e-9, atol=1e-9, err_msg=k)
