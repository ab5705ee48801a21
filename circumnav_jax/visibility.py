"""Target visibility from a quadrotor: field of view, range and occluders (paper Sec. V-B).

Visible when (DESIGN.md defaults) the target is inside the camera's horizontal field of
view (87 deg) about the yaw, within the maximum range (8 m), and the planar line of sight
crosses no occluder. Occluders are scenario data: circles (cx, cy, r) and oriented boxes
(cx, cy, half_length, half_width, angle), as arrays so that they can be swept. A
zero-size occluder blocks nothing, which pads occluder lists to a fixed shape.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Occluders", "no_occluders", "segment_hits_circle", "segment_hits_box", "line_of_sight",
           "in_field_of_view", "is_visible", "is_visible_xy", "wrap_angle"]


class Occluders(NamedTuple):
    """circles: (Nc, 3) [cx, cy, r]; boxes: (Nb, 5) [cx, cy, half_length, half_width, angle]."""

    circles: np.ndarray
    boxes: np.ndarray


def no_occluders(dtype=np.float64) -> Occluders:
    return Occluders(circles=np.zeros((0, 3), dtype), boxes=np.zeros((0, 5), dtype))


def wrap_angle(a):
    """Wrap to (-pi, pi] (DESIGN pitfall 2)."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2.0 * jnp.pi)


def segment_hits_circle(a, b, circle):
    """Whether the segment a -> b (2,) passes strictly inside the circle [cx, cy, r]."""
    c, r = circle[:2], circle[2]
    ab = b - a
    t = jnp.clip(jnp.dot(c - a, ab) / jnp.maximum(jnp.dot(ab, ab), 1e-300), 0.0, 1.0)
    closest = a + t * ab
    return jnp.sum((closest - c) ** 2) < r * r


def segment_hits_box(a, b, box):
    """Whether the segment a -> b crosses the oriented box (slab test in the box frame)."""
    c, hl, hw, ang = box[:2], box[2], box[3], box[4]
    cs, sn = jnp.cos(ang), jnp.sin(ang)
    rot = jnp.array([[cs, sn], [-sn, cs]])  # local -> box frame
    pa, pb = rot @ (a - c), rot @ (b - c)
    d = pb - pa
    half = jnp.stack([hl, hw])
    eps = 1e-300
    inv = jnp.where(jnp.abs(d) > eps, 1.0 / jnp.where(jnp.abs(d) > eps, d, 1.0), 0.0)
    t1 = (-half - pa) * inv
    t2 = (half - pa) * inv
    tmin_ax = jnp.where(jnp.abs(d) > eps, jnp.minimum(t1, t2), jnp.where(jnp.abs(pa) < half, -jnp.inf, jnp.inf))
    tmax_ax = jnp.where(jnp.abs(d) > eps, jnp.maximum(t1, t2), jnp.where(jnp.abs(pa) < half, jnp.inf, -jnp.inf))
    t_enter = jnp.maximum(jnp.max(tmin_ax), 0.0)
    t_exit = jnp.minimum(jnp.min(tmax_ax), 1.0)
    return (t_enter < t_exit) & (hl > 0) & (hw > 0)


def line_of_sight(p_i, p_0, occ: Occluders):
    """True when no occluder blocks the segment from the quadrotor p_i to the target p_0."""
    hits_c = jax.vmap(lambda c: segment_hits_circle(p_i, p_0, c))(jnp.asarray(occ.circles).reshape(-1, 3))
    hits_b = jax.vmap(lambda bx: segment_hits_box(p_i, p_0, bx))(jnp.asarray(occ.boxes).reshape(-1, 5))
    return ~(jnp.any(hits_c) | jnp.any(hits_b))


def in_field_of_view(p_i, psi, p_0, fov_rad, max_range):
    """Inside the horizontal field of view about the yaw psi and within max_range."""
    rel = p_0 - p_i
    dist = jnp.sqrt(jnp.sum(rel * rel))
    bearing = jnp.arctan2(rel[1], rel[0])
    return (jnp.abs(wrap_angle(bearing - psi)) <= 0.5 * fov_rad) & (dist <= max_range)


def is_visible(p_i, psi, p_0, occ: Occluders, fov_rad=np.deg2rad(87.0), max_range=8.0):
    """The membership i in O_k: field of view, range and line of sight."""
    return in_field_of_view(p_i, psi, p_0, fov_rad, max_range) & line_of_sight(p_i, p_0, occ)


def is_visible_xy(ax, ay, psi, bx, by, occ: Occluders, fov_rad, max_range):
    """:func:`is_visible` on components of any (broadcasting) shape: quadrotor (ax, ay) with
    yaw psi, target (bx, by); the occluders are unrolled (their count is static), so a batch
    of agents and trials stays elementwise."""
    rx, ry = bx - ax, by - ay
    dist2 = rx * rx + ry * ry
    ok = (jnp.abs(wrap_angle(jnp.arctan2(ry, rx) - psi)) <= 0.5 * fov_rad) & (jnp.sqrt(dist2) <= max_range)
    circles = jnp.asarray(occ.circles).reshape(-1, 3)
    boxes = jnp.asarray(occ.boxes).reshape(-1, 5)
    for n in range(circles.shape[0]):
        cx, cy, r = circles[n, 0], circles[n, 1], circles[n, 2]
        t = jnp.clip(((cx - ax) * rx + (cy - ay) * ry) / jnp.maximum(dist2, 1e-300), 0.0, 1.0)
        dx, dy = ax + t * rx - cx, ay + t * ry - cy
        ok = ok & ~(dx * dx + dy * dy < r * r)
    eps = 1e-300
    for n in range(boxes.shape[0]):
        cx, cy, hl, hw, ang = (boxes[n, i] for i in range(5))
        cs, sn = jnp.cos(ang), jnp.sin(ang)
        pa = (cs * (ax - cx) + sn * (ay - cy), -sn * (ax - cx) + cs * (ay - cy))
        pb = (cs * (bx - cx) + sn * (by - cy), -sn * (bx - cx) + cs * (by - cy))
        t_enter, t_exit = 0.0, 1.0
        for a_, b_, h in ((pa[0], pb[0], hl), (pa[1], pb[1], hw)):
            d = b_ - a_
            moving = jnp.abs(d) > eps
            inv = jnp.where(moving, 1.0 / jnp.where(moving, d, 1.0), 0.0)
            t1, t2 = (-h - a_) * inv, (h - a_) * inv
            inside = jnp.abs(a_) < h
            t_enter = jnp.maximum(t_enter, jnp.where(moving, jnp.minimum(t1, t2), jnp.where(inside, -jnp.inf, jnp.inf)))
            t_exit = jnp.minimum(t_exit, jnp.where(moving, jnp.maximum(t1, t2), jnp.where(inside, jnp.inf, -jnp.inf)))
        ok = ok & ~((t_enter < t_exit) & (hl > 0) & (hw > 0))
    return ok
