"""Peer cross-check: the relative KF step against filterpy's KalmanFilter.

filterpy gets, at every step, the same F = A, B = [0; dt I], u = u_ij,k-1, Q = diag(q)
(eq:predictKFM), and H = [[delta', 0], [0, dt I]] built from the measured delta,
z = [y, xi], R = diag(Sigma*) (eq:relative_measurement_uav). filterpy's update is the
(unsymmetrised) Joseph form with K from inv(S); the library writes the same posterior as
scalar expressions and symmetrises. Steps without a finite d, d_prev or delta run
filterpy's predict only. Tolerance: elementwise |lib - filterpy| <= 1e-13 + 1e-10
|filterpy| for x and P after every step (float64).
"""

import jax
import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from circumnav_jax.estimation import filter_registry as rf
from circumnav_jax.estimation import relative_kf
from circumnav_jax.sim import scenario, two_quadrotor as simulation

RTOL, ATOL = 1e-10, 1e-13
N_STEPS = 250


@pytest.fixture(scope="module")
def pair():
    sc = scenario.Scenario(n_steps=N_STEPS, burn_in_s=0.0)
    prm = scenario.default_params()
    traj = jax.jit(lambda k: simulation.simulate_circle_pair(k, sc, prm))(jax.random.PRNGKey(7))
    inp = jax.tree_util.tree_map(np.asarray, traj.inputs)
    d, delta, u = inp.d.copy(), inp.delta.copy(), inp.u_prev.copy()
    d[[60, 61, 180]] = np.nan  # lost ranges: predict only at 60, 61, 62, 180, 181
    delta[120, 1] = np.nan  # lost VIO displacement: predict only at 120
    return sc, prm, relative_kf.RelInputs(d, delta, u)


def _filterpy_run(prm, inp, dt, modified=False):
    f = prm.filt
    kf = KalmanFilter(dim_x=4, dim_z=3, dim_u=2)
    kf.x = np.zeros((4, 1))
    kf.P = float(f.p0) * np.eye(4)
    F = np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    Bm = np.vstack([np.zeros((2, 2)), dt * np.eye(2)])
    Q = np.diag(f.q)
    xs, Ps, updated = [], [], []
    d_prev = np.nan
    for k in range(len(inp.d)):
        d, delta, u = inp.d[k], inp.delta[k], inp.u_prev[k]
        kf.predict(u=u.reshape(2, 1), B=Bm, F=F, Q=Q)
        ok = np.isfinite(d) and np.isfinite(d_prev) and np.all(np.isfinite(delta))
        if ok:
            y = 0.5 * (d ** 2 - d_prev ** 2 - delta @ delta)
            z = np.concatenate([[y], delta + dt * dt * u]).reshape(3, 1)
            H = np.array([[delta[0], delta[1], 0, 0], [0, 0, dt, 0], [0, 0, 0, dt]])
            R = np.diag(f.sigma_star).copy()
            if modified:  # eq:relative_measurement_covariance with the filterpy prior
                pbar = kf.x[:2, 0]
                R[0, 0] += np.tanh(f.a * (k + 1)) * pbar @ np.diag(f.sigma_delta) @ pbar
            kf.update(z, R=R, H=H)
        xs.append(kf.x[:, 0].copy())
        Ps.append(kf.P.copy())
        updated.append(ok)
        d_prev = d
    return np.array(xs), np.array(Ps), np.array(updated)


@pytest.mark.parametrize("name", ["kf", "modified_kf"])
def test_kf_step_matches_filterpy(name, pair):
    sc, prm, inp = pair
    filt = rf.make_filter(name, sc.dt)
    _, (st, info) = jax.jit(lambda p, i: rf.run_filter(filt, p, i))(prm.filt, inp)
    x_ref, P_ref, upd_ref = _filterpy_run(prm, inp, sc.dt, modified=(name == "modified_kf"))
    np.testing.assert_array_equal(np.asarray(info.updated), upd_ref)
    assert upd_ref.sum() == N_STEPS - 1 - 6
    x, P = np.asarray(st.x), np.asarray(st.P)
    for k in range(N_STEPS):  # step by step, so a failure names the first bad step
        np.testing.assert_allclose(x[k], x_ref[k], rtol=RTOL, atol=ATOL, err_msg=f"x, step {k}")
        np.testing.assert_allclose(P[k], P_ref[k], rtol=RTOL, atol=ATOL, err_msg=f"P, step {k}")
