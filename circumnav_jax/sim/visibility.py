"""Target visibility from a quadrotor: field of view, range and occluders (paper Sec. V-B).

Visible when (DESIGN.md defaults) the target is inside the camera's horizontal field of
view (87 deg) about the yaw, within the maximum range (8 m), and the planar line of sight
crosses no occluder. Occluders are scenario data: circles (cx, cy, r) and oriented boxes
(cx, cy, half_length, half_width, angle), as arrays so that they can be swept. A
zero-size occluder blocks nothing, which pads occluder lists to a fixed shape.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from circumnav_jax.numerics import vecmath

__all__ = ["Occluders", "no_occluders", "segment_hits_circle", "segment_hits_box", "line_of_sight",
           "in_field_of_view", "is_visible", "is_visible_xy"]


class Occluders(NamedTuple):
    """circles: (Nc, 3) [cx, cy, r]; boxes: (Nb, 5) [cx, cy, half_length, half_width, angle]."""

    circles: np.ndarray
    boxes: np.ndarray


def no_occluders(dtype=np.float64) -> Occluders:
    return Occluders(circles=np.zeros((0, 3), dtype), boxes=np.zeros((0, 5), dtype))


def _hits_circle_xy(ax, ay, bx, by, cx, cy, r):
    rx, ry = bx - ax, by - ay
    t = jnp.clip(((cx - ax) * rx + (cy - ay) * ry) / jnp.maximum(rx * rx + ry * ry, 1e-300), 0.0, 1.0)
    dx, dy = ax + t * rx - cx, ay + t * ry - cy
    return dx * dx + dy * dy < r * r


def _hits_box_xy(ax, ay, bx, by, cx, cy, hl, hw, ang):
    cs, sn = jnp.cos(ang), jnp.sin(ang)  # local -> box frame
    pa = (cs * (ax - cx) + sn * (ay - cy), -sn * (ax - cx) + cs * (ay - cy))
    pb = (cs * (bx - cx) + sn * (by - cy), -sn * (bx - cx) + cs * (by - cy))
    eps = 1e-300
    t_enter, t_exit = 0.0, 1.0
    for a_, b_, h in ((pa[0], pb[0], hl), (pa[1], pb[1], hw)):  # slab test per box axis
        d = b_ - a_
        moving = jnp.abs(d) > eps
        inv = jnp.where(moving, 1.0 / jnp.where(moving, d, 1.0), 0.0)
        t1, t2 = (-h - a_) * inv, (h - a_) * inv
        inside = jnp.abs(a_) < h
        t_enter = jnp.maximum(t_enter, jnp.where(moving, jnp.minimum(t1, t2), jnp.where(inside, -jnp.inf, jnp.inf)))
        t_exit = jnp.minimum(t_exit, jnp.where(moving, jnp.maximum(t1, t2), jnp.where(inside, jnp.inf, -jnp.inf)))
    return (t_enter < t_exit) & (hl > 0) & (hw > 0)


def _line_of_sight_xy(ax, ay, bx, by, occ: Occluders):
    circles = jnp.asarray(occ.circles).reshape(-1, 3)
    boxes = jnp.asarray(occ.boxes).reshape(-1, 5)
    ok = jnp.ones(jnp.broadcast_shapes(jnp.shape(ax), jnp.shape(bx)), bool)
    for n in range(circles.shape[0]):  # occluder counts are static: unrolled, elementwise
        ok = ok & ~_hits_circle_xy(ax, ay, bx, by, *(circles[n, i] for i in range(3)))
    for n in range(boxes.shape[0]):
        ok = ok & ~_hits_box_xy(ax, ay, bx, by, *(boxes[n, i] for i in range(5)))
    return ok


def _in_field_of_view_xy(ax, ay, psi, bx, by, fov_rad, max_range):
    """|angle between the bearing r = b - a and the yaw| <= fov/2, tested as
    r . (cos psi, sin psi) >= ||r|| cos(fov/2) (no atan2), and ||r|| <= max_range."""
    rx, ry = bx - ax, by - ay
    n = jnp.sqrt(rx * rx + ry * ry)
    s, c = vecmath.sincos(psi)
    return (rx * c + ry * s >= n * jnp.cos(0.5 * jnp.asarray(fov_rad, n.dtype))) & (n <= max_range)


def segment_hits_circle(a, b, circle):
    """Whether the segment a -> b (2,) passes strictly inside the circle [cx, cy, r]."""
    return _hits_circle_xy(a[0], a[1], b[0], b[1], circle[0], circle[1], circle[2])


def segment_hits_box(a, b, box):
    """Whether the segment a -> b crosses the oriented box (slab test in the box frame)."""
    return _hits_box_xy(a[0], a[1], b[0], b[1], *(box[i] for i in range(5)))


def line_of_sight(p_i, p_0, occ: Occluders):
    """True when no occluder blocks the segment from the quadrotor p_i to the target p_0."""
    return _line_of_sight_xy(p_i[..., 0], p_i[..., 1], p_0[..., 0], p_0[..., 1], occ)


def in_field_of_view(p_i, psi, p_0, fov_rad, max_range):
    """Inside the horizontal field of view about the yaw psi and within max_range."""
    return _in_field_of_view_xy(p_i[..., 0], p_i[..., 1], psi, p_0[..., 0], p_0[..., 1], fov_rad, max_range)


def is_visible(p_i, psi, p_0, occ: Occluders, fov_rad=np.deg2rad(87.0), max_range=8.0):
    """The membership i in O_k: field of view, range and line of sight."""
    return in_field_of_view(p_i, psi, p_0, fov_rad, max_range) & line_of_sight(p_i, p_0, occ)


def is_visible_xy(ax, ay, psi, bx, by, occ: Occluders, fov_rad, max_range):
    """:func:`is_visible` on components of any (broadcasting) shape: quadrotor (ax, ay) with
    yaw psi, target (bx, by); the occluders are unrolled (their count is static), so a batch
    of agents and trials stays elementwise."""
    return _in_field_of_view_xy(ax, ay, psi, bx, by, fov_rad, max_range) & _line_of_sight_xy(ax, ay, bx, by, occ)
