"""The relative-localization KFs on the VIO clock, taking a UWB range whenever one arrives.

The filters of :mod:`~circumnav_jax.estimation.relative_kf` assume one range and one VIO
displacement every period (the paper's Delta t). On a real drone the VIO comes at its own
rate and a range of a given tag pair arrives when it arrives (MILUV: 0.13-9.4 s apart).
These filters step once per VIO sample (any dt) and take a range at any step, or none:

* every step: eq:predictKFM with that step's dt, Q scaled by dt / ``period`` (the per-period
  Q of :class:`~circumnav_jax.estimation.relative_kf.RelFilterParams` as a rate), and,
  once the filter has had a range, the velocity rows xi = delta + dt^2 u = dt v of
  eq:relative_measurement_uav (Sigma*_1,2 scaled by dt / period);
* at a range d_k, with the previous range d_m of the pair (m < k any number of steps
  back): the y row from the tag displacement accumulated since d_m,
  a_k = sum_{m<s<=k} delta_s + l_k - l_m (l: the planar lever arm of the two tags, tag on i
  minus tag on j, rotated to the common frame by the attitudes: the range is
  ||p + l||, not ||p||). Exact geometry gives

      p_k' a_k = (d_k^2 - d_m^2 + ||a_k||^2) / 2 - l_k' a_k,

  H = [a_k', 0, 0]. The classical and modified KFs keep the paper's y, which measures the
  position one step before the range (y = p_{k-1}' delta_k, used as p_k' delta_k; DESIGN
  pitfall 1): here z = p_k' a_k - delta_k' a_k, the same one-VIO-step lag whatever the
  range rate (the lag of the literal (d_k^2 - d_m^2 - ||a||^2)/2 would grow to ||a||^2,
  metres squared between sparse ranges). The bias-compensated KF uses p_k' a_k minus
  tr(Sigma_delta n)/2 (its y; n = periods since d_m). Sigma_delta enters every filter as
  n Sigma_delta, the noise of a displacement summed over n periods.
* R of the y row: Sigma*_0 + sigma_range (d_k^2 + d_m^2) (the variance of
  (d_k^2 - d_m^2)/2 for independent range errors of variance sigma_range; 0 = the paper's
  constant Sigma*_0), plus the modified KF's tanh(a k) inflation or the bias-compensated
  KF's variance (eq:relative_measurement_covariance, :func:`~circumnav_jax.estimation.relative_kf.bias_compensated_kf`).
* robust update (long-tailed UWB errors): the y row's innovation nu is normalised by its
  prior standard deviation; beyond ``gate`` the row is rejected (flagged in
  ``Info.status``), beyond ``huber`` its variance is inflated by |nu| / (huber sqrt S)
  (Huber's weight). Both infinite by default.
* minimum baseline: a pseudo-measurement from two ranges dt apart carries information
  ~ (v dt)^2 / Var(y) along the motion, so at dense rates (10 Hz) the differences of
  consecutive ranges say almost nothing while their errors pile up; a range less than
  ``min_baseline`` seconds after the last range taken is skipped (0 by default: every range).

With a range at every step of a fixed dt = period and no lever arms this is exactly the
filter of :mod:`~circumnav_jax.estimation.relative_kf` (same predict and Joseph update;
tests/estimation/test_vio_clock.py), except that the classical KF's y is rounded
differently (the same value, 1e-12 relative).

Non-finite inputs: a NaN range is no range (the pair's chain of ranges goes on); a
non-finite delta, u or lever arm skips this step's measurement rows (u -> 0 in the
prediction) and breaks the chain (the next range starts a new one). A gated range is not
taken into the chain either: the next range pairs with the last one taken.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp
import numpy as np

from circumnav_jax.estimation.relative_kf import STATUS_NO_PREVIOUS_RANGE, STATUS_NONFINITE_INPUT, STATUS_OK, RelFilterParams
from circumnav_jax.estimation.relative_kf_equations import joseph_update, predict
from circumnav_jax.numerics import adjoint, smallmat

__all__ = ["STATUS_GATED", "STATUS_SHORT_BASELINE", "EventParams", "EventInputs", "EventState", "EventInfo", "EventFilter",
           "event_kf", "event_modified_kf", "event_bias_compensated_kf", "gaussian_loglik"]

STATUS_GATED = 3
"""The range's innovation was beyond the gate: the y row was rejected (the velocity rows ran)."""

STATUS_SHORT_BASELINE = 4
"""The range came less than ``min_baseline`` after the last range taken: not used (the chain goes on)."""

_LOG_2PI = float(np.log(2.0 * np.pi))


class EventParams(NamedTuple):
    """What the VIO-clock filters assume.

    Attributes:
      rel: :class:`~circumnav_jax.estimation.relative_kf.RelFilterParams`, its noises per
        ``period`` (Q, Sigma*_1,2 and Sigma_delta are scaled by dt / period each step).
      sigma_range: () variance of one range error (m^2): the y row's variance grows by
        sigma_range (d_k^2 + d_m^2); 0 keeps the paper's constant Sigma*_0.
      gate: () innovation gate of the range update, in prior standard deviations (inf: none).
      huber: () Huber threshold of the range update, in prior standard deviations (inf: none).
      period: () the period (s) the per-step noises of ``rel`` are given for.
      init_p0: () initial position variance (m^2) when a filter is started from a given
        position (:mod:`~circumnav_jax.estimation.range_initialisation` passes its own).
      min_baseline: () seconds: a range sooner after the last range taken is skipped (module
        docstring; the KFs and RLS; 0: none).
    """

    rel: RelFilterParams = RelFilterParams()
    sigma_range: float | np.ndarray = 0.0
    gate: float | np.ndarray = np.inf
    huber: float | np.ndarray = np.inf
    period: float | np.ndarray = 0.1
    init_p0: float | np.ndarray = 1.0
    min_baseline: float | np.ndarray = 0.0


class EventInputs(NamedTuple):
    """One VIO sample of a pair (a time sequence or batch adds leading axes).

    Attributes:
      d: () planar tag-to-tag range (m) if one arrived at this sample, NaN otherwise.
      delta: (2,) relative VIO displacement delta_ij over this sample (m).
      u_prev: (2,) relative control u_ij over the sample (m/s^2; 0 when unknown).
      dt: () length of the sample (s).
      lever: (2,) planar lever arm l_ij of the ranging tags at this sample (m; 0: centre ranges).
    """

    d: jnp.ndarray
    delta: jnp.ndarray
    u_prev: jnp.ndarray
    dt: jnp.ndarray
    lever: jnp.ndarray


class EventState(NamedTuple):
    """Carried state of one pair.

    Attributes:
      x: (4,) posterior [p_ij, v_ij] (m, m/s). P: (4, 4) its covariance.
      d_prev: () the previous range d_m (m; NaN: no chain yet).
      k: () periods elapsed (the k of tanh(a k)).
      acc: (2,) relative displacement accumulated since d_m (m). n: () periods since d_m.
      lever_prev: (2,) the lever arm at d_m (m).
    """

    x: jnp.ndarray
    P: jnp.ndarray
    d_prev: jnp.ndarray
    k: jnp.ndarray
    acc: jnp.ndarray
    n: jnp.ndarray
    lever_prev: jnp.ndarray


class EventInfo(NamedTuple):
    """Per-step diagnostics.

    Attributes:
      innovation: (3,) [y row, xi rows] (0 for rows that did not run).
      S: (3, 3) innovation covariance (identity rows/columns for rows that did not run).
      nis: () innovation' S^-1 innovation over the rows that ran.
      loglik: () log N(innovation; 0, S) over the rows that ran (0 when none ran): the
        per-step term of the marginal likelihood the noise fit maximises.
      updated: () bool, the range (y row) update ran.
      status: () int32: STATUS_OK, STATUS_NO_PREVIOUS_RANGE (no range or no chain),
        STATUS_NONFINITE_INPUT, STATUS_GATED.
    """

    innovation: jnp.ndarray
    S: jnp.ndarray
    nis: jnp.ndarray
    loglik: jnp.ndarray
    updated: jnp.ndarray
    status: jnp.ndarray


class EventFilter(NamedTuple):
    """init(params) -> state; step(state, inputs, params) -> (state, info);
    start(state, p, P_pp, params) -> state started at position p with covariance P_pp
    (the hand-over from :mod:`~circumnav_jax.estimation.range_initialisation`)."""

    init: Callable
    step: Callable
    start: Callable
    name: str


def gaussian_loglik(nis, logdet, rows):
    """-(nis + log det S + rows log 2 pi) / 2."""
    return -0.5 * (nis + logdet + rows * _LOG_2PI)


def _init(params: EventParams) -> EventState:
    """xhat_0 = 0, P_0 = p0 I (the paper's start), no range yet."""
    rel = params.rel
    p0 = jnp.asarray(rel.p0)
    dtype = jnp.result_type(p0, jnp.asarray(rel.q))
    z2 = jnp.zeros(2, dtype)
    return EventState(x=jnp.zeros(4, dtype), P=p0.astype(dtype) * jnp.eye(4, dtype=dtype),
                      d_prev=jnp.full((), jnp.nan, dtype), k=jnp.zeros((), dtype), acc=z2, n=jnp.zeros((), dtype),
                      lever_prev=z2)


def _start(state: EventState, p, P_pp, params: EventParams) -> EventState:
    """Position p (2,) with covariance P_pp (2, 2); the velocity and its covariance as they were."""
    x = state.x.at[:2].set(p)
    P = state.P.at[:2, :2].set(P_pp).at[:2, 2:].set(0.0).at[2:, :2].set(0.0)
    return state._replace(x=x, P=P)


def _eiv_correction_array(x, P, a, sig_d, r0):
    """The errors-in-variables step of the bias-compensated KF
    (:func:`~circumnav_jax.estimation.relative_kf_equations._errors_in_variables_correction`, the same
    correction in its Woodbury form; that one runs it as two scalar rows) on arrays: x (4,),
    P (4, 4), a (2,), sig_d (2,) diagonal, r0 (). Its reverse mode is an order of magnitude
    cheaper than that of the scalar-leaf form (the noise fit differentiates it)."""
    Ppp = P[:2, :2]
    SP = sig_d[:, None] * Ppp
    tr = SP[0, 0] + SP[1, 1]
    det = SP[0, 0] * SP[1, 1] - SP[0, 1] * SP[1, 0]
    disc = tr * tr - 4.0 * det
    pos = disc > 0
    lam = 0.5 * (tr + jnp.where(pos, jnp.sqrt(jnp.where(pos, disc, 1.0)), 0.0))
    damp = 2.0 * lam > r0
    gamma = jnp.where(damp, r0 / (2.0 * jnp.where(damp, lam, 1.0)), 1.0)
    sg = gamma * sig_d
    Aw = r0 * jnp.eye(2, dtype=P.dtype) - sg[:, None] * Ppp
    det_a = Aw[0, 0] * Aw[1, 1] - Aw[0, 1] * Aw[1, 0]
    Ai = jnp.stack([jnp.stack([Aw[1, 1], -Aw[0, 1]]), jnp.stack([-Aw[1, 0], Aw[0, 0]])]) / det_a
    W = Ai * sg[None, :]
    W = 0.5 * (W + W.T)
    C = P[:, :2]
    Pbc = P + C @ W @ C.T
    Pbc = 0.5 * (Pbc + Pbc.T)
    g = sg * (x[:2] - a) / r0
    return x + Pbc[:, :2] @ g, Pbc


def _make(inflate: bool, compensate: bool, paper_lag: bool, name: str) -> EventFilter:
    def step(state: EventState, inputs: EventInputs, params: EventParams):
        """One VIO sample (module docstring); one pair, unbatched (vmap for batches)."""
        rel = params.rel
        dtype = state.x.dtype
        q = jnp.asarray(rel.q, dtype)
        sig = jnp.asarray(rel.sigma_star, dtype)
        dt = jnp.asarray(inputs.dt, dtype)
        s = dt / jnp.asarray(params.period, dtype)
        sig_d = jnp.asarray(rel.sigma_delta, dtype) * (state.n + s)
        d = jnp.asarray(inputs.d, dtype)
        delta = jnp.asarray(inputs.delta, dtype)
        u = jnp.asarray(inputs.u_prev, dtype)
        lever = jnp.asarray(inputs.lever, dtype)

        finite_u = jnp.all(jnp.isfinite(u))
        finite_delta = jnp.all(jnp.isfinite(delta)) & finite_u & jnp.all(jnp.isfinite(lever))
        has_range = jnp.isfinite(d)
        chain = jnp.isfinite(state.d_prev)
        xi_rows = finite_delta & chain
        short = has_range & chain & ((state.n + s) * jnp.asarray(params.period, dtype) < params.min_baseline)
        y_ok = has_range & finite_delta & chain & ~short
        u_s = jnp.where(finite_u, u, 0.0)
        dl = jnp.where(finite_delta, delta, 0.0)
        d_s = jnp.where(y_ok, d, 1.0)
        dp_s = jnp.where(y_ok, state.d_prev, 1.0)

        x = [state.x[i] for i in range(4)]
        P = smallmat.to_lists(state.P)
        # reverse mode (the noise fit): cotangent barriers as in the fixed-rate filters (numerics.adjoint)
        one_rt = adjoint.runtime_one(q)
        xb, Pm = adjoint.barrier(predict(x, P, [u_s[0], u_s[1]], [q[i] * s for i in range(4)], dt), one_rt)

        acc = state.acc + dl
        a = acc + lever - state.lever_prev  # tag displacement since d_m
        aa = a[0] * a[0] + a[1] * a[1]
        exact = 0.5 * (d_s * d_s - dp_s * dp_s + aa) - (lever[0] * a[0] + lever[1] * a[1])  # = p_k' a
        if compensate:
            y = exact - 0.5 * (sig_d[0] + sig_d[1])
        elif paper_lag:
            y = exact - (dl[0] * a[0] + dl[1] * a[1])
        else:
            y = exact
        r0 = sig[0] + jnp.asarray(params.sigma_range, dtype) * (d_s * d_s + dp_s * dp_s)
        if inflate:
            r0 = r0 + jnp.tanh(rel.a * (state.k + s)) * (sig_d[0] * xb[0] * xb[0] + sig_d[1] * xb[1] * xb[1])
        if compensate:
            m0, m1 = xb[0] - a[0], xb[1] - a[1]
            r0 = r0 + (sig_d[0] * (m0 * m0 + Pm[0][0]) + sig_d[1] * (m1 * m1 + Pm[1][1])
                       + 0.5 * (sig_d[0] * sig_d[0] + sig_d[1] * sig_d[1]))
        # robust update: the y row's innovation in prior standard deviations
        nu0 = y - (a[0] * xb[0] + a[1] * xb[1])
        s00 = a[0] * (Pm[0][0] * a[0] + Pm[0][1] * a[1]) + a[1] * (Pm[1][0] * a[0] + Pm[1][1] * a[1]) + r0
        zs = jnp.abs(nu0) / jnp.sqrt(jnp.where(y_ok, s00, 1.0))
        gated = y_ok & (zs > params.gate)
        y_row = y_ok & ~gated
        huber = jnp.asarray(params.huber, dtype)
        r0 = r0 * jnp.where(zs > huber, zs / jnp.where(zs > huber, huber, 1.0), 1.0)

        one = jnp.ones((), dtype)
        zero = jnp.zeros((), dtype)
        dt_xi = jnp.where(xi_rows, dt, 0.0)
        z = [jnp.where(y_row, y, 0.0), jnp.where(xi_rows, dl[0] + dt * dt * u_s[0], 0.0),
             jnp.where(xi_rows, dl[1] + dt * dt * u_s[1], 0.0)]
        H = [[jnp.where(y_row, a[0], 0.0), jnp.where(y_row, a[1], 0.0), smallmat.ZERO, smallmat.ZERO],
             [smallmat.ZERO, smallmat.ZERO, dt_xi, smallmat.ZERO],
             [smallmat.ZERO, smallmat.ZERO, smallmat.ZERO, dt_xi]]
        R = [[jnp.where(y_row, r0, one), zero, zero],
             [zero, jnp.where(xi_rows, sig[1] * s, one), zero],
             [zero, zero, jnp.where(xi_rows, sig[2] * s, one)]]
        z, H, R = adjoint.barrier((z, H, R), one_rt)
        xs, Ps, innov, S, Si = joseph_update(xb, Pm, z, H, R, one_rt)
        if compensate:
            xc, Pc = _eiv_correction_array(jnp.stack(xs), smallmat.to_array(Ps, d_s), a, sig_d, r0)
            xc, Pc = [xc[i] for i in range(4)], smallmat.to_lists(Pc)
            xs = [jnp.where(y_row, xc[i], xs[i]) for i in range(4)]
            Ps = [[jnp.where(y_row, Pc[i][j], Ps[i][j]) for j in range(4)] for i in range(4)]
        nis = smallmat.quad_form(innov, Si)
        S_arr = smallmat.to_array(S, d_s)
        rows = jnp.where(y_row, 1.0, 0.0) + jnp.where(xi_rows, 2.0, 0.0)
        logdet = jnp.linalg.slogdet(S_arr)[1]
        any_row = y_row | xi_rows
        x_new = jnp.stack([jnp.where(any_row, xs[i], xb[i]) for i in range(4)])
        P_new = smallmat.to_array([[jnp.where(any_row, Ps[i][j], Pm[i][j]) for j in range(4)] for i in range(4)], d_s)

        # the chain: a range taken (not gated) starts a new accumulation; a gated range is skipped
        # (the next one pairs with the last good range); a non-finite displacement or lever ends it
        point = has_range & finite_delta & ~gated & ~short
        d_prev = jnp.where(point, d, jnp.where(finite_delta, state.d_prev, jnp.nan))
        new = EventState(x=x_new, P=P_new, d_prev=d_prev, k=state.k + s,
                         acc=jnp.where(point, 0.0, acc), n=jnp.where(point, 0.0, state.n + s),
                         lever_prev=jnp.where(point, lever, state.lever_prev))
        status = jnp.where(~finite_delta & has_range, STATUS_NONFINITE_INPUT,
                           jnp.where(gated, STATUS_GATED, jnp.where(
                               y_row, STATUS_OK, jnp.where(short, STATUS_SHORT_BASELINE, STATUS_NO_PREVIOUS_RANGE))))
        info = EventInfo(innovation=jnp.where(any_row, jnp.stack(innov), 0.0), S=S_arr,
                         nis=jnp.where(any_row, nis, 0.0),
                         loglik=jnp.where(any_row, gaussian_loglik(nis, logdet, rows), 0.0),
                         updated=y_row, status=status.astype(jnp.int32))
        return new, info

    return EventFilter(_init, step, _start, name)


def event_kf() -> EventFilter:
    """The classical KF (:func:`~circumnav_jax.estimation.relative_kf.classical_kf`) on the VIO clock."""
    return _make(inflate=False, compensate=False, paper_lag=True, name="kf")


def event_modified_kf() -> EventFilter:
    """The paper's modified KF (:func:`~circumnav_jax.estimation.relative_kf.modified_kf`) on the VIO clock."""
    return _make(inflate=True, compensate=False, paper_lag=True, name="modified_kf")


def event_bias_compensated_kf() -> EventFilter:
    """The bias-compensated KF (:func:`~circumnav_jax.estimation.relative_kf.bias_compensated_kf`) on the VIO clock."""
    return _make(inflate=False, compensate=True, paper_lag=False, name="bias_compensated_kf")
