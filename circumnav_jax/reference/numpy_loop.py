"""Plain NumPy reference of the closed loop (:mod:`circumnav_jax.sim.closed_loop`): the test oracle.

The agents are written from the paper's equations with explicit loops over agents and
neighbours, reusing the NumPy oracles of Algorithm 1, the modified KF and the DKF
(:mod:`circumnav_jax.reference.numpy_filters`). The world (truth and raw sensors: UWB ranges,
VIO, stereo) is taken from :mod:`circumnav_jax.reference.numpy_world`, shared with the batched
loops, called with one trial (B = 1). It consumes the same random numbers
(:class:`~circumnav_jax.sim.closed_loop.LoopNoise`, as NumPy arrays). Imports no JAX.
Only the default filters (modified KF, covariance-intersection DKF) are covered.
"""

from __future__ import annotations

import numpy as np

from circumnav_jax.numerics.angles import wrap_angle_np
from circumnav_jax.reference import numpy_filters, numpy_world
from circumnav_jax.reference.numpy_world import waypoint_reference

__all__ = ["wrap_angle", "waypoint_reference", "oscillator_step", "desired_states", "saturate",
           "formation_control", "yaw_control", "closed_loop_numpy"]


wrap_angle = wrap_angle_np  # the NumPy oracles' wrap, (-pi, pi]


def oscillator_step(theta_i, theta_j, alive_j, n_live, g, period, dt):
    """eq:oscillator with G_l = g for l <= floor(n_live / 2)."""
    n_max = len(theta_j) + 1
    coupling = 0.0
    for j in range(len(theta_j)):
        if alive_j[j]:
            for l in range(1, n_max + 1):
                G = g if l <= n_live // 2 else 0.0
                coupling += G / (l * n_live) * np.sin(l * (theta_i - theta_j[j]))
    return wrap_angle(theta_i + 2 * np.pi * dt / period + dt * coupling)


def _rot(a):
    return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def desired_states(theta, rho, period, dt):
    p = rho * np.array([np.cos(theta), np.sin(theta)])
    return p, (_rot(2 * np.pi * dt / period) - np.eye(2)) @ p / dt


def saturate(U, u):
    n = np.linalg.norm(u)
    return u * (min(U, n) / n) if n > 0 else np.zeros(2)


def formation_control(theta_i, theta_j, alive_j, p_i0, v_i0, p_ij, v_ij, cp, dt):
    """eq:formationtrackingcontrol; cp: ControlParams-like (attributes as floats)."""
    ps_i, vs_i = desired_states(theta_i, cp.rho, cp.period, dt)
    e_p, e_v = p_i0 - ps_i, v_i0 - vs_i
    for j in range(len(theta_j)):
        if alive_j[j]:
            ps_j, vs_j = desired_states(theta_j[j], cp.rho, cp.period, dt)
            e_p = e_p + p_ij[j] - (ps_i - ps_j)
            e_v = e_v + v_ij[j] - (vs_i - vs_j)
    u1 = -cp.kp * e_p - cp.kv * e_v
    u2 = -cp.k_rho * (np.linalg.norm(p_i0) - cp.rho) * p_i0
    ff = (_rot(2 * np.pi * dt / cp.period) - np.eye(2)) @ vs_i / dt
    return saturate(cp.u1_max, u1) + saturate(cp.u2_max, u2) + ff


def yaw_control(psi, p_i0, k_psi):
    return -k_psi * wrap_angle(psi - np.arctan2(-p_i0[1], -p_i0[0]))


def _f(v):
    return float(np.asarray(v))


def closed_loop_numpy(noise, scenario, params, cl, n_steps: int | None = None) -> dict:
    """The closed loop for ``n_steps`` steps on the given noise; returns per-step arrays
    x_quads (T, N, 4), x_target (T, 4), u (T, N, 2), theta (T, N), p_i0_hat (T, N, 2)."""
    dt, N = scenario.dt, scenario.n_agents
    T = n_steps or scenario.n_steps
    nz = {k: np.asarray(v, float) for k, v in noise._asdict().items()}
    nz1 = {k: v[None] for k, v in nz.items()}  # one trial for the world
    world = numpy_world.make_world(scenario, params, cl)
    nbr = [[j for j in range(N) if j != i] for i in range(N)]
    links = [(int(a), int(b)) for a, b in world.links]
    link_of = [[links.index((min(i, j), max(i, j))) for j in nbr[i]] for i in range(N)]
    M = N - 1
    fp, cp = params.filt, cl.control
    cpf = type("CP", (), {k: _f(v) for k, v in cp._asdict().items()})
    present = world.present
    timeout = np.ceil(_f(cl.comm.timeout_s) / dt)
    hear = np.asarray(cl.comm.adjacency) > 0
    loss = np.broadcast_to(np.asarray(cl.comm.loss, float), (N, N))
    A = np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    qd = np.asarray(cl.dkf.q, float)

    # initial state: the world's, then the agents'
    w0 = numpy_world.trial(numpy_world.initial_world(world, nz1))
    xq, xt, psi, q0, Rq0, vis0 = w0.xq, w0.xt, w0.psi, w0.q, w0.Rq, w0.vis
    s0 = _f(cl.rel_init_sigma)
    rel = []
    for i in range(N):
        x = np.array([np.concatenate([w0.p_rel[i, m], [0.0, 0.0]]) for m in range(M)])
        P = np.broadcast_to(np.diag([s0 ** 2, s0 ** 2, 1.0, 1.0]), (M, 4, 4)).copy()
        rel.append(numpy_filters.NpRelState(x, P, np.full(M, np.nan), np.zeros(M)))
    dx = [np.concatenate([q0[i], [0.0, 0.0]]) if vis0[i] else np.zeros(4) for i in range(N)]
    dP = [np.diag([Rq0[i, 0, 0] if vis0[i] else 25.0] * 2 + [1.0, 1.0]) for i in range(N)]
    theta = np.array([np.arctan2(dx[i][1], dx[i][0]) for i in range(N)])
    u = np.zeros((N, 2))
    never = 10 ** 6
    age = np.array([[0 if present[j] else never for j in nbr[i]] for i in range(N)])
    ptab = np.broadcast_to(theta, (N, N)).copy()
    page = np.broadcast_to(np.where(present, 0, never), (N, N)).copy()
    u_rx = np.zeros((N, M, 2))
    uwb_d = np.full(len(links), np.nan)
    uwb_n = np.zeros(len(links), np.int32)
    out = {k: [] for k in ("x_quads", "x_target", "u", "theta", "p_i0_hat")}

    for k in range(T):
        # the world: truth and raw sensors (one trial)
        ws = numpy_world.trial(numpy_world.world_step(world, xq[None], xt[None], u[None], psi[None], nz1, k))
        alive, xq_new, xt_new, delta, q, Rq = ws.alive, ws.xq, ws.xt, ws.delta, ws.q, ws.Rq
        # UWB through Algorithm 1
        uwb_d, uwb_n, d_link, _ = numpy_filters.uwb_filter_period_numpy(uwb_d, uwb_n, ws.raw, _f(params.uwb.sigma_star),
                                                                        _f(params.uwb.beta), scenario.uwb_reset_after)
        d_link = np.where(ws.link_alive, d_link, np.nan)
        # messages: DKF priors (eq:predictDKF) and phase tables
        priors = [(A @ dx[i] + np.concatenate([[0.0, 0.0], dt * u[i]]), 0.5 * ((A @ dP[i] @ A.T + np.diag(qd))
                                                                           + (A @ dP[i] @ A.T + np.diag(qd)).T))
                  for i in range(N)]
        msg_tab = [ptab[i].copy() for i in range(N)]
        msg_age = [page[i] + 1 for i in range(N)]
        for i in range(N):
            msg_tab[i][i] = theta[i]
            msg_age[i][i] = 0
        received = np.array([[hear[i, j] and alive[j] and alive[i] and nz["loss"][k, i, m] >= loss[i, j]
                              for m, j in enumerate(nbr[i])] for i in range(N)])
        new = []
        for i in range(N):
            rx = received[i]
            u_rx_i = np.where(rx[:, None], np.array([u[j] for j in nbr[i]]), u_rx[i])
            dl = np.array([delta[i] - delta[j] if rx[m] else [np.nan, np.nan] for m, j in enumerate(nbr[i])])
            rel_i, _ = numpy_filters.kf_step("modified_kf", rel[i], d_link[link_of[i]], dl, u[i][None] - u_rx_i, fp, dt)
            if not alive[i]:  # a failed agent's filters keep their state (and its DKF and control use it)
                rel_i = rel[i]
            nb = {"mask": list(rx), "q": [q[j] for j in nbr[i]], "R_q": [Rq[j] for j in nbr[i]],
                  "x_prior": [priors[j][0] for j in nbr[i]], "P_prior": [priors[j][1] for j in nbr[i]],
                  "x_rel": list(rel_i.x), "P_rel": list(rel_i.P)}
            x_i, P_i, _ = numpy_filters.dkf_step_numpy("ci", dx[i], dP[i], q[i], Rq[i], u[i], nb, qd, _f(cl.dkf.epsilon), dt)
            age_i = np.where(rx, 0, age[i] + 1)
            direct = age_i < timeout
            tab, tage = ptab[i].copy(), page[i] + 1
            for m, j in enumerate(nbr[i]):
                if rx[m]:
                    better = msg_age[j] < tage
                    tab = np.where(better, msg_tab[j], tab)
                    tage = np.where(better, msg_age[j], tage)
            tab[i], tage[i] = theta[i], 0
            known = tage < timeout
            n_live = int(known.sum())
            th_j = np.array([tab[j] + 2 * np.pi * dt / cpf.period * tage[j] for j in nbr[i]])
            al_j = np.array([known[j] for j in nbr[i]])
            u_i = formation_control(theta[i], th_j, direct & al_j, x_i[:2], x_i[2:], rel_i.x[:, :2], rel_i.x[:, 2:],
                                    cpf, dt)
            th_new = oscillator_step(theta[i], th_j, al_j, n_live, cpf.g, cpf.period, dt)
            upsi = yaw_control(psi[i], x_i[:2], cpf.k_psi)
            new.append((rel_i, x_i, P_i, th_new, u_i, age_i, tab, tage, u_rx_i, upsi))
        out["theta"].append(theta.copy())
        for i in range(N):
            if alive[i]:
                rel[i], dx[i], dP[i], theta[i], u[i], age[i], ptab[i], page[i], u_rx[i], upsi = new[i]
                psi[i] = wrap_angle(psi[i] + upsi)
        out["u"].append(np.array([new[i][4] for i in range(N)]))
        out["p_i0_hat"].append(np.array([d[:2] for d in dx]))
        out["x_quads"].append(xq_new.copy())
        out["x_target"].append(xt_new.copy())
        xq, xt = xq_new, xt_new
    return {k: np.array(v) for k, v in out.items()}
