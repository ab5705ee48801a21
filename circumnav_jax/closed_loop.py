"""Closed-loop cooperative circumnavigation: truth, sensors, network and every agent in one scan.

One step k -> k+1 (dt):
1. truth: live quadrotors integrate their commanded u (eq:dynamic_uav, with the DESIGN.md
   disturbance), their yaw psi_{k+1} = psi_k + u_psi; a failed quadrotor stops where it is
   (and leaves the formation's plane: it no longer occludes, senses or sends); the target
   follows its scripted path (:func:`waypoint_reference`) with jitter;
2. sensors: Algorithm 1 on 20 raw UWB ranges per link (NaN when an end has failed), VIO
   displacements, the stereo measurement q_i0 where the target is in the camera's field of
   view (yaw from the yaw controller), in range and not occluded;
3. each live agent predicts its DKF and broadcasts a :class:`Message`; a message from j
   reaches i when the adjacency allows, j is alive and the packet is not lost (probability
   ``loss``);
4. each live agent runs :func:`agent_update` on its own measurements and its inbox only:
   relative filters (a lost packet: no delta_j, so prediction only, with the last u_j held),
   the DKF update, liveness by message timeout (N and G re-derived from the live count),
   the oscillator, the formation controller and the yaw controller.

Agents that are absent from the start (``fail_time <= 0``) let one compiled function of
``n_agents`` slots serve every swarm size up to it. Truth is never an argument of
:func:`agent_update`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import dynamics, formation_control as fc, sensors, uwb_preprocessing, visibility
from .event_triggered_dkf import DkfInputs, DkfNeighbours, DkfParams, DkfState, TargetFilter, ci_dkf
from .open_loop_simulation import StereoParams, link_table, neighbour_table, stereo_measurements
from .relative_kf import RelativeFilter, RelInputs, modified_kf
from .scenario import Params, Scenario

__all__ = ["TargetPath", "CommParams", "ClosedLoopParams", "default_closed_loop_params", "waypoint_reference",
           "Message", "AgentState", "OwnMeasurements", "Inbox", "AgentCommand", "agent_predict", "agent_update",
           "LoopNoise", "draw_loop_noise", "simulate_closed_loop", "run_closed_loop", "LoopRecord"]


class TargetPath(NamedTuple):
    """Piecewise-linear path: waypoints (W, 2) (W >= 2) walked at ``speed`` m/s from the first;
    the target stops at the last. speed = 0 is a stationary target; two waypoints a
    constant-velocity one. The walker tracks its reference with gains kp, kv and jitter."""

    waypoints: np.ndarray
    speed: float | np.ndarray = 0.5
    jitter: float | np.ndarray = 0.05
    kp: float | np.ndarray = 1.0
    kv: float | np.ndarray = 2.0


class CommParams(NamedTuple):
    """adjacency (N, N): i hears j when adjacency[i, j] > 0; loss: packet-loss probability
    (scalar or (N, N)); timeout_s: a neighbour silent for this long is dropped."""

    adjacency: np.ndarray
    loss: float | np.ndarray = 0.0
    timeout_s: float | np.ndarray = 1.0


class ClosedLoopParams(NamedTuple):
    """Array parameters of a closed-loop run beyond :class:`~circumnav_jax.scenario.Params`.

    fail_time: (N,) seconds at which each quadrotor fails (inf: never; <= 0: absent).
    init_angle, init_radius: (N,) where each quadrotor starts about the target's start.
    rel_init_sigma: the relative filters start from the true relative state plus noise of
      this std (m; "initial positions approximately known", paper Sec. V-A), P0 = sigma^2.
    """

    control: fc.ControlParams
    dkf: DkfParams
    path: TargetPath
    comm: CommParams
    stereo: StereoParams
    occluders: visibility.Occluders
    fail_time: np.ndarray
    init_angle: np.ndarray
    init_radius: np.ndarray
    rel_init_sigma: float | np.ndarray = 0.3


def default_closed_loop_params(n_agents: int, dt: float = 0.1, dtype=np.float64, accel_sigma: float = 0.2,
                               jitter: float = 0.05) -> ClosedLoopParams:
    """All agents present, no failure, stationary target at the origin, no occluders, evenly
    spread over half a circle at the start; Q_i0 matched to the disturbances, epsilon 0.5."""
    qv = dt * dt * (accel_sigma ** 2 + jitter ** 2)
    p = ClosedLoopParams(
        control=fc.ControlParams(),
        dkf=DkfParams(q=np.array([1e-5, 1e-5, qv, qv]), epsilon=np.asarray(0.5)),
        path=TargetPath(waypoints=np.zeros((2, 2)), speed=0.0, jitter=jitter),
        comm=CommParams(adjacency=1.0 - np.eye(n_agents)),
        stereo=StereoParams(),
        occluders=visibility.no_occluders(),
        fail_time=np.full(n_agents, np.inf),
        init_angle=np.linspace(-np.pi / 2, np.pi / 2, n_agents),
        init_radius=np.full(n_agents, 3.0),
    )
    return jax.tree_util.tree_map(lambda v: np.asarray(v, dtype=dtype), p)


def waypoint_reference(t, path: TargetPath):
    """Position and velocity on the path at time t (arc length speed * t, clipped at the end)."""
    wp = jnp.asarray(path.waypoints)
    seg = wp[1:] - wp[:-1]
    lens = jnp.sqrt(jnp.sum(seg * seg, -1))
    cum = jnp.concatenate([jnp.zeros(1, lens.dtype), jnp.cumsum(lens)])
    s = jnp.clip(path.speed * t, 0.0, cum[-1])
    idx = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, seg.shape[0] - 1)
    safe = jnp.where(lens[idx] > 0, lens[idx], 1.0)
    direction = jnp.where(lens[idx] > 0, seg[idx] / safe, 0.0)
    p = wp[idx] + (s - cum[idx]) * direction
    moving = (s < cum[-1]) & (path.speed > 0)
    v = jnp.where(moving, path.speed * direction, 0.0)
    return p, v


# ---- what agents have and send -----------------------------------------------------------

class Message(NamedTuple):
    """What agent j broadcasts at step k (fields per agent)."""

    theta: jnp.ndarray  # (,) its oscillator phase
    u_prev: jnp.ndarray  # (2,) u_j,k-1
    delta: jnp.ndarray  # (2,) its VIO displacement delta_j,k
    x_prior: jnp.ndarray  # (4,) DKF prior xbar^j_j0
    P_prior: jnp.ndarray  # (4, 4)
    q: jnp.ndarray  # (2,) stereo q_j0, NaN when not visible
    R_q: jnp.ndarray  # (2, 2)
    phase_table: jnp.ndarray  # (N,) the phases it knows of every agent (relayed: multi-hop)
    phase_age: jnp.ndarray  # (N,) their ages in steps (its own: 0)


class AgentState(NamedTuple):
    """Everything agent i carries between steps (per agent; M = N - 1 neighbour slots)."""

    rel: object  # RelState (M,)
    dkf: DkfState
    theta: jnp.ndarray
    psi: jnp.ndarray  # its yaw as it knows it (VIO attitude)
    u: jnp.ndarray  # (2,) u_i,k-1: the command being flown
    age: jnp.ndarray  # (M,) steps since the last direct message from each neighbour
    phase_table: jnp.ndarray  # (N,) freshest known phase of every agent (direct or relayed)
    phase_age: jnp.ndarray  # (N,) its age in steps
    u_rx: jnp.ndarray  # (M, 2) last received u_j


class OwnMeasurements(NamedTuple):
    """Agent i's sensors at step k: UWB ranges to each neighbour (M,), VIO delta (2,), yaw,
    stereo q_i0 (2,) with R_q (2, 2)."""

    d: jnp.ndarray
    delta: jnp.ndarray
    psi: jnp.ndarray
    q: jnp.ndarray
    R_q: jnp.ndarray


class Inbox(NamedTuple):
    """Neighbours' messages (leading axis M) and whether each arrived this step."""

    received: jnp.ndarray
    msg: Message


class AgentCommand(NamedTuple):
    """Agent outputs of a step: acceleration u (2,), yaw increment u_psi, and diagnostics."""

    u: jnp.ndarray
    u_psi: jnp.ndarray
    u1: jnp.ndarray
    u2: jnp.ndarray
    n_live: jnp.ndarray
    dkf_mode: jnp.ndarray


def agent_predict(state: AgentState, meas: OwnMeasurements, index, dkf_filter: TargetFilter, dkfp: DkfParams):
    """Step 3 for agent i: the DKF prior and the message it broadcasts."""
    prior = dkf_filter.predict(state.dkf, state.u, dkfp)
    msg = Message(theta=state.theta, u_prev=state.u, delta=meas.delta, x_prior=prior.x, P_prior=prior.P,
                  q=meas.q, R_q=meas.R_q, phase_table=state.phase_table.at[index].set(state.theta),
                  phase_age=(state.phase_age + 1).at[index].set(0))
    return prior, msg


def agent_update(state: AgentState, prior: DkfState, meas: OwnMeasurements, inbox: Inbox, index, nbr_row,
                 rel_filter: RelativeFilter, dkf_filter: TargetFilter, filt_params, dkfp: DkfParams,
                 cp: fc.ControlParams, timeout_steps, dt: float):
    """Step 4 for agent i (``index``; ``nbr_row``: the slots of its M neighbours), from its own
    data only: relative filters, DKF update, liveness, oscillator, formation and yaw control.

    Liveness: a neighbour whose *direct* messages stopped for ``timeout_steps`` leaves the
    control sum u1 (its relative filter is no longer updated); the oscillator and the live
    count N use the freshest phase known through any path (phases are relayed), so a lost
    link alone does not make two agents claim the same slot.
    """
    rx = inbox.received
    msg = inbox.msg
    u_rx = jnp.where(rx[:, None], msg.u_prev, state.u_rx)
    delta_ij = jnp.where(rx[:, None], meas.delta[None] - msg.delta, jnp.nan)
    rel_in = RelInputs(d=meas.d, delta=delta_ij, u_prev=state.u[None] - u_rx)
    rel, _ = jax.vmap(rel_filter.step, in_axes=(0, 0, None))(state.rel, rel_in, filt_params)
    nb = DkfNeighbours(mask=rx, q=msg.q, R_q=msg.R_q, x_prior=msg.x_prior, P_prior=msg.P_prior,
                       x_rel=rel.x, P_rel=rel.P)
    dkf, dinfo = dkf_filter.update(prior, DkfInputs(q=meas.q, R_q=meas.R_q, u_prev=state.u), nb, dkfp)
    age = jnp.where(rx, 0, state.age + 1)
    direct = age < timeout_steps
    # freshest phase of every agent: own table aged one step, or what a neighbour relays
    big = jnp.iinfo(jnp.int32).max // 2
    cand_age = jnp.concatenate([(state.phase_age + 1)[None], jnp.where(rx[:, None], msg.phase_age, big)], 0)
    cand_th = jnp.concatenate([state.phase_table[None], msg.phase_table], 0)
    best = jnp.argmin(cand_age, axis=0)
    phase_age = jnp.minimum(jnp.take_along_axis(cand_age, best[None], 0)[0], big).at[index].set(0)
    phase_table = jnp.take_along_axis(cand_th, best[None], 0)[0].at[index].set(state.theta)
    known = phase_age < timeout_steps
    n_live = jnp.sum(known)
    dtheta = 2.0 * jnp.pi * dt / cp.period
    theta_j = phase_table[nbr_row] + dtheta * phase_age[nbr_row]  # predicted to now
    alive_j = known[nbr_row]
    u, u1, u2 = fc.formation_control(state.theta, theta_j, direct & alive_j, dkf.x[:2], dkf.x[2:], rel.x[:, :2],
                                     rel.x[:, 2:], cp, dt)
    theta = fc.oscillator_step(state.theta, theta_j, alive_j, n_live, cp, dt)
    u_psi, _ = fc.yaw_control(meas.psi, dkf.x[:2], cp)
    new = AgentState(rel=rel, dkf=dkf, theta=theta, psi=meas.psi, u=u, age=age, phase_table=phase_table,
                     phase_age=phase_age, u_rx=u_rx)
    return new, AgentCommand(u=u, u_psi=u_psi, u1=u1, u2=u2, n_live=n_live, dkf_mode=dinfo.mode)


# ---- the loop ----------------------------------------------------------------------------

class LoopRecord(NamedTuple):
    """Per-step truth and agent outputs (leading axis T; k = 1..T)."""

    x_quads: jnp.ndarray  # (T, N, 4)
    x_target: jnp.ndarray  # (T, 4)
    psi: jnp.ndarray  # (T, N)
    alive: jnp.ndarray  # (T, N) truth: not failed
    visible: jnp.ndarray  # (T, N)
    p_i0_hat: jnp.ndarray  # (T, N, 2) DKF estimates
    P_i0: jnp.ndarray  # (T, N, 2, 2)
    theta: jnp.ndarray  # (T, N)
    u: jnp.ndarray  # (T, N, 2) the command computed this step
    u1: jnp.ndarray
    u2: jnp.ndarray
    n_live: jnp.ndarray  # (T, N) live count each agent believes
    dkf_mode: jnp.ndarray  # (T, N)
    rel_err: jnp.ndarray  # (T, N, M) ||phat_ij - p_ij||


def _visible(p, psi, p0, occ, sp: StereoParams):
    return visibility.is_visible(p, psi, p0, occ, sp.fov, sp.max_range)


class LoopNoise(NamedTuple):
    """Every random number of a closed-loop trial, drawn up front (standard normals unless noted).

    w (T, N, 2) quadrotor disturbance; w0 (T, 2) target jitter; gauss (T, L, R) UWB noise;
    outlier (T, L, R) the NLOS-like additive error in m (0 where none); mu (T, N, 2) VIO;
    stereo (T + 1, N, 2); rel0 (N, M, 2) initial relative-estimate error; loss (T, N, M)
    uniforms for packet loss.
    """

    w: jnp.ndarray
    w0: jnp.ndarray
    gauss: jnp.ndarray
    outlier: jnp.ndarray
    mu: jnp.ndarray
    stereo: jnp.ndarray
    rel0: jnp.ndarray
    loss: jnp.ndarray


def draw_loop_noise(key, scenario: Scenario, params: Params) -> LoopNoise:
    """One normal and two uniform draws for the whole trial, sliced by use."""
    dtype = jnp.asarray(params.traj.radius).dtype
    T, R, N = scenario.n_steps, scenario.uwb_ratio, scenario.n_agents
    L, M = N * (N - 1) // 2, N - 1
    n = params.noise
    shapes = {"w": (T, N, 2), "w0": (T, 2), "gauss": (T, L, R), "mu": (T, N, 2), "stereo": (T + 1, N, 2),
              "rel0": (N, M, 2)}
    kn, ku = jax.random.split(key)
    z = sensors.standard_normals(kn, shapes, dtype)
    unif_uwb = jax.random.uniform(ku, (2, T, L, R), dtype)
    unif_loss = jax.random.uniform(jax.random.fold_in(ku, 1), (T, N, M), dtype)
    outlier = jnp.where(unif_uwb[0] < n.uwb_outlier_prob,
                        n.uwb_outlier_low + (n.uwb_outlier_high - n.uwb_outlier_low) * unif_uwb[1], 0.0)
    return LoopNoise(w=z["w"], w0=z["w0"], gauss=z["gauss"], outlier=outlier, mu=z["mu"], stereo=z["stereo"],
                     rel0=z["rel0"], loss=unif_loss)


def simulate_closed_loop(key, scenario: Scenario, params: Params, cl: ClosedLoopParams,
                         rel_filter: RelativeFilter | None = None, dkf_filter: TargetFilter | None = None) -> LoopRecord:
    """One closed-loop trial (unbatched; vmap over keys). Defaults: the paper's modified KF and
    the consistent covariance-intersection variant of the event-triggered DKF (the paper's
    literal update lags a moving target, see the dkf-occlusion study; pass
    ``dkf_filter=event_triggered_dkf(dt)`` for it)."""
    return run_closed_loop(draw_loop_noise(key, scenario, params), scenario, params, cl, rel_filter, dkf_filter)


def run_closed_loop(noise: LoopNoise, scenario: Scenario, params: Params, cl: ClosedLoopParams,
                    rel_filter: RelativeFilter | None = None, dkf_filter: TargetFilter | None = None) -> LoopRecord:
    """The loop of :func:`simulate_closed_loop` on given random numbers."""
    dtype = jnp.asarray(params.traj.radius).dtype
    dt, T, N = scenario.dt, scenario.n_steps, scenario.n_agents
    rel_filter = rel_filter or modified_kf(dt)
    dkf_filter = dkf_filter or ci_dkf(dt)
    n = params.noise
    nbr = neighbour_table(N)
    links, link_of = link_table(N)
    L, M = links.shape[0], N - 1
    present = jnp.asarray(cl.fail_time) > 0
    timeout_steps = jnp.ceil(cl.comm.timeout_s / dt)
    loss = jnp.broadcast_to(jnp.asarray(cl.comm.loss, dtype), (N, N))
    hear = (jnp.asarray(cl.comm.adjacency) > 0)[jnp.arange(N)[:, None], nbr]  # (N, M)
    loss_nb = loss[jnp.arange(N)[:, None], nbr]
    occ = visibility.Occluders(jnp.asarray(cl.occluders.circles).reshape(-1, 3), jnp.asarray(cl.occluders.boxes).reshape(-1, 5))

    # initial truth: quadrotors about the target's start, yaw at the target; absent ones far away
    p0_ref, v0_ref = waypoint_reference(jnp.zeros((), dtype), cl.path)
    xt0 = jnp.concatenate([p0_ref, v0_ref])
    ang = jnp.asarray(cl.init_angle, dtype)
    rad = jnp.asarray(cl.init_radius, dtype)
    far = 1e3 * (1.0 + jnp.arange(N, dtype=dtype))[:, None] * jnp.array([1.0, 0.0], dtype)
    pq0 = jnp.where(present[:, None], p0_ref + rad[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1), far)
    xq0 = jnp.concatenate([pq0, jnp.broadcast_to(v0_ref, (N, 2))], -1)
    psi0 = jnp.arctan2(p0_ref[1] - pq0[:, 1], p0_ref[0] - pq0[:, 0])

    def stereo(pq, pt, psi, nz, alive):
        vis = jax.vmap(lambda p, y: _visible(p, y, pt, occ, cl.stereo))(pq, psi) & alive
        q, Rq = stereo_measurements(pq, pt, vis, nz, cl.stereo)
        return q, Rq, vis

    # initial agent states: relative filters from approximately known positions, DKF from
    # the first stereo measurement, phases from the own estimated bearing
    q0, Rq0, vis0 = stereo(pq0, xt0[:2], psi0, noise.stereo[0], present)
    rel_true0 = xq0[:, None, :] - xq0[nbr]
    r0 = rel_filter.init(params.filt)
    sig = cl.rel_init_sigma
    rel0 = r0._replace(
        x=rel_true0.at[..., :2].add(sig * noise.rel0).at[..., 2:].set(0.0),
        P=jnp.broadcast_to(jnp.diag(jnp.stack([sig ** 2, sig ** 2, 1.0, 1.0]).astype(dtype)), (N, M, 4, 4)),
        d_prev=jnp.full((N, M), jnp.nan, dtype), k=jnp.zeros((N, M), r0.k.dtype))
    pvar = jnp.where(vis0, Rq0[:, 0, 0], 25.0)
    dkf0 = DkfState(jnp.where(vis0[:, None], jnp.concatenate([jnp.nan_to_num(q0), jnp.zeros((N, 2), dtype)], -1), 0.0),
                    jax.vmap(lambda a: jnp.diag(jnp.stack([a, a, 1.0, 1.0])))(pvar))
    theta0 = fc.bearing_phase(dkf0.x[:, :2])
    never = 10 ** 6  # absent agents: never heard of
    agents0 = AgentState(rel=rel0, dkf=dkf0, theta=theta0, psi=psi0, u=jnp.zeros((N, 2), dtype),
                         age=jnp.where(present[nbr], 0, never).astype(jnp.int32),
                         phase_table=jnp.broadcast_to(theta0, (N, N)),
                         phase_age=jnp.broadcast_to(jnp.where(present, 0, never).astype(jnp.int32), (N, N)),
                         u_rx=jnp.zeros((N, M, 2), dtype))
    uwb0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (L,)), uwb_preprocessing.init(dtype))

    predict = jax.vmap(agent_predict, in_axes=(0, 0, 0, None, None))
    update = jax.vmap(agent_update, in_axes=(0, 0, 0, 0, 0, 0, None, None, None, None, None, None, None))
    index = jnp.arange(N)
    nbr_j = jnp.asarray(nbr)

    def body(carry, inp):
        xq, xt, psi, uwb, ag = carry
        k, wk, w0k, gk, ok, muk, snk, lk = inp
        t_new = (k + 1) * dt
        alive = present & (t_new < jnp.asarray(cl.fail_time))
        # 1. truth
        xq_fly = dynamics.double_integrator_step(xq, ag.u, wk, dt)
        xq_new = jnp.where(alive[:, None], xq_fly, jnp.concatenate([xq[:, :2], jnp.zeros((N, 2), dtype)], -1))
        p_ref, v_ref = waypoint_reference(t_new - dt, cl.path)
        u0 = cl.path.kp * (p_ref - xt[:2]) + cl.path.kv * (v_ref - xt[2:])
        xt_new = dynamics.double_integrator_step(xt, u0, cl.path.jitter * w0k, dt)
        # 2. sensors
        p_rel = jnp.stack([xq[links[:, 0], :2] - xq[links[:, 1], :2],
                           xq_new[links[:, 0], :2] - xq_new[links[:, 1], :2]], axis=1)  # (L, 2 times, 2)
        raw = jax.vmap(lambda p, g, o: sensors.uwb_raw_series(p, g[None], o[None], 0.0)[0][0])(
            p_rel, n.uwb_sigma * gk, ok)
        link_alive = alive[links[:, 0]] & alive[links[:, 1]]
        raw = jnp.where(link_alive[:, None], raw, jnp.nan)
        uwb, d_link, _ = jax.vmap(lambda s, r: uwb_preprocessing.filter_period(s, r, params.uwb, scenario.uwb_reset_after))(uwb, raw)
        d_link = jnp.where(link_alive, d_link, jnp.nan)
        delta = xq_new[:, :2] - xq[:, :2] + n.vio_sigma * muk
        q, Rq, vis = stereo(xq_new[:, :2], xt_new[:2], psi, snk, alive)
        meas = OwnMeasurements(d=d_link[link_of], delta=delta, psi=psi, q=q, R_q=Rq)
        # 3. broadcast and delivery
        prior, msg = predict(ag, meas, index, dkf_filter, cl.dkf)
        received = hear & alive[nbr] & alive[:, None] & (lk >= loss_nb)
        inbox = Inbox(received=received, msg=jax.tree_util.tree_map(lambda a: a[nbr], msg))
        # 4. agents
        ag_new, cmd = update(ag, prior, meas, inbox, index, nbr_j, rel_filter, dkf_filter, params.filt, cl.dkf,
                             cl.control, timeout_steps, dt)
        ag_new = jax.tree_util.tree_map(
            lambda a, b: jnp.where(alive.reshape((N,) + (1,) * (a.ndim - 1)), a, b), ag_new, ag)
        psi_new = jnp.where(alive, visibility.wrap_angle(psi + cmd.u_psi), psi)
        rel_err = jnp.sqrt(jnp.sum((ag_new.rel.x[..., :2] - (xq_new[:, None, :2] - xq_new[nbr, :2])) ** 2, -1))
        rec = LoopRecord(x_quads=xq_new, x_target=xt_new, psi=psi, alive=alive, visible=vis,
                         p_i0_hat=ag_new.dkf.x[:, :2], P_i0=ag_new.dkf.P[:, :2, :2], theta=ag.theta, u=cmd.u,
                         u1=cmd.u1, u2=cmd.u2, n_live=cmd.n_live, dkf_mode=cmd.dkf_mode, rel_err=rel_err)
        return (xq_new, xt_new, psi_new, uwb, ag_new), rec

    ks = jnp.arange(T, dtype=dtype)
    xs = (ks, params.noise.accel_sigma * noise.w, noise.w0, noise.gauss, noise.outlier, noise.mu, noise.stereo[1:],
          noise.loss)
    _, rec = jax.lax.scan(body, (xq0, xt0, psi0, uwb0, agents0), xs)
    return rec
