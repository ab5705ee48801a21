"""Range EKF baseline on the VIO clock: the relative position moved by the VIO, corrected by each range.

Not in the paper; the usual estimator for UWB + odometry (a baseline beside the paper's
pseudo-measurement filters). State p_ij (the velocity reported is the displacement rate):

* every VIO sample: p <- p + delta (the measured relative displacement as the motion),
  P <- P + (Sigma_delta + Q_pp) dt / period;
* at a range d (planar, tag to tag): h(p) = ||p + l|| (l the lever arm), H = (p + l)' / h,
  R = sigma_range (:class:`~circumnav_jax.estimation.vio_clock_kf.EventParams`), the
  Joseph update; the gate and Huber weight on nu / sqrt(S) as in the KFs.

Same (init, step, start) API and Info as :mod:`~circumnav_jax.estimation.vio_clock_kf`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from circumnav_jax.estimation.relative_kf import STATUS_NO_PREVIOUS_RANGE, STATUS_NONFINITE_INPUT, STATUS_OK
from circumnav_jax.estimation.vio_clock_kf import (
    STATUS_GATED, EventFilter, EventInfo, EventInputs, EventParams, gaussian_loglik,
)

__all__ = ["RangeEkfState", "range_ekf"]

_H_MIN = 1e-3  # m: below, the range's direction is undefined and the update is skipped


class RangeEkfState(NamedTuple):
    """x (4,): [p, v] (m, m/s; v the last displacement rate); P (4, 4): position covariance in
    the top-left block, the displacement rate's in the bottom-right; k () periods elapsed."""

    x: jnp.ndarray
    P: jnp.ndarray
    k: jnp.ndarray


def _init(params: EventParams) -> RangeEkfState:
    rel = params.rel
    p0 = jnp.asarray(rel.p0)
    dtype = jnp.result_type(p0, jnp.asarray(rel.q))
    return RangeEkfState(x=jnp.zeros(4, dtype), P=p0.astype(dtype) * jnp.eye(4, dtype=dtype), k=jnp.zeros((), dtype))


def _start(state: RangeEkfState, p, P_pp, params: EventParams) -> RangeEkfState:
    return state._replace(x=state.x.at[:2].set(p), P=state.P.at[:2, :2].set(P_pp))


def _step(state: RangeEkfState, inputs: EventInputs, params: EventParams):
    """One VIO sample; one pair, unbatched."""
    rel = params.rel
    dtype = state.x.dtype
    dt = jnp.asarray(inputs.dt, dtype)
    s = dt / jnp.asarray(params.period, dtype)
    sig_d = jnp.asarray(rel.sigma_delta, dtype)
    q = jnp.asarray(rel.q, dtype)
    d = jnp.asarray(inputs.d, dtype)
    delta = jnp.asarray(inputs.delta, dtype)
    lever = jnp.asarray(inputs.lever, dtype)
    finite_delta = jnp.all(jnp.isfinite(delta)) & jnp.all(jnp.isfinite(lever))
    has_range = jnp.isfinite(d)
    dl = jnp.where(finite_delta, delta, state.x[2:] * dt)  # no displacement: the last rate carried on
    p = state.x[:2] + dl
    Ppp = state.P[:2, :2] + jnp.diag((sig_d + q[:2]) * s)
    v = jnp.where(finite_delta & (dt > 0), dl / jnp.where(dt > 0, dt, 1.0), state.x[2:])

    gvec = p + lever
    h = jnp.sqrt(jnp.sum(gvec * gvec))
    ok = has_range & finite_delta & (h > _H_MIN)
    Hr = gvec / jnp.where(ok, h, 1.0)
    r = jnp.asarray(params.sigma_range, dtype)
    nu = jnp.where(ok, d, 0.0) - jnp.where(ok, h, 0.0)
    PH = Ppp @ Hr
    S = Hr @ PH + r
    S_s = jnp.where(ok, S, 1.0)
    zs = jnp.abs(nu) / jnp.sqrt(S_s)
    gated = ok & (zs > params.gate)
    upd = ok & ~gated
    huber = jnp.asarray(params.huber, dtype)
    r_w = r * jnp.where(zs > huber, zs / jnp.where(zs > huber, huber, 1.0), 1.0)
    S_w = jnp.where(upd, Hr @ PH + r_w, 1.0)
    K = PH / S_w
    IKH = jnp.eye(2, dtype=dtype) - jnp.outer(K, Hr)
    P_up = IKH @ Ppp @ IKH.T + r_w * jnp.outer(K, K)
    P_up = 0.5 * (P_up + P_up.T)
    p_new = jnp.where(upd, p + K * nu, p)
    Ppp_new = jnp.where(upd, P_up, Ppp)
    P = jnp.zeros((4, 4), dtype).at[:2, :2].set(Ppp_new).at[2:, 2:].set(
        jnp.diag(sig_d) / jnp.where(dt > 0, dt * dt, 1.0))
    nis = jnp.where(upd, nu * nu / S_w, 0.0)
    status = jnp.where(~finite_delta & has_range, STATUS_NONFINITE_INPUT,
                       jnp.where(gated, STATUS_GATED, jnp.where(upd, STATUS_OK, STATUS_NO_PREVIOUS_RANGE)))
    eye = jnp.eye(3, dtype=dtype)
    info = EventInfo(innovation=jnp.stack([jnp.where(upd, nu, 0.0), 0.0 * nu, 0.0 * nu]),
                     S=eye.at[0, 0].set(S_w), nis=nis,
                     loglik=jnp.where(upd, gaussian_loglik(nis, jnp.log(S_w), 1.0), 0.0),
                     updated=upd, status=status.astype(jnp.int32))
    return RangeEkfState(x=jnp.concatenate([p_new, v]), P=P, k=state.k + s), info


def range_ekf() -> EventFilter:
    """The range EKF (module docstring), named ``"range_ekf"``."""
    return EventFilter(_init, _step, _start, "range_ekf")
