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
    """G_l = g for the harmonics l <= floor(N / 2), else 0: worked by hand for N = 2..5."""
    np.testing.assert_array_equal(oscillator.oscillator_gains(2, 4, 1.0), [1, 0, 0, 0])
    np.testing.assert_array_equal(oscillator.oscillator_gains(3, 4, 1.0), [1, 0, 0, 0])
    np.testing.assert_array_equal(oscillator.oscillator_gains(4, 4, 1.0), [1, 1, 0, 0])
    np.testing.assert_array_equal(oscillator.oscillator_gains(5, 5, 2.0), [2, 2, 0, 0, 0])


# The oscillators with exact phases converge to the splay state down to round-off: the
# largest gap error after 60 s is at most 1.0e-13 deg (measured, N = 2..6; 5e-14 at 30 s).
# Bound 1e-6 deg: far above round-off, far below any stall (the stale-gain pair below is
# still 6 deg off after 60 s).
SPLAY_TOL_DEG = 1e-6


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_splay_convergence_from_random_phases(n):
    """From 3 random phase sets, the largest gap error after 60 s is below SPLAY_TOL_DEG."""
    rng = np.random.default_rng(n)
    for _ in range(3):
        th = _oscillators(rng.uniform(-np.pi, np.pi, n), 600)  # 60 s
        assert _gap_error_deg(th) < SPLAY_TOL_DEG


def test_three_to_two_after_a_failure_ends_antipodal():
    """Three oscillators splay (gap error < SPLAY_TOL_DEG, measured 2.5e-14 deg); after a
    failure the two left end antipodal to within SPLAY_TOL_DEG (measured 0.0 deg), while a
    stale gain vector leaves them more than 5 deg off (measured 6.0 deg)."""
    th3 = _oscillators(np.array([0.1, 0.5, 2.0]), 600)
    assert _gap_error_deg(th3) < SPLAY_TOL_DEG
    # agent 2 fails: the others re-derive N = 2 and G = (g, 0)
    th2 = _oscillators(th3, 600, alive=[True, True, False])[:2]
    assert abs(np.degrees(abs(wrap_angle(th2[0] - th2[1]))) - 180.0) < SPLAY_TOL_DEG
    # pitfall 1: a stale gain vector with a positive second harmonic (G = (g, g), computed
    # for a larger N) stalls the pair: sin(phi) (1 + cos(phi)) has a double root at pi, so it
    # creeps (measured: still 6.0 deg off after 60 s) where the re-derived gains are exact
    nbr = np.array([[1], [0]])

    def stale(th, _):
        return jax.vmap(lambda ti, tj: oscillator.oscillator_step(ti, tj, jnp.ones(1, bool), 4, CP, DT))(th, th[nbr]), None

    th_bad = np.asarray(jax.lax.scan(stale, jnp.asarray(th3[:2]), None, length=600)[0])
    assert abs(np.degrees(abs(wrap_angle(th_bad[0] - th_bad[1]))) - 180.0) > 5.0


@settings(max_examples=50, deadline=None)
@given(st.floats(0.01, 10.0), st.lists(st.floats(-1e3, 1e3), min_size=2, max_size=2))
def test_saturation_bounds_the_norm(U, u):
    """s(U, u) has norm <= U, is u itself when ||u|| <= U, and has a finite gradient at 0."""
    s = np.asarray(formation.saturate(U, jnp.asarray(u)))
    assert np.linalg.norm(s) <= U * (1 + 1e-12)
    if np.linalg.norm(u) <= U:
        np.testing.assert_allclose(s, u, rtol=1e-12, atol=1e-150)  # ||u|| < 1e-154: ||u||^2 underflows to 0, s = 0
    assert np.all(np.isfinite(np.asarray(jax.grad(lambda v: jnp.sum(formation.saturate(1.0, v)))(jnp.zeros(2)))))


def test_desired_velocity_moves_the_desired_position_one_step():
    """p*(theta + dtheta) = p*(theta) + dt v*(theta) and ||p*|| = rho (1e-12)."""
    # pitfall 7: v*_i0 = (R_dtheta - I) p*_i0 / dt, so p*(theta + dtheta) = p*(theta) + dt v*(theta)
    theta = 0.7
    p, v = formation.desired_states(jnp.asarray(theta), CP, DT)
    p_next, _ = formation.desired_states(jnp.asarray(theta + 2 * np.pi * DT / float(CP.period)), CP, DT)
    np.testing.assert_allclose(p + DT * v, p_next, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(p), float(CP.rho), rtol=1e-12)


def test_yaw_error_is_wrapped_across_pi():
    """A target 0.2 rad away across +-pi gives the yaw command -k_psi 0.2, not -k_psi (2 pi - 0.2)."""
    # target straight behind the yaw: psihat = pi - 0.1 seen from psi = -pi + 0.1 is 0.2 rad away, not 2 pi - 0.2
    psihat = np.pi - 0.1
    p_i0 = -jnp.array([np.cos(psihat), np.sin(psihat)])  # the target lies along psihat from the quad
    u, ph = yaw.yaw_control(jnp.asarray(-np.pi + 0.1), p_i0, CP)
    np.testing.assert_allclose(ph, psihat, rtol=1e-12)
    np.testing.assert_allclose(u, -float(CP.k_psi) * 0.2, rtol=1e-9)


def test_controller_signatures_take_no_truth():
    """The agent's update and its measurements and messages have no truth-side fields."""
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


# Bounds of the closed-loop tests below, from the runs of `loop_runs` (deterministic: one key),
# each with a margin so that a regression that doubles the error fails:
# * radius error RMS after 20 s: measured 0.189 m (default) and 0.189 m (lossy) -> 0.25 m;
# * spacing: the largest |gap - 120 deg| per step, averaged over 20..45 s (the steady window;
#   single steps range from 1.8 to 16.5 deg there, so a single step is a poor statistic):
#   measured 7.0 deg (default), 6.6 deg (lossy) -> 10 deg;
# * after the failure, |angle(0, 2) - 180 deg| averaged over 35..45 s (15 s after the failure,
#   past the target's stop at 30 s): measured 3.3 deg -> 6 deg;
# * the lossy run's smallest separation: measured 4.22 m (ideal chord 5.20 m; two quadrotors
#   claiming one slot, the failure the phase relay prevents, give ~0 m) -> 3.5 m.
RADIUS_RMS_MAX = 0.25
SPACING_MEAN_MAX_DEG = 10.0
ANTIPODAL_MEAN_MAX_DEG = 6.0
STEADY = slice(200, None)  # after 20 s


def _spacing_error_deg(rec, steps):
    """Per step: the largest |gap - 360/N| between the quadrotors about the target (deg)."""
    rel = _rel(rec)
    return np.array([_gap_error_deg(np.arctan2(rel[k, :, 1], rel[k, :, 0])) for k in steps])


def test_closed_loop_forms_and_saturation_holds_every_step(loop_runs):
    """Default run: radius RMS after 20 s < RADIUS_RMS_MAX, mean spacing error over 20..45 s
    < SPACING_MEAN_MAX_DEG; at every step ||u|| <= U1 + U2 + ||feed-forward||, with the clip
    exercised (the unsaturated u1 exceeds U1 somewhere: measured 4.76 against U1 = 2)."""
    runs, base = loop_runs
    rec = runs["default"]
    rel = _rel(rec)
    r = np.linalg.norm(rel, axis=-1)
    radius_rms = np.sqrt(np.mean((r[STEADY] - 3.0) ** 2))
    assert radius_rms < RADIUS_RMS_MAX, radius_rms
    spacing = np.mean(_spacing_error_deg(rec, range(200, r.shape[0])))
    assert spacing < SPACING_MEAN_MAX_DEG, spacing
    # saturation: ||u - feed-forward|| <= U1 + U2 at every step; u1, u2 as computed
    assert np.max(np.linalg.norm(np.asarray(rec.u1), axis=-1)) > float(CP.u1_max)
    u = np.asarray(rec.u)
    ff_norm = float(CP.rho) * (2 * np.sin(np.pi * DT / 30.0)) ** 2 / DT ** 2
    assert np.all(np.linalg.norm(u, axis=-1) <= float(CP.u1_max) + float(CP.u2_max) + ff_norm + 1e-9)
    assert np.all(np.isfinite(u))


def test_failure_three_to_two_ends_antipodal(loop_runs):
    """Agent 1 fails at 20 s: the others detect it (believed N = 2) and end antipodal, their
    angular separation about the target off 180 deg by < ANTIPODAL_MEAN_MAX_DEG on average
    over 35..45 s; before the failure it is off by ~60 deg (three at 120 deg)."""
    runs, _ = loop_runs
    rec = runs["failure"]
    alive = np.asarray(rec.alive)
    assert alive[-1].tolist() == [True, False, True]
    n_live = np.asarray(rec.n_live)
    assert n_live[-1, 0] == 2 and n_live[-1, 2] == 2  # detected by the timeout, N re-derived
    rel = _rel(rec)
    ang = np.arctan2(rel[..., 1], rel[..., 0])
    off = np.abs(np.degrees(np.abs(wrap_angle(ang[:, 0] - ang[:, 2]))) - 180.0)
    assert np.mean(off[100:200]) > 45.0, np.mean(off[100:200])  # 10..20 s: three in formation (measured ~60)
    assert np.mean(off[350:]) < ANTIPODAL_MEAN_MAX_DEG, np.mean(off[350:])


def test_total_loss_on_one_link_degrades_but_does_not_break(loop_runs):
    """Total loss on link 0 <-> 1: every agent still counts N = 3 (phases relayed through 2),
    radius RMS after 20 s < RADIUS_RMS_MAX and mean spacing error over 20..45 s <
    SPACING_MEAN_MAX_DEG (as in the default run), separations above 3.5 m throughout."""
    runs, _ = loop_runs
    rec = runs["lossy"]
    n_live = np.asarray(rec.n_live)
    # 0 and 1 cannot hear each other, but learn each other's phase through 2 (relayed)
    assert np.all(n_live[-1] == 3)
    rel = _rel(rec)
    r = np.linalg.norm(rel, axis=-1)
    assert np.all(np.isfinite(np.asarray(rec.p_i0_hat)))
    radius_rms = np.sqrt(np.mean((r[STEADY] - 3.0) ** 2))
    assert radius_rms < RADIUS_RMS_MAX, radius_rms
    spacing = np.mean(_spacing_error_deg(rec, range(200, r.shape[0])))
    assert spacing < SPACING_MEAN_MAX_DEG, spacing
    d = np.linalg.norm(np.asarray(rec.x_quads)[:, :, None, :2] - np.asarray(rec.x_quads)[:, None, :, :2], axis=-1)
    sep = np.min(d[:, [0, 0, 1], [1, 2, 2]])
    assert sep > 3.5, sep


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
