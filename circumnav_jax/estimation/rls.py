"""Recursive-least-squares relative localization baseline (Nguyen et al., T-RO 2020).

The paper compares against RLS (Table I). With globally aligned frames, the range
recursion d_k^2 = ||p_{k-1} + delta*_k||^2 gives the paper's pseudo-measurement

    y_k = (d_k^2 - d_{k-1}^2 - ||delta_k||^2) / 2 = p_{k-1}' delta_k.

Writing p_{k-1} = theta + s_{k-1}, with s_k = sum_{m<=k} delta_m the accumulated relative
VIO displacement, turns this into a linear regression of t_k = y_k - s_{k-1}' delta_k on
the regressor phi_k = delta_k with a constant parameter theta (the initial relative
position in the odometry frames). A forgetting factor lambda lets theta follow the slow
random walk that VIO noise adds to s. The estimate is p_k = theta + s_k; the velocity is
read from xi_k = delta_k + dt^2 u_{k-1} = dt v_k.

State and Info follow the KF filters (x, P are the estimate and a covariance for metrics:
Sigma*_0 P_theta for the position, Sigma*_1,2 / dt^2 for the velocity).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from circumnav_jax.estimation.relative_kf import (
    STATUS_NO_PREVIOUS_RANGE, STATUS_NONFINITE_INPUT, STATUS_OK, RelativeFilter, RelInfo, RelInputs,
)
from circumnav_jax.estimation.relative_kf import _LOG_2PI, RelFilterParams

__all__ = ["RlsState", "rls", "rls_recursion"]


class RlsState(NamedTuple):
    """x, P: current estimate [p, v] and covariance (4,), (4, 4); theta, P_theta: RLS
    parameter and its (unscaled) covariance; s: accumulated delta; d_prev; k.

    Attributes (one pair; vmap for batches):
      x: (4,) estimate [p_ij, v_ij] = [theta + s, xi / dt] (m, m, m/s, m/s).
      P: (4, 4) covariance reported for metrics, blockdiag(Sigma*_0 P_theta, diag(Sigma*_1,2) / dt^2).
      theta: (2,) RLS parameter, the initial relative position in the odometry frames (m).
      P_theta: (2, 2) its unscaled covariance (1/m^2).
      s: (2,) accumulated relative displacement s_k = sum_{m<=k} delta_m (m).
      d_prev: () previous range d_{k-1} (m; NaN before the first).
      k: () steps taken (float).
    """

    x: jnp.ndarray
    P: jnp.ndarray
    theta: jnp.ndarray
    P_theta: jnp.ndarray
    s: jnp.ndarray
    d_prev: jnp.ndarray
    k: jnp.ndarray


def rls(dt: float = 0.1) -> RelativeFilter:
    """RLS with forgetting factor ``params.rls_lambda`` and P_theta,0 = rls_p0 I.

    Update (phi = delta_k, t = y_k - s_{k-1}' delta_k):
      e = t - phi' theta, g = P phi / (lambda + phi' P phi),
      theta <- theta + g e, P <- (P - g phi' P) / lambda (symmetrised).

    Args:
      dt: filter period (s), a Python float (static).
    Returns:
      :class:`RelativeFilter` named ``"rls"`` (no ``flat`` form): init(params) -> :class:`RlsState`,
      step(state, inputs, params) -> (:class:`RlsState`, :class:`RelInfo` with innovation
      (1,) and S (1, 1)) for one unbatched pair.
    """

    def init(params: RelFilterParams) -> RlsState:
        """theta = 0, P_theta = rls_p0 I, s = 0, no previous range.

        Args:
          params: :class:`RelFilterParams`; reads rls_p0 (), sigma_star (3,) and q's dtype.
        Returns:
          :class:`RlsState` of one pair (x (4,), P (4, 4), theta (2,), P_theta (2, 2), s (2,),
          d_prev () NaN, k () 0).
        """
        p0 = jnp.asarray(params.rls_p0)
        dtype = jnp.result_type(p0, jnp.asarray(params.q))
        P_theta = p0.astype(dtype) * jnp.eye(2, dtype=dtype)
        sig = jnp.asarray(params.sigma_star, dtype)
        return RlsState(
            x=jnp.zeros(4, dtype),
            P=_cov(P_theta, sig, dt),
            theta=jnp.zeros(2, dtype),
            P_theta=P_theta,
            s=jnp.zeros(2, dtype),
            d_prev=jnp.full((), jnp.nan, dtype),
            k=jnp.zeros((), dtype),
        )

    def step(state: RlsState, inputs: RelInputs, params: RelFilterParams):
        """One RLS step; unbatched only (finiteness is tested with ``jnp.all`` over each input).

        Args:
          state: :class:`RlsState` of step k-1.
          inputs: :class:`RelInputs` of step k: d () m, delta (2,) m, u_prev (2,) m/s^2.
          params: :class:`RelFilterParams`; reads rls_lambda () and sigma_star (3,).
        Returns:
          (:class:`RlsState` of step k; :class:`RelInfo` with innovation (1,) e (m^2), S (1, 1)
          = Sigma*_0 (lambda + phi' P phi), nis (), updated (), status ()).
        """
        dtype = state.x.dtype
        lam = jnp.asarray(params.rls_lambda, dtype)
        sig = jnp.asarray(params.sigma_star, dtype)
        d = jnp.asarray(inputs.d, dtype)
        delta = jnp.asarray(inputs.delta, dtype)
        u = jnp.asarray(inputs.u_prev, dtype)
        finite_u = jnp.all(jnp.isfinite(u))
        finite_delta = jnp.all(jnp.isfinite(delta))
        finite_now = jnp.isfinite(d) & finite_delta & finite_u
        have_prev = jnp.isfinite(state.d_prev)
        valid = finite_now & have_prev
        u_s = jnp.where(finite_u, u, 0.0)
        d_s = jnp.where(valid, d, 1.0)
        dp_s = jnp.where(valid, state.d_prev, 1.0)
        del_s = jnp.where(finite_delta, delta, 0.0)

        y = 0.5 * (d_s * d_s - dp_s * dp_s - (del_s[0] ** 2 + del_s[1] ** 2))
        t = y - (state.s[0] * del_s[0] + state.s[1] * del_s[1])
        th, Pt = state.theta, state.P_theta
        Pphi = [Pt[0, 0] * del_s[0] + Pt[0, 1] * del_s[1], Pt[1, 0] * del_s[0] + Pt[1, 1] * del_s[1]]
        phiPphi = del_s[0] * Pphi[0] + del_s[1] * Pphi[1]
        denom = lam + phiPphi
        e = t - (del_s[0] * th[0] + del_s[1] * th[1])
        th_new, Pt_new = rls_recursion(th, Pt, Pphi, e, denom, lam)

        theta = jnp.where(valid, th_new, th)
        P_theta = jnp.where(valid, Pt_new, Pt)
        # without a finite delta the displacement is predicted from the last velocity
        s_new = jnp.where(finite_delta, state.s + del_s, state.s + dt * state.x[2:])
        v_new = jnp.where(finite_delta, (del_s + dt * dt * u_s) / dt, state.x[2:] + dt * u_s)
        x_new = jnp.concatenate([theta + s_new, v_new])
        status = jnp.where(
            ~finite_now, STATUS_NONFINITE_INPUT, jnp.where(have_prev, STATUS_OK, STATUS_NO_PREVIOUS_RANGE)
        ).astype(jnp.int32)
        S = sig[0] * denom
        new_state = RlsState(x=x_new, P=_cov(P_theta, sig, dt), theta=theta, P_theta=P_theta,
                             s=s_new, d_prev=d, k=state.k + 1.0)
        info = RelInfo(
            innovation=jnp.where(valid, e, 0.0)[None],
            S=S[None, None],
            nis=jnp.where(valid, e * e / S, 0.0),
            updated=valid,
            status=status,
            loglik=jnp.where(valid, -0.5 * (e * e / S + jnp.log(jnp.where(valid, S, 1.0)) + _LOG_2PI), 0.0),
        )
        return new_state, info

    return RelativeFilter(init, step, "rls")


def rls_recursion(th, Pt, Pphi, e, denom, lam):
    """One RLS recursion: g = P phi / denom, theta + g e, (P - g phi' P) / lam (symmetrised).

    Args: th (2,), Pt (2, 2), Pphi: 2 leaves P phi, e () the residual, denom () lambda w + phi' P phi,
    lam () the forgetting factor. Returns (theta (2,), P_theta (2, 2))."""
    g = [Pphi[0] / denom, Pphi[1] / denom]
    th_new = jnp.stack([th[0] + g[0] * e, th[1] + g[1] * e])
    p00 = (Pt[0, 0] - g[0] * Pphi[0]) / lam
    p01 = (Pt[0, 1] - 0.5 * (g[0] * Pphi[1] + g[1] * Pphi[0])) / lam
    p11 = (Pt[1, 1] - g[1] * Pphi[1]) / lam
    return th_new, jnp.stack([jnp.stack([p00, p01]), jnp.stack([p01, p11])])


def _cov(P_theta, sig, dt):
    """Covariance reported for metrics: blockdiag(Sigma*_0 P_theta, diag(Sigma*_1,2) / dt^2).

    Args:
      P_theta: (2, 2) RLS covariance (1/m^2); sig: (3,) Sigma* diagonal (m^4, m^2, m^2);
      dt: filter period (s).
    Returns:
      (4, 4) covariance of [p, v] (m^2, m^2/s^2 blocks).
    """
    z = jnp.zeros((2, 2), P_theta.dtype)
    return jnp.block([[sig[0] * P_theta, z], [z, jnp.diag(sig[1:]) / (dt * dt)]])
