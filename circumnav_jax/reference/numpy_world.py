"""The world of the NumPy closed-loop oracles: truth and raw sensors, vectorised over B trials.

One world step shared by :func:`circumnav_jax.reference.numpy_loop.closed_loop_numpy` (called
with B = 1), :func:`circumnav_jax.reference.numpy_batched_loop.closed_loop_numpy_batched` and
:func:`~circumnav_jax.reference.numpy_batched_loop.closed_loop_filterpy`, as in
:mod:`circumnav_jax.sim.closed_loop`:

* truth: each live quadrotor integrates its command with the acceleration disturbance
  (eq:dynamic_uav, x_k+1 = A x_k + B (u_k + sigma_a w_k)), a failed one stops where it is;
  the target walks its waypoint path (:func:`waypoint_reference`, PD tracking with jitter);
* raw sensors: R raw UWB ranges per link through the period (the relative position
  interpolated linearly from p_ab,k to p_ab,k+1) with Gaussian noise and the drawn outliers,
  NaN when an end has failed; the VIO displacements delta_i; the stereo fix q_i0 under
  field of view, range and occluders (circles and boxes), NaN where not seen.

Algorithm 1 and everything an agent does (relative filters, DKF, liveness, oscillator,
control) stay in each loop: only the world is shared. The random numbers are the fields of
:class:`~circumnav_jax.sim.closed_loop.LoopNoise` as NumPy arrays with a leading trial axis B.
Imports no JAX.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from circumnav_jax.numerics.angles import wrap_angle_np as wrap_angle

__all__ = ["World", "WorldInit", "WorldStep", "initial_world", "make_world", "stereo", "trial", "visible",
           "waypoint_reference", "world_step"]


def _f(v):
    return float(np.asarray(v))


def waypoint_reference(t, waypoints, speed):
    """Position and velocity at time t of the point moving at ``speed`` along the polyline
    ``waypoints`` (K, 2) from its first vertex; it stops at the last one."""
    wp = np.asarray(waypoints, float)
    seg = wp[1:] - wp[:-1]
    lens = np.linalg.norm(seg, axis=-1)
    cum = np.concatenate([[0.0], np.cumsum(lens)])
    s = min(max(speed * t, 0.0), cum[-1])
    idx = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
    direction = seg[idx] / lens[idx] if lens[idx] > 0 else np.zeros(2)
    p = wp[idx] + (s - cum[idx]) * direction
    v = speed * direction if (s < cum[-1] and speed > 0) else np.zeros(2)
    return p, v


class World(NamedTuple):
    """The world's constants (:func:`make_world`); N agents, M = N - 1 neighbour slots, L links."""

    dt: float
    n_agents: int
    uwb_ratio: int  # R raw UWB samples per period
    nbr: np.ndarray  # (N, M): the neighbour of agent i in slot m (the other agents, ascending)
    links: np.ndarray  # (L, 2): the links (a, b), a < b, in the order (0, 1), (0, 2), ..., (N-2, N-1)
    present: np.ndarray  # (N,) bool: fail_time > 0 (an absent agent waits far away)
    fail: np.ndarray  # (N,) failure times, s
    waypoints: np.ndarray
    speed: float
    path_kp: float
    path_kv: float
    jitter: float
    accel_sigma: float
    uwb_sigma: float
    vio_sigma: float
    stereo: dict  # sigma0, k_range, fov, max_range (floats)
    circles: np.ndarray  # (C, 3): x, y, radius
    boxes: np.ndarray  # (K, 5): x, y, half length, half width, angle
    init_angle: np.ndarray  # (N,)
    init_radius: np.ndarray  # (N,)
    rel_init_sigma: float


def make_world(scenario, params, cl) -> World:
    """The world of a closed loop (scenario, :func:`~circumnav_jax.sim.scenario.default_params`-like
    params, :class:`~circumnav_jax.sim.closed_loop.ClosedLoopParams`), as floats and NumPy arrays."""
    N = scenario.n_agents
    nbr = np.array([[j for j in range(N) if j != i] for i in range(N)], dtype=np.intp).reshape(N, N - 1)
    links = np.array([(i, j) for i in range(N) for j in range(i + 1, N)], dtype=np.intp).reshape(-1, 2)
    fail = np.asarray(cl.fail_time, float)
    ns, path = params.noise, cl.path
    return World(
        dt=scenario.dt, n_agents=N, uwb_ratio=scenario.uwb_ratio, nbr=nbr, links=links, present=fail > 0, fail=fail,
        waypoints=np.asarray(path.waypoints, float), speed=_f(path.speed), path_kp=_f(path.kp), path_kv=_f(path.kv),
        jitter=_f(path.jitter), accel_sigma=_f(ns.accel_sigma), uwb_sigma=_f(ns.uwb_sigma), vio_sigma=_f(ns.vio_sigma),
        stereo={k: _f(v) for k, v in cl.stereo._asdict().items()},
        circles=np.asarray(cl.occluders.circles, float).reshape(-1, 3),
        boxes=np.asarray(cl.occluders.boxes, float).reshape(-1, 5),
        init_angle=np.asarray(cl.init_angle, float), init_radius=np.asarray(cl.init_radius, float),
        rel_init_sigma=_f(cl.rel_init_sigma),
    )


def visible(p, psi, p0, circles, boxes, fov, max_range):
    """Whether quadrotors at p (B, N, 2) with yaw psi (B, N) see the target p0 (B, 2): within
    half the field of view of the heading, within range, and the segment quadrotor -> target
    crosses no circle (C, 3) and no box (K, 5)."""
    rel = p0[:, None] - p
    ok = (np.abs(wrap_angle(np.arctan2(rel[..., 1], rel[..., 0]) - psi)) <= 0.5 * fov) & (
        np.sqrt(np.sum(rel * rel, -1)) <= max_range)
    a, ab = p[..., None, :], rel[..., None, :]  # (B, N, 1, 2): segment quad -> target
    if len(circles):  # closest point of the segment to the centre, inside the radius
        c = circles[:, :2]
        t = np.clip(np.sum((c - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
        hit = np.sum((a + t[..., None] * ab - c) ** 2, -1) < circles[:, 2] ** 2
        ok &= ~np.any(hit, -1)
    if len(boxes):  # slab test in the box's frame
        c, hl, hw, ang = boxes[:, :2], boxes[:, 2], boxes[:, 3], boxes[:, 4]
        cs, sn = np.cos(ang), np.sin(ang)
        ra, rb = a - c, a + ab - c
        pa = np.stack([cs * ra[..., 0] + sn * ra[..., 1], -sn * ra[..., 0] + cs * ra[..., 1]], -1)
        pb = np.stack([cs * rb[..., 0] + sn * rb[..., 1], -sn * rb[..., 0] + cs * rb[..., 1]], -1)
        d = pb - pa
        half = np.stack([hl, hw], -1)
        nz = np.abs(d) > 1e-300
        dd = np.where(nz, d, 1.0)
        t1, t2 = (-half - pa) / dd, (half - pa) / dd
        inside = np.abs(pa) < half
        lo = np.where(nz, np.minimum(t1, t2), np.where(inside, -np.inf, np.inf))
        hi = np.where(nz, np.maximum(t1, t2), np.where(inside, np.inf, -np.inf))
        hit = (np.maximum(lo.max(-1), 0.0) < np.minimum(hi.min(-1), 1.0)) & (hl > 0) & (hw > 0)
        ok &= ~np.any(hit, -1)
    return ok


def stereo(w: World, pq, pt, psi, nzk, alive):
    """The stereo fixes for quadrotors at pq (B, N, 2), yaw psi (B, N), target pt (B, 2), noise
    nzk (B, N, 2), ``alive`` (B, N): q_i0 = p_i - p_0 + sigma(p_i - p_0) nzk where visible (NaN
    elsewhere), R_q = sigma(q_i0)^2 I (I where not visible), sigma(q) = sigma0 + k_range ||q||^2.
    Returns q, R_q (B, N, 2, 2), visible (B, N)."""
    st = w.stereo
    vis = visible(pq, psi, pt, w.circles, w.boxes, st["fov"], st["max_range"]) & alive
    rel = pq - pt[:, None]
    q = rel + (st["sigma0"] + st["k_range"] * np.sum(rel * rel, -1))[..., None] * nzk
    q[~vis] = np.nan
    s = st["sigma0"] + st["k_range"] * np.sum(q * q, -1)
    Rq = np.zeros(q.shape + (2,))
    r = np.where(vis, s * s, 1.0)
    Rq[..., 0, 0] = r
    Rq[..., 1, 1] = r
    return q, Rq, vis


class WorldInit(NamedTuple):
    """The world at step 0 (:func:`initial_world`)."""

    xq: np.ndarray  # (B, N, 4) quadrotors [p, v]
    xt: np.ndarray  # (B, 4) target [p, v]
    psi: np.ndarray  # (B, N) yaw, facing the target
    q: np.ndarray  # (B, N, 2) the first stereo fixes (NaN where not seen)
    Rq: np.ndarray  # (B, N, 2, 2)
    vis: np.ndarray  # (B, N)
    p_rel: np.ndarray  # (B, N, M, 2) the initial relative fixes p_i - p_j + rel_init_sigma rel0


def initial_world(w: World, nz) -> WorldInit:
    """Step 0: the target at the start of its path with the path's velocity; a present
    quadrotor at init_radius, init_angle about it with the target's velocity (an absent one
    at 1000 (1 + i) m on the x axis), every yaw facing the target; the first stereo fixes
    (noise ``stereo[:, 0]``) and the initial relative fixes (noise ``rel0``). ``nz``: dict
    of LoopNoise fields with a leading trial axis B."""
    N = w.n_agents
    B = nz["w0"].shape[0]
    p0, v0 = waypoint_reference(0.0, w.waypoints, w.speed)
    xt = np.broadcast_to(np.concatenate([p0, v0]), (B, 4)).copy()
    ang, rad = w.init_angle, w.init_radius
    pq0 = np.where(w.present[:, None], p0 + rad[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1),
                   1e3 * (1.0 + np.arange(N))[:, None] * np.array([1.0, 0.0]))
    xq = np.broadcast_to(np.concatenate([pq0, np.broadcast_to(v0, (N, 2))], -1), (B, N, 4)).copy()
    psi = np.broadcast_to(np.arctan2(p0[1] - pq0[:, 1], p0[0] - pq0[:, 0]), (B, N)).copy()
    q, Rq, vis = stereo(w, xq[..., :2], xt[:, :2], psi, nz["stereo"][:, 0], np.broadcast_to(w.present, (B, N)))
    p_rel = xq[:, :, None, :2] - xq[:, w.nbr, :2] + w.rel_init_sigma * nz["rel0"]
    return WorldInit(xq, xt, psi, q, Rq, vis, p_rel)


class WorldStep(NamedTuple):
    """The world at step k + 1 (:func:`world_step`)."""

    xq: np.ndarray  # (B, N, 4) quadrotors
    xt: np.ndarray  # (B, 4) target
    alive: np.ndarray  # (N,) present and not failed by t_k+1
    link_alive: np.ndarray  # (L,) both ends alive
    raw: np.ndarray  # (B, L, R) raw UWB ranges through the period, NaN on a dead link
    delta: np.ndarray  # (B, N, 2) VIO displacements
    q: np.ndarray  # (B, N, 2) stereo fixes, NaN where not seen
    Rq: np.ndarray  # (B, N, 2, 2)
    vis: np.ndarray  # (B, N)


def world_step(w: World, xq, xt, u, psi, nz, k: int) -> WorldStep:
    """Step k -> k + 1 of the world: truth from xq (B, N, 4), xt (B, 4) under the commands
    u (B, N, 2) of step k, then the raw sensors of the period, the stereo seen with the yaw
    psi (B, N). ``nz``: dict of LoopNoise fields with a leading trial axis B."""
    dt, R = w.dt, w.uwb_ratio
    t_new = (k + 1) * dt
    alive = w.present & (t_new < w.fail)
    # truth: the quadrotors (a failed one stops), the target on its path
    xq_new = np.empty_like(xq)
    xq_new[..., :2] = np.where(alive[:, None], xq[..., :2] + dt * xq[..., 2:], xq[..., :2])
    xq_new[..., 2:] = np.where(alive[:, None], xq[..., 2:] + dt * (u + w.accel_sigma * nz["w"][:, k]), 0.0)
    pr, vr = waypoint_reference(t_new - dt, w.waypoints, w.speed)
    u0 = w.path_kp * (pr - xt[:, :2]) + w.path_kv * (vr - xt[:, 2:])
    xt_new = np.concatenate([xt[:, :2] + dt * xt[:, 2:], xt[:, 2:] + dt * (u0 + w.jitter * nz["w0"][:, k])], -1)
    # raw UWB: ||p_ab|| at the R sample times of the period + noise + outliers
    la, lb = w.links[:, 0], w.links[:, 1]
    link_alive = alive[la] & alive[lb]
    pa = xq[:, la, :2] - xq[:, lb, :2]
    pb = xq_new[:, la, :2] - xq_new[:, lb, :2]
    frac = np.arange(1, R + 1) / R
    px = pa[..., 0, None] + frac * (pb - pa)[..., 0, None]  # (B, L, R)
    py = pa[..., 1, None] + frac * (pb - pa)[..., 1, None]
    raw = np.sqrt(px * px + py * py) + w.uwb_sigma * nz["gauss"][:, k] + nz["outlier"][:, k]
    raw[:, ~link_alive] = np.nan
    # VIO and stereo
    delta = xq_new[..., :2] - xq[..., :2] + w.vio_sigma * nz["mu"][:, k]
    q, Rq, vis = stereo(w, xq_new[..., :2], xt_new[:, :2], psi, nz["stereo"][:, k + 1], np.broadcast_to(alive, psi.shape))
    return WorldStep(xq_new, xt_new, alive, link_alive, raw, delta, q, Rq, vis)


def trial(world, b: int = 0):
    """Trial b of a :class:`WorldInit` or :class:`WorldStep` (alive and link_alive, shared by
    the trials, as they are): what the per-trial loops use, having called with B = 1."""
    shared = ("alive", "link_alive")
    return type(world)(*(v if f in shared else v[b] for f, v in zip(world._fields, world)))
