"""The RLS baseline (:mod:`~circumnav_jax.estimation.rls`) on the VIO clock, a range whenever one arrives.

theta is the relative position at the start, s_k the relative VIO displacement accumulated
since, g_k = s_k + l_k the tag offset (l_k the lever arm, as in
:mod:`~circumnav_jax.estimation.vio_clock_kf`). For the previous range d_m of the pair and
a_k = g_k - g_m, exact geometry gives the linear regression

    t_k = (d_k^2 - d_m^2) / 2 - g_m' a_k - ||a_k||^2 / 2 = theta' a_k,

for any number of VIO steps between the ranges (with one step and no lever arm it is the
t_k of :mod:`~circumnav_jax.estimation.rls`). The forgetting factor applies per period:
lambda^n for n periods since d_m. Each range is weighted by its relative variance
w = (Sigma*_0 + sigma_range (d_k^2 + d_m^2)) / Sigma*_0 (1 with sigma_range = 0: today's RLS
exactly); the gate, the Huber weight and the minimum baseline act as in the KFs. The estimate is
p_k = theta + s_k, the velocity (delta + dt^2 u) / dt.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from circumnav_jax.estimation.relative_kf import STATUS_NO_PREVIOUS_RANGE, STATUS_NONFINITE_INPUT, STATUS_OK
from circumnav_jax.estimation.rls import rls_recursion
from circumnav_jax.estimation.vio_clock_kf import (
    STATUS_GATED, STATUS_SHORT_BASELINE, EventFilter, EventInfo, EventInputs, EventParams, gaussian_loglik,
)

__all__ = ["EventRlsState", "event_rls"]


class EventRlsState(NamedTuple):
    """x (4,), P (4, 4): estimate [p, v] and the covariance reported for metrics
    (Sigma*_0 P_theta on the position, Sigma*_1,2 / dt^2 on the velocity); theta (2,),
    P_theta (2, 2) (unscaled, 1/m^2); s (2,) accumulated displacement; g_prev (2,) the tag
    offset s_m + l_m at the previous range; d_prev () (NaN: no chain); n () periods since
    d_m; k () periods elapsed."""

    x: jnp.ndarray
    P: jnp.ndarray
    theta: jnp.ndarray
    P_theta: jnp.ndarray
    s: jnp.ndarray
    g_prev: jnp.ndarray
    d_prev: jnp.ndarray
    n: jnp.ndarray
    k: jnp.ndarray


def _cov(P_theta, sig, dt):
    z = jnp.zeros((2, 2), P_theta.dtype)
    return jnp.block([[sig[0] * P_theta, z], [z, jnp.diag(sig[1:]) / (dt * dt)]])


def _init(params: EventParams) -> EventRlsState:
    rel = params.rel
    p0 = jnp.asarray(rel.rls_p0)
    dtype = jnp.result_type(p0, jnp.asarray(rel.q))
    Pt = p0.astype(dtype) * jnp.eye(2, dtype=dtype)
    sig = jnp.asarray(rel.sigma_star, dtype)
    z2 = jnp.zeros(2, dtype)
    return EventRlsState(x=jnp.zeros(4, dtype), P=_cov(Pt, sig, jnp.asarray(params.period, dtype)), theta=z2,
                         P_theta=Pt, s=z2, g_prev=z2, d_prev=jnp.full((), jnp.nan, dtype),
                         n=jnp.zeros((), dtype), k=jnp.zeros((), dtype))


def _start(state: EventRlsState, p, P_pp, params: EventParams) -> EventRlsState:
    sig0 = jnp.asarray(params.rel.sigma_star, state.x.dtype)[0]
    theta = p - state.s
    return state._replace(theta=theta, P_theta=P_pp / sig0, x=state.x.at[:2].set(p),
                          P=state.P.at[:2, :2].set(P_pp))


def _step(state: EventRlsState, inputs: EventInputs, params: EventParams):
    """One VIO sample; one pair, unbatched."""
    rel = params.rel
    dtype = state.x.dtype
    lam = jnp.asarray(rel.rls_lambda, dtype)
    sig = jnp.asarray(rel.sigma_star, dtype)
    dt = jnp.asarray(inputs.dt, dtype)
    s_per = dt / jnp.asarray(params.period, dtype)
    d = jnp.asarray(inputs.d, dtype)
    delta = jnp.asarray(inputs.delta, dtype)
    u = jnp.asarray(inputs.u_prev, dtype)
    lever = jnp.asarray(inputs.lever, dtype)
    finite_u = jnp.all(jnp.isfinite(u))
    finite_delta = jnp.all(jnp.isfinite(delta)) & finite_u & jnp.all(jnp.isfinite(lever))
    has_range = jnp.isfinite(d)
    chain = jnp.isfinite(state.d_prev)
    short = has_range & chain & ((state.n + s_per) * jnp.asarray(params.period, dtype) < params.min_baseline)
    ok = has_range & finite_delta & chain & ~short
    u_s = jnp.where(finite_u, u, 0.0)
    dl = jnp.where(finite_delta, delta, 0.0)
    d_s = jnp.where(ok, d, 1.0)
    dp_s = jnp.where(ok, state.d_prev, 1.0)

    s = jnp.where(finite_delta, state.s + dl, state.s + dt * state.x[2:])
    g = s + lever
    a = g - state.g_prev
    n = state.n + s_per
    t = 0.5 * (d_s * d_s - dp_s * dp_s) - (state.g_prev[0] * a[0] + state.g_prev[1] * a[1]) \
        - 0.5 * (a[0] * a[0] + a[1] * a[1])
    lam_n = lam ** n
    w = (sig[0] + jnp.asarray(params.sigma_range, dtype) * (d_s * d_s + dp_s * dp_s)) / sig[0]
    th, Pt = state.theta, state.P_theta
    Pphi = [Pt[0, 0] * a[0] + Pt[0, 1] * a[1], Pt[1, 0] * a[0] + Pt[1, 1] * a[1]]
    phiPphi = a[0] * Pphi[0] + a[1] * Pphi[1]
    e = t - (a[0] * th[0] + a[1] * th[1])
    zs = jnp.abs(e) / jnp.sqrt(jnp.where(ok, sig[0] * (lam_n * w + phiPphi), 1.0))
    gated = ok & (zs > params.gate)
    upd = ok & ~gated
    huber = jnp.asarray(params.huber, dtype)
    w = w * jnp.where(zs > huber, zs / jnp.where(zs > huber, huber, 1.0), 1.0)
    denom = lam_n * w + phiPphi
    th_new, Pt_new = rls_recursion(th, Pt, Pphi, e, denom, lam_n)
    theta = jnp.where(upd, th_new, th)
    P_theta = jnp.where(upd, Pt_new, Pt)
    v = jnp.where(finite_delta, (dl + dt * dt * u_s) / dt, state.x[2:] + dt * u_s)
    S = sig[0] * denom
    nis = jnp.where(upd, e * e / S, 0.0)
    point = has_range & finite_delta & ~gated & ~short  # the range taken into the chain (as in vio_clock_kf)
    new = EventRlsState(
        x=jnp.concatenate([theta + s, v]), P=_cov(P_theta, sig, dt), theta=theta, P_theta=P_theta, s=s,
        g_prev=jnp.where(point, g, state.g_prev),
        d_prev=jnp.where(point, d, jnp.where(finite_delta, state.d_prev, jnp.nan)),
        n=jnp.where(point, 0.0, n), k=state.k + s_per)
    status = jnp.where(~finite_delta & has_range, STATUS_NONFINITE_INPUT,
                       jnp.where(gated, STATUS_GATED, jnp.where(
                           upd, STATUS_OK, jnp.where(short, STATUS_SHORT_BASELINE, STATUS_NO_PREVIOUS_RANGE))))
    eye = jnp.eye(3, dtype=dtype)
    info = EventInfo(innovation=jnp.stack([jnp.where(upd, e, 0.0), 0.0 * e, 0.0 * e]),
                     S=eye.at[0, 0].set(jnp.where(upd, S, 1.0)), nis=nis,
                     loglik=jnp.where(upd, gaussian_loglik(nis, jnp.log(jnp.where(upd, S, 1.0)), 1.0), 0.0),
                     updated=upd, status=status.astype(jnp.int32))
    return new, info


def event_rls() -> EventFilter:
    """RLS (:func:`~circumnav_jax.estimation.rls.rls`) on the VIO clock (module docstring)."""
    return EventFilter(_init, _step, _start, "rls")
