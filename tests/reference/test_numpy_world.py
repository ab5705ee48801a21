"""The shared world of the NumPy closed-loop oracles (:mod:`circumnav_jax.reference.numpy_world`).

* Visibility against the simulator's :func:`circumnav_jax.sim.visibility.is_visible_xy` (JAX,
  written independently: field of view by a dot product instead of atan2) on 1000 random
  quadrotor / target pairs with circles and boxes, four segments along a box's axis: equal.
* The trials are independent: one world step on B = 3 trials equals three steps on B = 1
  (what :func:`closed_loop_numpy` calls, through :func:`numpy_world.trial`), exactly; the failed agent stops, its links read NaN.
* The module imports no JAX: ``test_oracle.py::test_numpy_reference_imports_no_jax``.

float64 comes from the session fixture in conftest.py.
"""

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.reference import numpy_world as nw
from circumnav_jax.sim import closed_loop as cl
from circumnav_jax.sim import visibility
from circumnav_jax.sim.scenario import Scenario, default_params


def test_visible_matches_the_simulator():
    circles = np.array([[1.5, 0.0, 0.4], [-1.0, 1.5, 0.5]])
    boxes = np.array([[-1.0, -2.0, 0.6, 0.3, 0.4], [-2.0, -2.0, 1.5, 1.0, 0.0], [3.0, 3.0, 0.0, 0.5, 0.0]])
    rng = np.random.default_rng(3)
    B, N = 250, 4
    p = rng.uniform(-10, 10, (B, N, 2))
    psi = np.arctan2(-p[..., 1], -p[..., 0]) + rng.uniform(-1.2, 1.2, (B, N))
    p0 = rng.uniform(-6, 6, (B, 2))
    p[0], psi[0], p0[0] = [[-5.0, -2.2], [-5.0, -0.7], [-5.0, -2.0], [-5.0, -3.0]], 0.0, [1.0, -2.2]
    p0b = np.broadcast_to(p0[:, None], p.shape)
    fov, mr = np.deg2rad(87.0), 8.0
    mine = nw.visible(p, psi, p0, circles, boxes, fov, mr)
    occ = visibility.Occluders(circles=jnp.asarray(circles), boxes=jnp.asarray(boxes))
    ref = np.asarray(visibility.is_visible_xy(jnp.asarray(p[..., 0]), jnp.asarray(p[..., 1]), jnp.asarray(psi),
                                              jnp.asarray(p0b[..., 0]), jnp.asarray(p0b[..., 1]), occ, fov, mr))
    free = nw.visible(p, psi, p0, np.zeros((0, 3)), np.zeros((0, 5)), fov, mr)
    assert 100 < ref.sum() < B * N - 100 and (free & ~ref).sum() > 30  # the occluders take part
    np.testing.assert_array_equal(mine, ref)


def test_trials_are_independent():
    N = 4
    sc = Scenario(n_agents=N, n_steps=5, dt=0.1, burn_in_s=0.0)
    params = default_params()
    c = cl.default_closed_loop_params(N)
    c = c._replace(path=c.path._replace(waypoints=np.array([[0.0, 0.0], [-10.0, 2.0]]), speed=np.asarray(0.5)),
                   fail_time=np.array([np.inf, 0.25, np.inf, -1.0]),
                   occluders=c.occluders._replace(circles=np.array([[1.5, 0.0, 0.4]]),
                                                  boxes=np.array([[-1.0, 1.5, 0.6, 0.3, 0.4]])))
    keys = jax.random.split(jax.random.PRNGKey(7), 3)
    noise = jax.vmap(lambda k: cl.draw_loop_noise(k, sc, params))(keys)
    nz = {k: np.asarray(v, float) for k, v in noise._asdict().items()}
    w = nw.make_world(sc, params, c)
    init = nw.initial_world(w, nz)
    rng = np.random.default_rng(0)
    xq, xt, psi = init.xq, init.xt, init.psi
    for k in range(sc.n_steps):
        u = rng.normal(size=(3, N, 2))
        ws = nw.world_step(w, xq, xt, u, psi, nz, k)
        for b in range(3):
            one = nw.trial(nw.world_step(w, xq[b:b + 1], xt[b:b + 1], u[b:b + 1], psi[b:b + 1],
                                         {f: v[b:b + 1] for f, v in nz.items()}, k))
            for f, a, ref in zip(one._fields, one, nw.trial(ws, b)):
                np.testing.assert_array_equal(a, ref, err_msg=f"{f}, step {k}")
        xq, xt = ws.xq, ws.xt
    # agent 1 failed at 0.25 s (stopped), agent 3 never came: their links read NaN, the rest do not
    assert list(ws.alive) == [True, False, True, False]
    assert np.all(ws.xq[:, 1, 2:] == 0.0) and np.all(ws.xq[:, 3, :2] == init.xq[:, 3, :2])
    assert np.all(np.isnan(ws.raw[:, ~ws.link_alive])) and np.all(np.isfinite(ws.raw[:, ws.link_alive]))
    assert ws.link_alive.sum() == 1 and not ws.vis[:, [1, 3]].any()

