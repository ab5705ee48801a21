"""Open-loop multi-agent simulation: N quadrotors circling a (possibly walking) target.

The quadrotors fly a circle of radius ``traj.radius`` about the *true* target position,
evenly spaced, ``traj.period`` seconds a revolution, tracked by a truth-side controller
(issue 3 lets control follow the true circle; the closed loop with the paper's formation
controller is separate). Each quadrotor's yaw points its camera at the true target.
Every onboard sensor is simulated (DESIGN.md defaults):

* UWB per link: 20 raw ranges a period (Gaussian, NLOS-like outliers, optional OU bias)
  through Algorithm 1 -> d_ij,k (both ends of a link use the same two-way range);
* VIO per quadrotor: delta_i,k = p_i,k - p_i,k-1 + mu (eq:vio), optional velocity bias;
* stereo: q_i0 = p_i - p_0 + mu with sigma 0.05 + 0.01 range^2 per axis when the target
  is visible (field of view, range, line of sight past the occluders), NaN when not.

Target (eq:dynamic_target): a scripted planar path -- speed ``speed`` along a heading
that turns by ``turn_angle`` (alternating left/right) over ``turn_duration`` seconds
centred at each of ``turn_times`` -- followed by a velocity loop with white acceleration
jitter (0.05 m/s^2). ``speed = 0`` is a stationary target. Occluders are offset by
``occluders_follow * p_0`` (0: fixed in the world; 1: carried with the target, e.g. a
target walking beside a wall segment, which keeps the occlusion geometry of the indoor
box while the target walks).

All random draws of a trial are made up front; the truth is one ``lax.scan``. The output
is what each quadrotor has at each step plus the truth the metrics need.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.agent.topology import link_table
from circumnav_jax.estimation import uwb_preprocessing
from circumnav_jax.sim import dynamics, sensors, visibility
from circumnav_jax.sim.scenario import Params, Scenario

__all__ = ["TargetParams", "StereoParams", "OpenLoopParams", "default_open_loop_params", "target_script",
           "stereo_sigma", "OpenLoopTrajectory", "stereo_measurements", "simulate_open_loop"]


class TargetParams(NamedTuple):
    """Scripted target path (all arrays, so variants share one compilation).

    speed: walking speed (m/s); 0 for a stationary target.
    heading: initial heading (rad, counter-clockwise from x).
    turn_angle: magnitude of each turn (rad); turns alternate left, right, left, ...
    turn_duration: seconds each turn takes (smoothstep in heading).
    turn_times: (n_turns,) centre times of the turns (s); entries beyond the run do nothing.
    jitter: white acceleration disturbance of the target (m/s^2 per axis).
    kv: gain of the target's velocity loop (1/s).
    """

    speed: float | np.ndarray = 0.0
    heading: float | np.ndarray = 0.0
    turn_angle: float | np.ndarray = np.pi / 2
    turn_duration: float | np.ndarray = 2.0
    turn_times: np.ndarray = np.zeros(0)
    jitter: float | np.ndarray = 0.05
    kv: float | np.ndarray = 1.0


class StereoParams(NamedTuple):
    """Stereo measurement noise sigma0 + k_range * range^2 (m, per axis), field of view, max range."""

    sigma0: float | np.ndarray = 0.05
    k_range: float | np.ndarray = 0.01
    fov: float | np.ndarray = np.deg2rad(87.0)
    max_range: float | np.ndarray = 8.0


class OpenLoopParams(NamedTuple):
    """Everything of the open-loop scenario beyond :class:`~circumnav_jax.sim.scenario.Params`.

    phase0: (N,) initial angle of each quadrotor about the target (rad).
    occluders: circles and boxes in the plane (:class:`~circumnav_jax.sim.visibility.Occluders`).
    occluders_follow: 0 = occluders fixed in the world, 1 = offset by the target position.
    """

    target: TargetParams
    stereo: StereoParams
    occluders: visibility.Occluders
    occluders_follow: float | np.ndarray
    phase0: np.ndarray


def default_open_loop_params(n_agents: int = 2, dtype=np.float64) -> OpenLoopParams:
    """Evenly spaced quadrotors starting at +90 deg, a stationary target, no occluders."""
    p = OpenLoopParams(
        target=TargetParams(), stereo=StereoParams(), occluders=visibility.no_occluders(dtype),
        occluders_follow=0.0,
        phase0=np.pi / 2 + 2 * np.pi * np.arange(n_agents) / n_agents)
    return jax.tree_util.tree_map(lambda v: np.asarray(v, dtype=dtype), p)


def _smoothstep(x):
    """s(x) = 3y^2 - 2y^3 with y = clip(x + 1/2, 0, 1), and ds/dx."""
    y = jnp.clip(x + 0.5, 0.0, 1.0)
    inside = (x > -0.5) & (x < 0.5)
    return y * y * (3.0 - 2.0 * y), jnp.where(inside, 6.0 * y * (1.0 - y), 0.0)


def target_script(t, tp: TargetParams):
    """Scripted velocity and acceleration of the target at time t: (v (2,), a (2,))."""
    times = jnp.atleast_1d(jnp.asarray(tp.turn_times))
    sign = jnp.where(jnp.arange(times.shape[0]) % 2 == 0, 1.0, -1.0).astype(jnp.result_type(t))
    s, ds = _smoothstep((t - times) / tp.turn_duration)
    psi = tp.heading + tp.turn_angle * jnp.sum(sign * s)
    dpsi = tp.turn_angle * jnp.sum(sign * ds) / tp.turn_duration
    c, sn = jnp.cos(psi), jnp.sin(psi)
    v = tp.speed * jnp.stack([c, sn])
    a = tp.speed * dpsi * jnp.stack([-sn, c])
    return v, a


def stereo_sigma(q, sp: StereoParams):
    """Per-axis stereo noise std at the (measured or true) relative position q (..., 2)."""
    return sp.sigma0 + sp.k_range * jnp.sum(q * q, axis=-1)


class OpenLoopTrajectory(NamedTuple):
    """Truth and measurements, steps k = 1..T (index 0 of every series is k = 1).

    x_quads: (T, N, 4) true quadrotor states; x_target: (T, 4) true target state.
    u_prev: (T, N, 2) commanded u_i,k-1 (what the DKF predicts with, eq:predictDKF).
    d: (T, L) Algorithm 1 ranges per link; d_true: (T, L) true ranges at t_k.
    delta: (T, N, 2) VIO displacements.
    q: (T, N, 2) stereo q_i0 (NaN when not visible); R_q: (T, N, 2, 2) the covariance the
      quadrotor assigns to it (noise model at the *measured* range; identity when NaN).
    visible: (T, N) the visible set O_k; yaw: (T, N).
    x0_quads, x0_target, q0, R_q0, visible0: the same at k = 0 (for initialisation).
    uwb: Algorithm 1 counts (T, L).
    """

    x_quads: jnp.ndarray
    x_target: jnp.ndarray
    u_prev: jnp.ndarray
    d: jnp.ndarray
    d_true: jnp.ndarray
    delta: jnp.ndarray
    q: jnp.ndarray
    R_q: jnp.ndarray
    visible: jnp.ndarray
    yaw: jnp.ndarray
    x0_quads: jnp.ndarray
    x0_target: jnp.ndarray
    q0: jnp.ndarray
    R_q0: jnp.ndarray
    visible0: jnp.ndarray
    uwb: uwb_preprocessing.UwbInfo


def stereo_measurements(p_quads, p_target, vis, noise, sp: StereoParams):
    """q_i0 = p_i - p_0 + sigma(range) * noise for the quadrotors that see the target (NaN for
    the others) and the covariance each assigns to it: the noise model at the *measured*
    range (identity where NaN). p_quads (N, 2), p_target (2,), vis (N,), noise (N, 2)."""
    rel = p_quads - p_target[None]
    q = jnp.where(vis[:, None], rel + stereo_sigma(rel, sp)[:, None] * noise, jnp.nan)
    s_meas = stereo_sigma(jnp.where(vis[:, None], q, 0.0), sp)
    eye = jnp.eye(2, dtype=p_quads.dtype)
    return q, jnp.where(vis[:, None, None], (s_meas ** 2)[:, None, None] * eye, eye)


def _stereo(p_quads, p_target, yaw, noise, ol: OpenLoopParams):
    occ = visibility.Occluders(
        circles=jnp.asarray(ol.occluders.circles).reshape(-1, 3).at[:, :2].add(ol.occluders_follow * p_target),
        boxes=jnp.asarray(ol.occluders.boxes).reshape(-1, 5).at[:, :2].add(ol.occluders_follow * p_target))
    vis = jax.vmap(lambda p, psi: visibility.is_visible(p, psi, p_target, occ, ol.stereo.fov, ol.stereo.max_range))(
        p_quads, yaw)
    q, R = stereo_measurements(p_quads, p_target, vis, noise, ol.stereo)
    return q, R, vis


def _yaw(p_quads, p_target):
    rel = p_target[None] - p_quads
    return jnp.arctan2(rel[:, 1], rel[:, 0])


def simulate_open_loop(key, scenario: Scenario, params: Params, ol: OpenLoopParams) -> OpenLoopTrajectory:
    """Simulate one trial (unbatched; vmap over keys for Monte-Carlo)."""
    dtype = jnp.asarray(params.traj.radius).dtype
    n, tr = params.noise, params.traj
    dt, T, R, N = scenario.dt, scenario.n_steps, scenario.uwb_ratio, scenario.n_agents
    links, _ = link_table(N)
    L = links.shape[0]
    phases = jnp.asarray(ol.phase0, dtype)
    # two draws for the whole trial (each random call costs compile time), sliced by use
    shapes = {"w": (T, N, 2), "w0": (T, 2), "gauss": (T, L, R), "eps_b": (L, T, R), "mu": (T, N, 2),
              "vel_bias": (N, 2), "b0": (L,), "stereo": (T + 1, N, 2)}
    kn, ku = jax.random.split(key)
    z = sensors.standard_normals(kn, shapes, dtype)
    unif = jax.random.uniform(ku, (2, T, L, R), dtype)
    w = n.accel_sigma * z["w"]
    w0 = ol.target.jitter * z["w0"]
    gauss = n.uwb_sigma * z["gauss"]
    is_out = unif[0] < n.uwb_outlier_prob
    out_mag = n.uwb_outlier_low + (n.uwb_outlier_high - n.uwb_outlier_low) * unif[1]
    eps_b = z["eps_b"]
    mu = n.vio_sigma * z["mu"]
    vel_bias = n.vio_bias * z["vel_bias"]
    b0 = n.uwb_bias_sigma * z["b0"]
    stereo_noise = z["stereo"]

    def refs(t, x_target):
        v0s, a0s = target_script(t, ol.target)
        pc, vc, ac = dynamics.circle_reference(t, tr.radius, tr.period, phases)
        return x_target[:2] + pc, x_target[2:] + vc, a0s + ac, v0s, a0s

    # initial state: target at the origin with its scripted velocity, quadrotors on the circle
    v00, _ = target_script(jnp.zeros((), dtype), ol.target)
    xt0 = jnp.concatenate([jnp.zeros(2, dtype), v00])
    pr, vr, ar, _, _ = refs(jnp.zeros((), dtype), xt0)
    xq0 = jnp.concatenate([pr, vr], axis=-1)

    def truth_step(carry, inp):
        xq, xt = carry
        k, wk, w0k = inp
        t = k * dt
        pr, vr, ar, v0s, a0s = refs(t, xt)
        u = dynamics.tracking_control(xq, pr, vr, ar, tr.kp, tr.kv)
        u0 = a0s + ol.target.kv * (v0s - xt[2:])
        xq_new = dynamics.double_integrator_step(xq, u, wk, dt)
        xt_new = dynamics.double_integrator_step(xt, u0, w0k, dt)
        return (xq_new, xt_new), (xq_new, xt_new, u)

    steps = jnp.arange(T, dtype=dtype)
    _, (xq, xt, u_prev) = jax.lax.scan(truth_step, (xq0, xt0), (steps, w, w0))
    xq_all = jnp.concatenate([xq0[None], xq], axis=0)  # (T + 1, N, 4)

    # UWB per link through Algorithm 1
    p_rel = xq_all[:, links[:, 0], :2] - xq_all[:, links[:, 1], :2]  # (T + 1, L, 2)

    def one_link(p_rel_l, gauss_l, out_l, eps_l, b0_l):
        bias = sensors.ou_bias_series(b0_l, eps_l, dt / R, n)
        raw, true_r = sensors.uwb_raw_series(p_rel_l, gauss_l, out_l, bias)

        def uwb_step(state, raw_k):
            state, d_k, info = uwb_preprocessing.filter_period(state, raw_k, params.uwb, scenario.uwb_reset_after)
            return state, (d_k, info)

        _, (d, info) = jax.lax.scan(uwb_step, uwb_preprocessing.init(dtype), raw)
        return d, true_r[:, -1], info

    d, d_true, uinfo = jax.vmap(one_link, in_axes=(1, 1, 1, 0, 0), out_axes=(1, 1, 1))(
        p_rel, gauss, jnp.where(is_out, out_mag, 0.0), eps_b, b0)

    delta = sensors.vio_displacement_series(xq_all[:, :, :2], vel_bias, mu, dt)  # (T, N, 2)

    # stereo and visibility at k = 0 .. T
    xt_all = jnp.concatenate([xt0[None], xt], axis=0)
    yaw = jax.vmap(_yaw)(xq_all[:, :, :2], xt_all[:, :2])
    q, Rq, vis = jax.vmap(lambda pq, pt, y, nz: _stereo(pq, pt, y, nz, ol))(
        xq_all[:, :, :2], xt_all[:, :2], yaw, stereo_noise)
    return OpenLoopTrajectory(
        x_quads=xq, x_target=xt, u_prev=u_prev, d=d, d_true=d_true, delta=delta,
        q=q[1:], R_q=Rq[1:], visible=vis[1:], yaw=yaw[1:],
        x0_quads=xq0, x0_target=xt0, q0=q[0], R_q0=Rq[0], visible0=vis[0], uwb=uinfo)
