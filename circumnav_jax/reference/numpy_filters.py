"""Plain NumPy reference of the relative-localization filters and Algorithm 1.

This module is the test oracle and the benchmark baseline. It is written straight from
the paper's equations with *generic* full matrices (A, B, Q, H, R, Sigma built as dense
arrays, products with ``@`` / ``np.matmul``, inverses with ``np.linalg.inv`` / ``solve``),
independently of the structured scalar algebra of :mod:`circumnav_jax.numerics.smallmat` used by
the JAX filters. It imports no JAX and keeps no module-level state.

Everything is *batched*: arrays carry a leading trial axis B and the only Python loop is
over time (and, for Algorithm 1, over the raw samples of a period). Inputs of shape
(T,) / (T, 2) (one trial) are accepted too and the outputs then have no batch axis.

Semantics are those of :mod:`circumnav_jax.estimation.relative_kf`, :mod:`circumnav_jax.estimation.rls` and
:mod:`circumnav_jax.estimation.uwb_preprocessing`:

* a non-finite range (this step's or the previous one), displacement or u_ij,k-1 means
  prediction only (eq:predictKFM); a non-finite u is replaced by 0 in the prediction;
* d_prev is always set to this step's d (NaN included), k counts every step taken;
* ``status``: 0 update ran, 1 no finite previous range, 2 non-finite input this step.

Functions:
  :func:`kf_init`, :func:`kf_step` -- classical, modified and bias-compensated KF;
  :func:`rls_init`, :func:`rls_step` -- the RLS baseline;
  :func:`run_numpy_filter` -- one filter over (B, T) inputs, vectorised over B;
  :func:`run_numpy_filter_loop_per_trial` -- the same, one trial at a time;
  :func:`uwb_sample_step_numpy`, :func:`uwb_filter_period_numpy`,
  :func:`uwb_preprocess_numpy` -- Algorithm 1.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "STATUS_OK", "STATUS_NO_PREVIOUS_RANGE", "STATUS_NONFINITE_INPUT", "NUMPY_FILTERS",
    "NpRelState", "NpRlsState", "NpInfo",
    "transition_matrices", "process_noise", "measurement_matrix", "measurement_vector",
    "measurement_covariance", "kf_predict", "kf_update_joseph", "errors_in_variables_correction",
    "kf_init", "kf_step", "rls_init", "rls_step", "run_numpy_filter",
    "run_numpy_filter_loop_per_trial", "uwb_sample_step_numpy", "uwb_filter_period_numpy",
    "uwb_preprocess_numpy",
]

STATUS_OK = 0
STATUS_NO_PREVIOUS_RANGE = 1
STATUS_NONFINITE_INPUT = 2

NUMPY_FILTERS = ("rls", "kf", "modified_kf", "bias_compensated_kf")


class NpRelState(NamedTuple):
    """x (B, 4), P (B, 4, 4), d_prev (B,), k (B,): as :class:`~circumnav_jax.estimation.relative_kf.RelState`."""

    x: np.ndarray
    P: np.ndarray
    d_prev: np.ndarray
    k: np.ndarray


class NpRlsState(NamedTuple):
    """As :class:`~circumnav_jax.estimation.rls.RlsState`, batched: x (B, 4), P (B, 4, 4), theta (B, 2),
    P_theta (B, 2, 2), s (B, 2), d_prev (B,), k (B,)."""

    x: np.ndarray
    P: np.ndarray
    theta: np.ndarray
    P_theta: np.ndarray
    s: np.ndarray
    d_prev: np.ndarray
    k: np.ndarray


class NpInfo(NamedTuple):
    """innovation (B, 3) or (B, 1); S (B, 3, 3) or (B, 1, 1); nis, updated, status (B,)."""

    innovation: np.ndarray
    S: np.ndarray
    nis: np.ndarray
    updated: np.ndarray
    status: np.ndarray


# --------------------------------------------------------------------------- helpers


def _sym(P):
    """0.5 (P + P^T) over the last two axes."""
    return 0.5 * (P + np.swapaxes(P, -1, -2))


def _mv(M, v):
    """Batched matrix-vector product M (..., n, m) @ v (..., m)."""
    return (M @ v[..., None])[..., 0]


def _dtype(params):
    return np.result_type(np.asarray(params.p0), np.asarray(params.q))


def transition_matrices(dt, dtype=np.float64):
    """A = [[I, dt I], [0, I]], B = [0; dt I] (eq:dynamic_uav, eq:relative_dynamic_uav)."""
    I2 = np.eye(2, dtype=dtype)
    Z2 = np.zeros((2, 2), dtype)
    A = np.block([[I2, dt * I2], [Z2, I2]])
    Bm = np.vstack([Z2, dt * I2])
    return A, Bm


def process_noise(params, dtype=np.float64):
    """Q_ij = diag(q) (eq:relative_dynamic_uav)."""
    return np.diag(np.asarray(params.q, dtype))


def measurement_matrix(delta, dt):
    """H = [[delta', 0_{1x2}], [0_{2x2}, dt I]] (eq:relative_measurement_uav), with the
    measured delta in place of delta* (paper Sec. V-A). delta: (B, 2) -> H: (B, 3, 4)."""
    B = delta.shape[0]
    H = np.zeros((B, 3, 4), delta.dtype)
    H[:, 0, :2] = delta
    H[:, 1, 2] = dt
    H[:, 2, 3] = dt
    return H


def measurement_vector(d, d_prev, delta, u_prev, dt, Sigma_delta=None):
    """z = [y, xi'] (eq:relative_measurement_uav).

    y = (d_k^2 - d_{k-1}^2 - ||delta||^2) / 2 (the paper's y_ij,k), or with ``Sigma_delta``
    given the bias-compensated ytilde = (d_k^2 - d_{k-1}^2 + ||delta||^2 - tr Sigma_delta) / 2;
    xi = delta + dt^2 u_ij,k-1.
    """
    dd = np.sum(delta * delta, axis=-1)
    if Sigma_delta is None:
        y = 0.5 * (d * d - d_prev * d_prev - dd)
    else:
        y = 0.5 * (d * d - d_prev * d_prev + dd - np.trace(Sigma_delta))
    xi = delta + dt * dt * u_prev
    return np.concatenate([y[:, None], xi], axis=-1)


def measurement_covariance(kind, Sigma_star, Sigma_delta, a, k, xbar, Pm, delta):
    """Sigma_ij,k (B, 3, 3) for the three KFs.

    kf: Sigma*_ij.
    modified_kf: tanh(a k) diag(pbar' Sigma_delta pbar, 0, 0) + Sigma*_ij
      (eq:relative_measurement_covariance), pbar the prior position.
    bias_compensated_kf: r = Sigma*_0 + (pbar - delta)' Sigma_delta (pbar - delta)
      + tr(Sigma_delta P^-_pp) + tr(Sigma_delta^2) / 2 in the (0, 0) entry.
    """
    B = xbar.shape[0]
    R = np.broadcast_to(Sigma_star, (B, 3, 3)).copy()
    pbar = xbar[:, :2]
    if kind == "modified_kf":
        infl = np.tanh(a * k) * np.einsum("bi,ij,bj->b", pbar, Sigma_delta, pbar)
        R[:, 0, 0] += infl
    elif kind == "bias_compensated_kf":
        m = pbar - delta
        infl = (np.einsum("bi,ij,bj->b", m, Sigma_delta, m)
                + np.trace(Sigma_delta @ Pm[:, :2, :2], axis1=-2, axis2=-1)
                + 0.5 * np.trace(Sigma_delta @ Sigma_delta))
        R[:, 0, 0] += infl
    elif kind != "kf":
        raise ValueError(f"unknown KF kind {kind!r}")
    return R


def kf_predict(x, P, u, A, Bm, Q):
    """eq:predictKFM: xbar = A xhat + B u, P^- = A P^+ A' + Q (symmetrised)."""
    xb = x @ A.T + u @ Bm.T
    Pm = _sym(A @ P @ A.T + Q)
    return xb, Pm


def kf_update_joseph(xb, Pm, z, H, R):
    """eq:correctKFM in Joseph form, symmetrised.

    S = H P^- H' + R, K = P^- H' S^-1, xhat = xbar + K (z - H xbar),
    P^+ = (I - K H) P^- (I - K H)' + K R K'.
    Returns (xhat, P^+, innovation, S).
    """
    Ht = np.swapaxes(H, -1, -2)
    S = H @ Pm @ Ht + R
    # K = P^- H' S^-1  <=>  S K' = H P^-  (S symmetric)
    K = np.swapaxes(np.linalg.solve(S, H @ Pm), -1, -2)
    innov = z - _mv(H, xb)
    xs = xb + _mv(K, innov)
    IKH = np.eye(Pm.shape[-1], dtype=Pm.dtype) - K @ H
    Ps = IKH @ Pm @ np.swapaxes(IKH, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
    return xs, _sym(Ps), innov, S


def errors_in_variables_correction(xs, Ps, delta, Sigma_delta, r):
    """Errors-in-variables correction of the bias-compensated KF, generic matrix form.

    With Lambda = P_s^-1 and E = [I_2, 0] (selects p), the corrected normal equations
    (Lambda - E' Sigma E / r) x = Lambda x_s - E' Sigma delta / r give
      P_bc = (P_s^-1 - E' Sigma_g E / r)^-1,
      x_bc = x_s + P_bc E' Sigma_g (E x_s - delta) / r,
    where Sigma_g = gamma Sigma_delta, gamma = min(1, r / (2 lambda_max(Sigma_delta P_s,pp))).
    Here P_bc is computed by inverting the corrected information matrix directly (not by
    Woodbury as in the JAX code), so the two implementations are independent.
    """
    B = xs.shape[0]
    E = np.zeros((2, 4), xs.dtype)
    E[0, 0] = E[1, 1] = 1.0
    Ppp = E @ Ps @ E.T
    lam = np.max(np.linalg.eigvals(Sigma_delta @ Ppp).real, axis=-1)
    gamma = np.minimum(1.0, r / (2.0 * np.maximum(lam, 1e-300)))
    Sg = gamma[:, None, None] * Sigma_delta
    info = np.linalg.inv(Ps) - (E.T @ Sg @ E) / r[:, None, None]
    Pbc = _sym(np.linalg.inv(info))
    g = _mv(Sg, _mv(np.broadcast_to(E, (B, 2, 4)), xs) - delta) / r[:, None]
    xbc = xs + _mv(Pbc @ E.T, g)
    return xbc, Pbc


def _masks(d, d_prev, delta, u):
    finite_u = np.all(np.isfinite(u), axis=-1)
    finite_now = np.isfinite(d) & np.all(np.isfinite(delta), axis=-1) & finite_u
    have_prev = np.isfinite(d_prev)
    status = np.where(~finite_now, STATUS_NONFINITE_INPUT,
                      np.where(have_prev, STATUS_OK, STATUS_NO_PREVIOUS_RANGE)).astype(np.int32)
    return finite_u, finite_now, have_prev, status


# --------------------------------------------------------------------------- KFs


def kf_init(params, batch: int) -> NpRelState:
    """xhat_0 = 0 (paper Sec. V-A), P_0 = p0 I, no previous range, k = 0."""
    dt_ = _dtype(params)
    p0 = np.asarray(params.p0, dt_)
    return NpRelState(
        x=np.zeros((batch, 4), dt_),
        P=np.broadcast_to(p0 * np.eye(4, dtype=dt_), (batch, 4, 4)).copy(),
        d_prev=np.full((batch,), np.nan, dt_),
        k=np.zeros((batch,), dt_),
    )


def kf_step(kind: str, state: NpRelState, d, delta, u_prev, params, dt: float):
    """One step of the classical (``kind='kf'``), modified (``'modified_kf'``) or
    bias-compensated (``'bias_compensated_kf'``) KF for B trials.

    eq:predictKFM, then (if the inputs are finite) eq:correctKFM with z, H from
    eq:relative_measurement_uav and Sigma_ij,k from :func:`measurement_covariance`; the
    bias-compensated filter uses ytilde and adds :func:`errors_in_variables_correction`.
    d: (B,), delta, u_prev: (B, 2). Returns (state, NpInfo).
    """
    dtype = state.x.dtype
    d = np.asarray(d, dtype)
    delta = np.asarray(delta, dtype)
    u = np.asarray(u_prev, dtype)
    A, Bm = transition_matrices(dt, dtype)
    Q = process_noise(params, dtype)
    Sigma_star = np.diag(np.asarray(params.sigma_star, dtype))
    Sigma_delta = np.diag(np.asarray(params.sigma_delta, dtype))
    a = np.asarray(params.a, dtype)

    finite_u, finite_now, have_prev, status = _masks(d, state.d_prev, delta, u)
    valid = finite_now & have_prev
    u_s = np.where(finite_u[:, None], u, 0.0)
    d_s = np.where(valid, d, 1.0)
    dp_s = np.where(valid, state.d_prev, 1.0)
    del_s = np.where(valid[:, None], delta, 0.0)

    xb, Pm = kf_predict(state.x, state.P, u_s, A, Bm, Q)
    k = state.k + 1.0
    compensate = kind == "bias_compensated_kf"
    z = measurement_vector(d_s, dp_s, del_s, u_s, dt, Sigma_delta if compensate else None)
    H = measurement_matrix(del_s, dt)
    R = measurement_covariance(kind, Sigma_star, Sigma_delta, a, k, xb, Pm, del_s)
    xs, Ps, innov, S = kf_update_joseph(xb, Pm, z, H, R)
    if compensate:
        xs, Ps = errors_in_variables_correction(xs, Ps, del_s, Sigma_delta, R[:, 0, 0])
    nis = np.einsum("bi,bi->b", innov, np.linalg.solve(S, innov[..., None])[..., 0])

    x_new = np.where(valid[:, None], xs, xb)
    P_new = np.where(valid[:, None, None], Ps, Pm)
    info = NpInfo(
        innovation=np.where(valid[:, None], innov, 0.0),
        S=S,
        nis=np.where(valid, nis, 0.0),
        updated=valid,
        status=status,
    )
    return NpRelState(x_new, P_new, d.copy(), k), info


# --------------------------------------------------------------------------- RLS


def _rls_cov(P_theta, sig, dt):
    """blockdiag(Sigma*_0 P_theta, diag(Sigma*_1, Sigma*_2) / dt^2) for metrics."""
    B = P_theta.shape[0]
    P = np.zeros((B, 4, 4), P_theta.dtype)
    P[:, :2, :2] = sig[0] * P_theta
    P[:, 2:, 2:] = np.diag(sig[1:]) / (dt * dt)
    return P


def rls_init(params, batch: int, dt: float) -> NpRlsState:
    """theta = 0, P_theta = rls_p0 I, s = 0, no previous range."""
    dt_ = np.result_type(np.asarray(params.rls_p0), np.asarray(params.q))
    sig = np.asarray(params.sigma_star, dt_)
    Pt = np.broadcast_to(np.asarray(params.rls_p0, dt_) * np.eye(2, dtype=dt_), (batch, 2, 2)).copy()
    return NpRlsState(
        x=np.zeros((batch, 4), dt_), P=_rls_cov(Pt, sig, dt), theta=np.zeros((batch, 2), dt_),
        P_theta=Pt, s=np.zeros((batch, 2), dt_), d_prev=np.full((batch,), np.nan, dt_),
        k=np.zeros((batch,), dt_),
    )


def rls_step(state: NpRlsState, d, delta, u_prev, params, dt: float):
    """RLS with forgetting factor lambda (:mod:`circumnav_jax.estimation.rls`), generic form.

    phi = delta_k, t = y_k - s_{k-1}' delta_k, e = t - phi' theta,
    g = P phi / (lambda + phi' P phi), theta <- theta + g e,
    P <- sym((P - g phi' P) / lambda); p_k = theta + s_k, v_k = xi_k / dt.
    Without a finite delta, s is advanced by dt v and v by dt u (prediction).
    """
    dtype = state.x.dtype
    d = np.asarray(d, dtype)
    delta = np.asarray(delta, dtype)
    u = np.asarray(u_prev, dtype)
    lam = np.asarray(params.rls_lambda, dtype)
    sig = np.asarray(params.sigma_star, dtype)
    finite_u, finite_now, have_prev, status = _masks(d, state.d_prev, delta, u)
    finite_delta = np.all(np.isfinite(delta), axis=-1)
    valid = finite_now & have_prev
    u_s = np.where(finite_u[:, None], u, 0.0)
    d_s = np.where(valid, d, 1.0)
    dp_s = np.where(valid, state.d_prev, 1.0)
    phi = np.where(finite_delta[:, None], delta, 0.0)

    y = 0.5 * (d_s * d_s - dp_s * dp_s - np.sum(phi * phi, axis=-1))
    t = y - np.sum(state.s * phi, axis=-1)
    Pt = state.P_theta
    Pphi = _mv(Pt, phi)
    denom = lam + np.sum(phi * Pphi, axis=-1)
    e = t - np.sum(phi * state.theta, axis=-1)
    g = Pphi / denom[:, None]
    th_new = state.theta + g * e[:, None]
    Pt_new = _sym((Pt - g[:, :, None] * phi[:, None, :] @ Pt) / lam)

    theta = np.where(valid[:, None], th_new, state.theta)
    P_theta = np.where(valid[:, None, None], Pt_new, Pt)
    fd = finite_delta[:, None]
    s_new = np.where(fd, state.s + phi, state.s + dt * state.x[:, 2:])
    v_new = np.where(fd, (phi + dt * dt * u_s) / dt, state.x[:, 2:] + dt * u_s)
    x_new = np.concatenate([theta + s_new, v_new], axis=-1)
    S = sig[0] * denom
    info = NpInfo(
        innovation=np.where(valid, e, 0.0)[:, None],
        S=S[:, None, None],
        nis=np.where(valid, e * e / S, 0.0),
        updated=valid,
        status=status,
    )
    new = NpRlsState(x_new, _rls_cov(P_theta, sig, dt), theta, P_theta, s_new, d.copy(), state.k + 1.0)
    return new, info


# --------------------------------------------------------------------------- runners


def _get_inputs(inputs):
    if isinstance(inputs, dict):
        d, delta, u = inputs["d"], inputs["delta"], inputs["u_prev"]
    else:
        d, delta, u = inputs.d, inputs.delta, inputs.u_prev
    return np.asarray(d), np.asarray(delta), np.asarray(u)


def run_numpy_filter(name: str, params, inputs, dt: float = 0.1) -> dict:
    """Run one filter over B trials at once (loop over time only).

    Args:
      name: ``rls``, ``kf``, ``modified_kf`` or ``bias_compensated_kf``.
      params: a RelFilterParams (or anything with its fields), shared by the trials.
      inputs: RelInputs-like (attributes or dict keys d, delta, u_prev) with shapes
        d (B, T), delta (B, T, 2), u_prev (B, T, 2); or (T,), (T, 2), (T, 2) for one trial.
      dt: filter period.
    Returns:
      dict with x (B, T, 4), P (B, T, 4, 4) (posteriors after each step), innovation,
      S, nis (B, T), updated (B, T), status (B, T), and ``final`` (the last state).
    """
    if name not in NUMPY_FILTERS:
        raise ValueError(f"unknown relative filter {name!r}; choose from {list(NUMPY_FILTERS)}")
    d, delta, u = _get_inputs(inputs)
    single = d.ndim == 1
    if single:
        d, delta, u = d[None], delta[None], u[None]
    B, T = d.shape
    if name == "rls":
        state = rls_init(params, B, dt)
        step = lambda s, dk, dl, uk: rls_step(s, dk, dl, uk, params, dt)  # noqa: E731
    else:
        state = kf_init(params, B)
        step = lambda s, dk, dl, uk: kf_step(name, s, dk, dl, uk, params, dt)  # noqa: E731
    xs, Ps, innovs, Ss, nis, upd, stat = [], [], [], [], [], [], []
    for t in range(T):
        state, info = step(state, d[:, t], delta[:, t], u[:, t])
        xs.append(state.x)
        Ps.append(state.P)
        innovs.append(info.innovation)
        Ss.append(info.S)
        nis.append(info.nis)
        upd.append(info.updated)
        stat.append(info.status)
    out = {
        "x": np.stack(xs, 1), "P": np.stack(Ps, 1), "innovation": np.stack(innovs, 1),
        "S": np.stack(Ss, 1), "nis": np.stack(nis, 1), "updated": np.stack(upd, 1),
        "status": np.stack(stat, 1),
    }
    if single:
        out = {k: v[0] for k, v in out.items()}
        state = type(state)(*[v[0] for v in state])
    out["final"] = state
    return out


def run_numpy_filter_loop_per_trial(name: str, params, inputs, dt: float = 0.1) -> dict:
    """Same as :func:`run_numpy_filter` but one trial at a time (a Python loop over B):
    the literal loop-per-trial baseline. Returns the same dict (``final`` is a list)."""
    d, delta, u = _get_inputs(inputs)
    outs = [run_numpy_filter(name, params, {"d": d[b:b + 1], "delta": delta[b:b + 1],
                                            "u_prev": u[b:b + 1]}, dt)
            for b in range(d.shape[0])]
    res = {k: np.concatenate([o[k] for o in outs], 0) for k in outs[0] if k != "final"}
    res["final"] = [o["final"] for o in outs]
    return res


# --------------------------------------------------------------------------- Algorithm 1


def uwb_sample_step_numpy(d, n_rejected, d_raw, sigma_star, beta, reset_after: int):
    """Lines 3-5 of Algorithm 1 for B links at once, plus reset and missing handling.

    if |d_raw - d_prev| <= 3 sigma*: d = beta d_prev + (1 - beta) d_raw (Line 4),
    else d = d_prev (Line 5); the first finite sample is taken as is; after
    ``reset_after`` consecutive rejections d is reset to the raw sample; a non-finite raw
    sample is skipped (held value, rejection count unchanged).
    Returns (d, n_rejected, accepted, rejected, reset, missing), all (B,).
    """
    d = np.asarray(d)
    if d.dtype.kind != "f":
        d = d.astype(np.float64)
    d_raw = np.asarray(d_raw, d.dtype)
    finite = np.isfinite(d_raw)
    first = ~np.isfinite(d)
    raw_s = np.where(finite, d_raw, 0.0)
    prev_s = np.where(first, raw_s, d)
    gate = np.abs(raw_s - prev_s) <= 3.0 * sigma_star
    ewm = beta * prev_s + (1.0 - beta) * raw_s
    accept = finite & (gate | first)
    reject = finite & ~accept
    n_rej = np.where(reject, n_rejected + 1, np.where(accept, 0, n_rejected))
    reset = reject & (n_rej >= reset_after)
    d_new = np.where(accept, np.where(first, raw_s, ewm), d)
    d_new = np.where(reset, raw_s, d_new)
    n_rej = np.where(reset, 0, n_rej).astype(np.int32)
    return d_new, n_rej, accept, reject, reset, ~finite


def uwb_filter_period_numpy(d, n_rejected, d_raw, sigma_star, beta, reset_after: int):
    """All raw samples of one filter period (last axis of ``d_raw``, shape (B, R)), then
    downsample (Lines 6-7: d_ij,k is the kept value after the period's last sample).

    Returns (d, n_rejected, d_k, info) with info a dict of per-link counts accepted,
    rejected, resets, missing (B,).
    """
    d_raw = np.asarray(d_raw)
    d = np.asarray(d, d_raw.dtype if d_raw.dtype.kind == "f" else np.float64)
    n_rejected = np.asarray(n_rejected, np.int32)
    counts = {k: np.zeros(d.shape, np.int32) for k in ("accepted", "rejected", "resets", "missing")}
    for n in range(d_raw.shape[-1]):
        d, n_rejected, acc, rej, res, mis = uwb_sample_step_numpy(
            d, n_rejected, d_raw[..., n], sigma_star, beta, reset_after)
        counts["accepted"] += acc
        counts["rejected"] += rej
        counts["resets"] += res
        counts["missing"] += mis
    return d, n_rejected, d.copy(), counts


def uwb_preprocess_numpy(d_raw, sigma_star, beta, reset_after: int):
    """Algorithm 1 over a whole run: raw samples (B, T, R) -> ranges d_ij,k (B, T),
    starting from no previous value (NaN)."""
    d_raw = np.asarray(d_raw, np.float64)
    B, T, _ = d_raw.shape
    d = np.full((B,), np.nan)
    n_rej = np.zeros((B,), np.int32)
    out = np.empty((B, T))
    for t in range(T):
        d, n_rej, out[:, t], _ = uwb_filter_period_numpy(d, n_rej, d_raw[:, t], sigma_star, beta,
                                                         reset_after)
    return out


# ---------------------------------------------------------------------------------------
# Event-triggered DKF (paper Sec. IV-B), one agent, one step, loops over neighbours.
# ---------------------------------------------------------------------------------------

def dkf_step_numpy(mode: str, x, P, q_own, R_own, u_prev, nb: dict, q_diag, epsilon, dt: float = 0.1):
    """eq:predictDKF, eq:measrement_model_target and eq:updateDKF written out per neighbour.

    ``nb`` holds lists (or arrays with a leading neighbour axis) ``mask, q, R_q, x_prior,
    P_prior, x_rel, P_rel`` as in :class:`circumnav_jax.estimation.event_triggered_dkf.DkfNeighbours`.
    ``mode`` is "event", "always", "local" or "ci" (same meaning as the JAX filter).
    Returns (x, P, mode_code) with mode codes 0 direct, 1 indirect, 2 consensus only, 3 predict only.
    """
    A = np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    C = np.hstack([np.eye(2), np.zeros((2, 2))])
    u = np.asarray(u_prev, float) if np.all(np.isfinite(u_prev)) else np.zeros(2)
    xb = A @ np.asarray(x, float) + np.concatenate([np.zeros(2), dt * u])
    Pm = A @ np.asarray(P, float) @ A.T + np.diag(q_diag)
    Pm = 0.5 * (Pm + Pm.T)

    neighbours = []
    if mode != "local":
        for j in range(len(nb["mask"])):
            fields = [np.asarray(nb[k][j], float) for k in ("x_prior", "P_prior", "x_rel", "P_rel")]
            if nb["mask"][j] and all(np.all(np.isfinite(f)) for f in fields):
                neighbours.append(dict(q=np.asarray(nb["q"][j], float), R=np.asarray(nb["R_q"][j], float),
                                       x_prior=fields[0], P_prior=fields[1], x_rel=fields[2], P_rel=fields[3]))
    seeing = [n for n in neighbours if np.all(np.isfinite(n["q"]))]
    own = bool(np.all(np.isfinite(q_own)))

    # measurement (eq:direct_measure, eq:indirect_measure, eq:measrement_model_target)
    meas = []  # list of (z, R) fused as independent measurements
    code = 0
    if mode == "always":
        if own:
            meas.append((np.asarray(q_own, float), np.asarray(R_own, float)))
        meas += [(n["q"] + n["x_rel"][:2], n["R"] + n["P_rel"][:2, :2]) for n in seeing]
        code = 0 if own else 1
    elif own:
        meas.append((np.asarray(q_own, float), np.asarray(R_own, float)))
    elif seeing and mode in ("event", "ci"):
        m = len(seeing)
        z = sum(n["q"] + n["x_rel"][:2] for n in seeing) / m
        R = sum(n["R"] + n["P_rel"][:2, :2] for n in seeing) / m ** 2
        meas.append((z, R))
        code = 1
    if not meas:
        code = 2 if neighbours else 3
        if not neighbours:
            return xb, Pm, code

    info_mat = np.linalg.inv(Pm) + sum(C.T @ np.linalg.inv(R) @ C for _, R in meas)
    info_corr = sum(C.T @ np.linalg.inv(R) @ (z - C @ xb) for z, R in meas) if meas else np.zeros(4)
    indirect = [(n["x_prior"] + n["x_rel"], n["P_prior"] + n["P_rel"]) for n in neighbours]
    if mode == "ci":
        if meas and not own:  # the indirect measurement: covariance intersection with the prior
            (z, R), = meas
            w = np.trace(Pm[:2, :2]) / (np.trace(Pm[:2, :2]) + np.trace(R))
            Rw = np.linalg.inv(R) * w
            Pu = np.linalg.inv((1 - w) * np.linalg.inv(Pm) + C.T @ Rw @ C)
            Pu = 0.5 * (Pu + Pu.T)
            xu = xb + Pu @ C.T @ Rw @ (z - C @ xb)
        else:
            Pu = np.linalg.inv(info_mat)
            Pu = 0.5 * (Pu + Pu.T)
            xu = xb + Pu @ info_corr
        parts = [(xu, Pu)] + indirect
        w = np.array([1.0 / np.trace(Pk) for _, Pk in parts])
        w = w / w.sum()
        Pn = np.linalg.inv(sum(wk * np.linalg.inv(Pk) for wk, (_, Pk) in zip(w, parts)))
        Pn = 0.5 * (Pn + Pn.T)
        xn = Pn @ sum(wk * np.linalg.inv(Pk) @ xk for wk, (xk, Pk) in zip(w, parts))
        return xn, Pn, code
    # eq:updateDKF
    Pn = np.linalg.inv(info_mat + sum(np.linalg.inv(Pj) for _, Pj in indirect))
    Pn = 0.5 * (Pn + Pn.T)
    consensus = sum(np.linalg.inv(Pj) @ (xj - xb) for xj, Pj in indirect) if indirect else np.zeros(4)
    xn = xb + Pn @ info_corr + epsilon * Pn @ consensus
    return xn, Pn, code
