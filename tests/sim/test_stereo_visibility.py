"""Stereo camera model (Sec. III-B) and target visibility geometry (first piece of issue 3)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from circumnav_jax.numerics.angles import wrap_angle
from circumnav_jax.estimation import stereo
from circumnav_jax.sim import visibility as vis


def test_projection_hand_computed_example():
    # fx = fy = 400, principal point (320, 240); camera at the body origin looking forward.
    K = np.array([[400.0, 0, 320], [0, 400.0, 240], [0, 0, 1]])
    cam = stereo.CameraParams(K, stereo.OPTICAL_TO_BODY, np.zeros(3))
    # principal point, depth 3 m, yaw 90 deg: target 3 m along +y (north) of the quadrotor
    q = stereo.pixel_to_relative_position(jnp.array(320.0), jnp.array(240.0), jnp.array(3.0), np.pi / 2, cam)
    np.testing.assert_allclose(q, [0.0, -3.0], atol=1e-12)  # q_i0 = p_i - p_0
    # U = 320 + 400 * 0.5: 0.5 m to the camera's right per metre of depth; yaw 0, depth 2:
    # body x = 2 (forward), body y = -1 (right) -> p_0 - p_i = (2, -1)
    q = stereo.pixel_to_relative_position(jnp.array(520.0), jnp.array(240.0), jnp.array(2.0), 0.0, cam)
    np.testing.assert_allclose(q, [-2.0, 1.0], atol=1e-12)


def test_projection_round_trip_with_mount_offset():
    cam = stereo.default_camera()
    rng = np.random.default_rng(0)
    for _ in range(20):
        psi = rng.uniform(-np.pi, np.pi)
        bearing = psi + rng.uniform(-0.6, 0.6)
        r = rng.uniform(1.0, 7.0)
        q = -r * np.array([np.cos(bearing), np.sin(bearing)])
        u, v, d = stereo.relative_position_to_pixel(jnp.asarray(q), -0.8, psi, cam)
        assert d > 0
        np.testing.assert_allclose(stereo.pixel_to_relative_position(u, v, d, psi, cam), q, atol=1e-10)


def test_field_of_view_and_range():
    p_i = jnp.zeros(2)
    fov = np.deg2rad(87.0)
    assert vis.is_visible(p_i, 0.0, jnp.array([3.0, 0.0]), vis.no_occluders(), fov, 8.0)
    assert not vis.is_visible(p_i, np.pi, jnp.array([3.0, 0.0]), vis.no_occluders(), fov, 8.0)  # behind
    assert not vis.is_visible(p_i, 0.0, jnp.array([1.0, 1.1]), vis.no_occluders(), fov, 8.0)  # 47.7 deg off axis
    assert vis.is_visible(p_i, 0.0, jnp.array([1.0, 0.9]), vis.no_occluders(), fov, 8.0)  # 42 deg
    assert not vis.is_visible(p_i, 0.0, jnp.array([8.5, 0.0]), vis.no_occluders(), fov, 8.0)  # beyond range
    # yaw wrap: psi = 179 deg sees a target at bearing -179 deg
    assert vis.is_visible(p_i, np.deg2rad(179.0), jnp.array([-3.0, -0.1]), vis.no_occluders(), fov, 8.0)


def test_occluders_block_the_line_of_sight():
    box = np.array([[2.0, 0.0, 0.25, 0.5, 0.0]])  # a box between (0, 0) and (4, 0)
    occ = vis.Occluders(circles=np.zeros((0, 3)), boxes=box)
    assert not vis.is_visible(jnp.zeros(2), 0.0, jnp.array([4.0, 0.0]), occ)
    assert vis.is_visible(jnp.zeros(2), 0.3, jnp.array([4.0, 1.2]), occ)  # passes above it
    assert vis.is_visible(jnp.zeros(2), 0.0, jnp.array([1.5, 0.0]), occ)  # target in front of it
    rotated = vis.Occluders(np.zeros((0, 3)), np.array([[2.0, 1.0, 1.5, 0.1, np.pi / 2]]))  # vertical wall x=2
    assert not vis.is_visible(jnp.zeros(2), 0.0, jnp.array([4.0, 0.5]), rotated)
    circ = vis.Occluders(np.array([[2.0, 0.3, 0.5]]), np.zeros((0, 5)))
    assert not vis.is_visible(jnp.zeros(2), 0.0, jnp.array([4.0, 0.0]), circ)
    assert vis.is_visible(jnp.zeros(2), 0.0, jnp.array([4.0, -1.0]), circ)
    padded = vis.Occluders(np.zeros((2, 3)), np.zeros((3, 5)))  # zero-size padding blocks nothing
    assert vis.is_visible(jnp.zeros(2), 0.0, jnp.array([4.0, 0.0]), padded)


def test_visibility_jits_and_vmaps_over_quadrotors():
    occ = vis.Occluders(np.zeros((0, 3)), np.array([[0.0, 2.0, 0.5, 0.5, 0.0]]))
    ps = jnp.array([[0.0, 4.0], [0.0, -4.0], [4.0, 0.0]])
    psis = jnp.array([-np.pi / 2, np.pi / 2, np.pi])
    f = jax.jit(jax.vmap(lambda p, s: vis.is_visible(p, s, jnp.zeros(2), occ)))
    assert list(np.asarray(f(ps, psis))) == [False, True, True]  # the first is behind the box


@pytest.mark.parametrize("a", [0.0, np.pi, -np.pi, 3 * np.pi, -2.5 * np.pi, 7.0])
def test_wrap_angle(a):
    w = float(wrap_angle(jnp.asarray(a)))
    assert -np.pi < w <= np.pi and np.isclose(np.cos(w), np.cos(a)) and np.isclose(np.sin(w), np.sin(a))


def test_simulated_measurement_noise_and_nan_when_hidden():
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    p_i, p_0 = jnp.array([2.0, 0.0]), jnp.zeros(2)
    q, var = jax.vmap(lambda k: stereo.simulate_q_i0(k, p_i, p_0, True))(keys)
    s = 0.05 + 0.01 * 4.0
    # std of 4000 normal samples: relative standard error 1/sqrt(2 * 4000) = 1.1 %; allow 5 %
    assert abs(np.std(np.asarray(q)[:, 0]) / s - 1) < 0.05 and np.allclose(var, s * s)
    qh, _ = stereo.simulate_q_i0(keys[0], p_i, p_0, False)
    assert np.all(np.isnan(np.asarray(qh)))
