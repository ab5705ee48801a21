"""Plain NumPy reference of the closed loop (:mod:`circumnav_jax.sim.closed_loop`): the test oracle.

Written from the paper's equations with explicit loops over agents and neighbours, reusing
the NumPy oracles of Algorithm 1, the modified KF and the DKF
(:mod:`circumnav_jax.reference.numpy_filters`); it consumes the same random numbers
(:class:`~circumnav_jax.sim.closed_loop.LoopNoise`, as NumPy arrays). Imports no JAX.
Only the default filters (modified KF, covariance-intersection DKF) are covered.
"""

from __future__ import annotations

import numpy as np

from circumnav_jax.numerics.angles import wrap_angle_np
from circumnav_jax.reference import numpy_filters as nr

__all__ = ["wrap_angle", "waypoint_reference", "is_visible", "oscillator_step", "desired_states", "saturate",
           "formation_control", "yaw_control", "closed_loop_numpy"]


wrap_angle = wrap_angle_np  # the NumPy oracles' wrap, (-pi, pi]


def waypoint_reference(t, waypoints, speed):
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


def _hits_circle(a, b, c):
    ab = b - a
    t = np.clip(np.dot(c[:2] - a, ab) / max(np.dot(ab, ab), 1e-300), 0.0, 1.0)
    return np.sum((a + t * ab - c[:2]) ** 2) < c[2] ** 2


def _hits_box(a, b, box):
    c, hl, hw, ang = box[:2], box[2], box[3], box[4]
    rot = np.array([[np.cos(ang), np.sin(ang)], [-np.sin(ang), np.cos(ang)]])
    pa, pb = rot @ (a - c), rot @ (b - c)
    d = pb - pa
    half = np.array([hl, hw])
    t0, t1 = 0.0, 1.0
    for k in range(2):
        if abs(d[k]) > 1e-300:
            lo, hi = sorted(((-half[k] - pa[k]) / d[k], (half[k] - pa[k]) / d[k]))
            t0, t1 = max(t0, lo), min(t1, hi)
        elif abs(pa[k]) >= half[k]:
            return False
    return (t0 < t1) and hl > 0 and hw > 0


def is_visible(p, psi, p0, circles, boxes, fov, max_range):
    rel = p0 - p
    if abs(wrap_angle(np.arctan2(rel[1], rel[0]) - psi)) > 0.5 * fov or np.linalg.norm(rel) > max_range:
        return False
    return not (any(_hits_circle(p, p0, c) for c in circles) or any(_hits_box(p, p0, b) for b in boxes))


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
    dt, R, N = scenario.dt, scenario.uwb_ratio, scenario.n_agents
    T = n_steps or scenario.n_steps
    nz = {k: np.asarray(v, float) for k, v in noise._asdict().items()}
    nbr = [[j for j in range(N) if j != i] for i in range(N)]
    links = [(i, j) for i in range(N) for j in range(i + 1, N)]
    link_of = [[links.index((min(i, j), max(i, j))) for j in nbr[i]] for i in range(N)]
    M = N - 1
    ns, fp, cp, path, st = params.noise, params.filt, cl.control, cl.path, cl.stereo
    cpf = type("CP", (), {k: _f(v) for k, v in cp._asdict().items()})
    fail = np.asarray(cl.fail_time, float)
    present = fail > 0
    timeout = np.ceil(_f(cl.comm.timeout_s) / dt)
    hear = np.asarray(cl.comm.adjacency) > 0
    loss = np.broadcast_to(np.asarray(cl.comm.loss, float), (N, N))
    circles = np.asarray(cl.occluders.circles, float).reshape(-1, 3)
    boxes = np.asarray(cl.occluders.boxes, float).reshape(-1, 5)
    A = np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    qd = np.asarray(cl.dkf.q, float)

    def sig(q):
        return _f(st.sigma0) + _f(st.k_range) * float(q @ q)

    def stereo(pq, pt, psi, nzk, alive):
        q = np.full((N, 2), np.nan)
        Rq = np.broadcast_to(np.eye(2), (N, 2, 2)).copy()
        vis = np.zeros(N, bool)
        for i in range(N):
            vis[i] = alive[i] and is_visible(pq[i], psi[i], pt, circles, boxes, _f(st.fov), _f(st.max_range))
            if vis[i]:
                rel = pq[i] - pt
                q[i] = rel + sig(rel) * nzk[i]
                Rq[i] = sig(q[i]) ** 2 * np.eye(2)
        return q, Rq, vis

    # initial state
    p0, v0 = waypoint_reference(0.0, path.waypoints, _f(path.speed))
    xt = np.concatenate([p0, v0])
    ang, rad = np.asarray(cl.init_angle, float), np.asarray(cl.init_radius, float)
    pq0 = np.array([p0 + rad[i] * np.array([np.cos(ang[i]), np.sin(ang[i])]) if present[i]
                    else 1e3 * (1.0 + i) * np.array([1.0, 0.0]) for i in range(N)])
    xq = np.concatenate([pq0, np.broadcast_to(v0, (N, 2))], -1)
    psi = np.arctan2(p0[1] - pq0[:, 1], p0[0] - pq0[:, 0])
    q0, Rq0, vis0 = stereo(pq0, xt[:2], psi, nz["stereo"][0], present)
    s0 = _f(cl.rel_init_sigma)
    rel = []
    for i in range(N):
        x = np.array([np.concatenate([xq[i, :2] - xq[j, :2] + s0 * nz["rel0"][i, m], [0.0, 0.0]])
                      for m, j in enumerate(nbr[i])])
        P = np.broadcast_to(np.diag([s0 ** 2, s0 ** 2, 1.0, 1.0]), (M, 4, 4)).copy()
        rel.append(nr.NpRelState(x, P, np.full(M, np.nan), np.zeros(M)))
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
        t_new = (k + 1) * dt
        alive = present & (t_new < fail)
        xq_new = xq.copy()
        for i in range(N):
            if alive[i]:
                xq_new[i] = np.concatenate([xq[i, :2] + dt * xq[i, 2:], xq[i, 2:] + dt * (u[i] + _f(ns.accel_sigma) * nz["w"][k, i])])
            else:
                xq_new[i] = np.concatenate([xq[i, :2], [0.0, 0.0]])
        pr, vr = waypoint_reference(t_new - dt, path.waypoints, _f(path.speed))
        u0 = _f(path.kp) * (pr - xt[:2]) + _f(path.kv) * (vr - xt[2:])
        xt_new = np.concatenate([xt[:2] + dt * xt[2:], xt[2:] + dt * (u0 + _f(path.jitter) * nz["w0"][k])])
        # UWB through Algorithm 1
        raw = np.full((len(links), R), np.nan)
        for li, (a, b) in enumerate(links):
            if alive[a] and alive[b]:
                pa, pb = xq[a, :2] - xq[b, :2], xq_new[a, :2] - xq_new[b, :2]
                for r in range(R):
                    p = pa + (r + 1) / R * (pb - pa)
                    raw[li, r] = np.linalg.norm(p) + _f(ns.uwb_sigma) * nz["gauss"][k, li, r] + nz["outlier"][k, li, r]
        uwb_d, uwb_n, d_link, _ = nr.uwb_filter_period_numpy(uwb_d, uwb_n, raw, _f(params.uwb.sigma_star),
                                                             _f(params.uwb.beta), scenario.uwb_reset_after)
        d_link = np.where([alive[a] and alive[b] for a, b in links], d_link, np.nan)
        delta = xq_new[:, :2] - xq[:, :2] + _f(ns.vio_sigma) * nz["mu"][k]
        q, Rq, vis = stereo(xq_new[:, :2], xt_new[:2], psi, nz["stereo"][k + 1], alive)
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
            rel_i, _ = nr.kf_step("modified_kf", rel[i], d_link[link_of[i]], dl, u[i][None] - u_rx_i, fp, dt)
            if not alive[i]:  # a failed agent's filters keep their state (and its DKF and control use it)
                rel_i = rel[i]
            nb = {"mask": list(rx), "q": [q[j] for j in nbr[i]], "R_q": [Rq[j] for j in nbr[i]],
                  "x_prior": [priors[j][0] for j in nbr[i]], "P_prior": [priors[j][1] for j in nbr[i]],
                  "x_rel": list(rel_i.x), "P_rel": list(rel_i.P)}
            x_i, P_i, _ = nr.dkf_step_numpy("ci", dx[i], dP[i], q[i], Rq[i], u[i], nb, qd, _f(cl.dkf.epsilon), dt)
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
