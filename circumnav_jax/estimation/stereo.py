"""Stereo-camera target measurement (paper Sec. III-B, eq:target_relative_pos).

The detector gives the target's pixel (U, V) and the depth image its depth D. With the
intrinsics K, the camera mount (rotation R_C from the optical frame to the body frame,
translation T_C of the camera in the body frame) and the quadrotor's yaw psi:

  X_B = R_C K^-1 [U, V, 1]' D + T_C           (target in the body frame, paper's first equation)
  X_L = Rz(psi) X_B                           (body -> local, globally aligned axes)
  q_i0 = p_i - p_0 = -[X_L, Y_L]              (eq:target_relative_pos, planar)

Two readings of the paper are made explicit here (check them against it):
* the paper writes X_L = Rz(psi)^-1 X_C; with psi the yaw of the body in the local frame,
  body -> local is Rz(psi) (the inverse maps local -> body);
* the camera measures the target relative to the quadrotor, p_0 - p_i, while the paper
  defines q_i0 = p_i - p_0 (the sign the DKF state x_i0 = x_i - x_0 uses), hence the minus.

Frames: optical (z forward, x right, y down); body (x forward, y left, z up). The default
mount R_C maps optical to body for a forward-looking camera.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

__all__ = ["CameraParams", "default_camera", "pixel_to_relative_position", "relative_position_to_pixel",
           "yaw_rotation", "simulate_q_i0"]

# optical (x right, y down, z forward) -> body (x forward, y left, z up)
OPTICAL_TO_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


class CameraParams(NamedTuple):
    """K: intrinsics (3, 3); R_C: optical -> body rotation (3, 3); T_C: camera position in the body frame (3,).

    Attributes:
      K: (3, 3) intrinsics (px: fx, fy, cx, cy).
      R_C: (3, 3) rotation optical -> body (dimensionless).
      T_C: (3,) camera position in the body frame (m).
    """

    K: np.ndarray
    R_C: np.ndarray
    T_C: np.ndarray


def default_camera(dtype=np.float64) -> CameraParams:
    """A D435-like depth camera, 848 x 480, fx = fy = 430 px (horizontal FOV about 89 deg),
    mounted forward-looking 0.1 m ahead of the body origin.

    Args:
      dtype: NumPy dtype of the arrays.
    Returns:
      :class:`CameraParams` (K (3, 3), R_C (3, 3), T_C (3,)).
    """
    K = np.array([[430.0, 0.0, 424.0], [0.0, 430.0, 240.0], [0.0, 0.0, 1.0]], dtype)
    return CameraParams(K=K, R_C=OPTICAL_TO_BODY.astype(dtype), T_C=np.array([0.1, 0.0, 0.0], dtype))


def yaw_rotation(psi):
    """Rz(psi) (3, 3): body -> local for a quadrotor with yaw psi (counter-clockwise from x).

    Args:
      psi: () yaw (rad); an array of shape S gives (3, 3) + S (stacked on the leading axes).
    Returns:
      (3, 3) rotation matrix.
    """
    c, s = jnp.cos(psi), jnp.sin(psi)
    z, o = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, z]), jnp.stack([s, c, z]), jnp.stack([z, z, o])])


def pixel_to_relative_position(u, v, depth, psi, cam: CameraParams):
    """q_i0 = p_i - p_0 (2,) from a detection (U, V, D) and the yaw (Sec. III-B).

    Implements the back-projection of the module docstring (eq:target_relative_pos, the
    paper's label target_relative_pos). Scalars only (vmap for batches).

    Args:
      u, v: () pixel coordinates U, V (px).
      depth: () depth D along the optical axis (m).
      psi: () yaw (rad).
      cam: :class:`CameraParams`.
    Returns:
      (2,) q_i0 (m), planar, globally aligned axes.
    """
    ray = jnp.linalg.solve(jnp.asarray(cam.K), jnp.stack([u, v, jnp.ones_like(u)]))
    x_body = jnp.asarray(cam.R_C) @ (ray * depth) + jnp.asarray(cam.T_C)
    x_local = yaw_rotation(psi) @ x_body
    return -x_local[:2]


def relative_position_to_pixel(q_i0, height, psi, cam: CameraParams):
    """Inverse model for simulation: (U, V, D) of a target at q_i0 = p_i - p_0 (2,), ``height``
    metres above the quadrotor (negative: below). D is the optical-axis depth.

    Args:
      q_i0: (2,) p_i - p_0 (m).
      height: () target height above the quadrotor (m).
      psi: () yaw (rad).
      cam: :class:`CameraParams`.
    Returns:
      (U (), V () in px, D () in m).
    """
    x_local = jnp.concatenate([-q_i0, jnp.atleast_1d(height)])
    x_body = yaw_rotation(psi).T @ x_local
    x_opt = jnp.asarray(cam.R_C).T @ (x_body - jnp.asarray(cam.T_C))
    depth = x_opt[2]
    uvw = jnp.asarray(cam.K) @ (x_opt / depth)
    return uvw[0], uvw[1], depth


def simulate_q_i0(key, p_i, p_0, visible, sigma0=0.05, k_range=0.01):
    """Simulated stereo measurement q_i0 = p_i - p_0 + mu, mu ~ N(0, s^2 I) per axis with
    s = sigma0 + k_range * range^2 (DESIGN.md: depth-dependent noise); NaN when not visible
    (the filters treat a NaN measurement as "not visible").

    Args:
      key: a JAX PRNG key.
      p_i, p_0: (2,) true positions of quadrotor i and the target (m); unbatched (the range
        is summed over all elements).
      visible: () bool.
      sigma0: () noise standard deviation at zero range (m).
      k_range: () its growth with range^2 (1/m).
    Returns:
      (q: (2,) q_i0 (m), NaN when not visible; s^2: () the per-axis variance (m^2), for
      Sigma^i_i0,q = s^2 I).
    """
    import jax

    rel = p_i - p_0
    s = sigma0 + k_range * jnp.sum(rel * rel)
    q = rel + s * jax.random.normal(key, rel.shape, rel.dtype)
    return jnp.where(visible, q, jnp.nan), s * s
