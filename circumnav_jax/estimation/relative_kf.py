"""Relative-localization Kalman filters between two quadrotors (paper Sec. IV-A).

Three filters share one step with static switches:

* :func:`classical_kf` -- eq:relative_measurement_uav with the *measured* delta_ij in H
  (paper Sec. V-A, "approximating the true values with direct measurements").
* :func:`modified_kf` -- the paper's filter, eq:relative_measurement_cov ...
  eq:correctKFM: R[0, 0] is inflated by tanh(a k) * pbar' Sigma_delta pbar.
* :func:`bias_compensated_kf` -- this project's filter, which removes the bias instead
  of only inflating R (derivation in its docstring).

State x_ij = [p_ij, v_ij] (relative position and velocity, planar, globally aligned
axes). Each filter is an ``init`` / ``step`` pair of pure functions, written for one
unbatched pair and vmapped by the caller; the covariance update is the Joseph form of
eq:correctKFM, written symmetric and run one measurement row at a time (Sigma is diagonal;
``relative_kf_equations.sequential_update``). Matrices are
written out as scalar expressions (:mod:`circumnav_jax.numerics.smallmat`) so the block structure of
H = [[delta', 0], [0, dt I]] costs nothing and vmapped trials fuse.

Non-finite inputs: a NaN/inf range (this step's or the previous one) or displacement
skips the update (prediction only), a non-finite u_ij is replaced by 0 in the
prediction; both are flagged in ``Info.status``. The state is never poisoned.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp
import numpy as np

from circumnav_jax.estimation.relative_kf_equations import _errors_in_variables_correction, predict, sequential_update
from circumnav_jax.numerics import adjoint, smallmat

__all__ = ["STATUS_OK", "STATUS_NO_PREVIOUS_RANGE", "STATUS_NONFINITE_INPUT", "RelFilterParams", "RelInputs",
           "RelState", "RelInfo", "RelativeFilter", "flatten_state", "unflatten_state", "flatten_inputs", "FlatOps",
           "classical_kf", "modified_kf", "bias_compensated_kf"]


_LOG_2PI = float(np.log(2.0 * np.pi))

STATUS_OK = 0
"""The measurement update ran."""

STATUS_NO_PREVIOUS_RANGE = 1
"""No finite d_{k-1} yet (first step or after a lost range): prediction only."""

STATUS_NONFINITE_INPUT = 2
"""A non-finite range, displacement or u this step: prediction only (u -> 0 if it was u)."""


class RelFilterParams(NamedTuple):
    """What the relative-localization filters assume (paper Sec. V-A).

    The same params serve one pair and a batch (they are broadcast, never vmapped, by
    :func:`~circumnav_jax.estimation.filter_registry.run_filter` and the flat step); each
    field may also be a traced array of the shape below (sweeps, gradients).

    Attributes:
      q: (4,) diagonal of Q_ij (eq:predictKFM), process noise of x_ij = [p_ij, v_ij] per
        step (m^2, m^2, m^2/s^2, m^2/s^2).
      sigma_star: (3,) diagonal of Sigma*_ij, noise of z = [y, xi] (eq:relative_measurement_uav;
        m^4 for y = (d_k^2 - d_{k-1}^2 - ||delta||^2) / 2, m^2 for each xi component).
      sigma_delta: (2,) diagonal of Sigma_ij,delta, relative-displacement noise
        (eq:relative_displacement, eq:relative_measurement_covariance; m^2).
      a: () tanh rate of the modified KF weighting tanh(a k), in (0, 1) (per step,
        dimensionless; eq:relative_measurement_covariance).
      p0: () initial covariance P_0 = p0 * I (xhat_0 = 0 as in the paper; m^2 on the
        position, m^2/s^2 on the velocity entries).
      rls_lambda: () forgetting factor of the RLS baseline, in (0, 1] (dimensionless).
      rls_p0: () initial RLS covariance P_theta,0 = rls_p0 * I (1/m^2, the unscaled
        (sum delta delta')^-1 of the regression).
    """

    q: np.ndarray = np.full(4, 2e-4)
    sigma_star: np.ndarray = np.array([0.025, 0.002, 0.002])
    sigma_delta: np.ndarray = np.array([0.002, 0.002])
    a: float | np.ndarray = 0.05
    p0: float | np.ndarray = 1.0
    rls_lambda: float | np.ndarray = 0.99
    rls_p0: float | np.ndarray = 100.0


class RelInputs(NamedTuple):
    """What quadrotor i has at step k for neighbour j.

    Shapes are for one unbatched pair; a batch or a time sequence adds the same leading
    axes to every field (e.g. (T,) + shape for :func:`~circumnav_jax.estimation.filter_registry.run_filter`,
    (T, B) + shape for ``run_filter_batch``, (N, N-1) + shape in
    :func:`~circumnav_jax.estimation.network_estimation.relative_inputs`).

    Attributes:
      d: () UWB range d_ij,k after Algorithm 1 (alg:preprocessing_uwb, eq:uwb_distance; m);
        NaN/inf: no range this step (prediction only).
      delta: (2,) relative VIO displacement delta_ij,k = delta_i,k - delta_j,k,
        eq:relative_displacement (m).
      u_prev: (2,) relative control u_ij,k-1 = u_i,k-1 - u_j,k-1, exchanged over the network
        (m/s^2).
    """

    d: jnp.ndarray
    delta: jnp.ndarray
    u_prev: jnp.ndarray


class RelState(NamedTuple):
    """The carried state of one pair (a batch adds leading axes to every field).

    Attributes:
      x: (4,) posterior xhat_ij,k = [p_ij, v_ij] (m, m, m/s, m/s).
      P: (4, 4) posterior covariance P^+_ij,k (symmetric; m^2 / m^2/s / m^2/s^2 blocks).
      d_prev: () the previous range d_ij,k-1 (m; NaN before the first).
      k: () steps taken (a float of the state's dtype; the k of tanh(a k)).
    """

    x: jnp.ndarray
    P: jnp.ndarray
    d_prev: jnp.ndarray
    k: jnp.ndarray


class RelInfo(NamedTuple):
    """Per-step diagnostics (not carried).

    Shapes are for one pair; from the flat step (:class:`FlatOps`) every field has the
    leaves' shape S in front instead (innovation S + (3,), S S + (3, 3), the rest S).

    Attributes:
      innovation: z - H xbar (3,) for the KFs ([m^2, m, m]; 0 when no update ran), (1,) for RLS (m^2).
      S: innovation covariance H P^- H' + Sigma_k (eq:correctKFM), (3, 3) for the KFs,
        (1, 1) for RLS.
      nis: () innovation' S^-1 innovation (dimensionless; 0 when no update ran).
      updated: () bool, whether the measurement update ran.
      status: () int32, one of the STATUS_* codes.
      loglik: () log N(innovation; 0, S), the step's term of the marginal likelihood
        (0 when no update ran).
    """

    innovation: jnp.ndarray
    S: jnp.ndarray
    nis: jnp.ndarray
    updated: jnp.ndarray
    status: jnp.ndarray
    loglik: jnp.ndarray


class RelativeFilter(NamedTuple):
    """An (init, step) pair, in the style of optax's GradientTransformation.

    init(params) -> RelState
    step(state, inputs, params) -> (RelState, RelInfo)
    flat: optional structure-of-arrays form of the same step (see :class:`FlatOps`),
      used by :func:`~circumnav_jax.estimation.filter_registry.run_filter_batch`.

    Attributes:
      init: ``init(params: RelFilterParams) -> RelState`` (unbatched: x (4,), P (4, 4)).
      step: ``step(state: RelState, inputs: RelInputs, params: RelFilterParams) ->
        (RelState, RelInfo)`` for one unbatched pair (shapes as documented on the tuples;
        vmap for batches).
      name: the filter's key in :data:`~circumnav_jax.estimation.filter_registry.FILTERS`.
      flat: :class:`FlatOps` or None (RLS has none).
    """

    init: Callable
    step: Callable
    name: str
    flat: "FlatOps | None" = None


def _init(params: RelFilterParams) -> RelState:
    """xhat_0 = 0 (paper Sec. V-A), P_0 = p0 I, no previous range (the ``init`` of every KF).

    Args:
      params: :class:`RelFilterParams`; only ``p0`` (() scalar) and the dtype of ``q`` are read.
    Returns:
      :class:`RelState` for one pair: x (4,) zeros, P (4, 4) = p0 I, d_prev () NaN, k () 0,
      in the dtype of ``p0`` and ``q`` promoted.
    """
    p0 = jnp.asarray(params.p0)
    dtype = jnp.result_type(p0, jnp.asarray(params.q))
    return RelState(
        x=jnp.zeros(4, dtype),
        P=p0.astype(dtype) * jnp.eye(4, dtype=dtype),
        d_prev=jnp.full((), jnp.nan, dtype),
        k=jnp.zeros((), dtype),
    )


_UPPER = tuple((i, j) for i in range(4) for j in range(i, 4))


def flatten_state(state: RelState) -> tuple:
    """State as a flat tuple of scalars (or of (B,) arrays for a batch with leading axis B):
    x_0..x_3, the 10 upper-triangle entries of P, d_prev, k.

    Args:
      state: :class:`RelState` with any leading shape S (x S + (4,), P S + (4, 4), d_prev
        and k S).
    Returns:
      16 leaves of shape S: x_0..x_3 (m, m, m/s, m/s), P_00, P_01, P_02, P_03, P_11, ...,
      P_33 (upper triangle row by row), d_prev (m), k.
    """
    return (tuple(state.x[..., i] for i in range(4)) + tuple(state.P[..., i, j] for i, j in _UPPER)
            + (state.d_prev, state.k))


def unflatten_state(flat) -> RelState:
    """Inverse of :func:`flatten_state`.

    Args:
      flat: 16 leaves of one shape S (layout of :func:`flatten_state`).
    Returns:
      :class:`RelState` with x S + (4,), P S + (4, 4) (symmetric), d_prev and k S.
    """
    x = jnp.stack(flat[:4], axis=-1)
    P = [[None] * 4 for _ in range(4)]
    for n, (i, j) in enumerate(_UPPER):
        P[i][j] = P[j][i] = flat[4 + n]
    return RelState(x=x, P=smallmat.to_array(P, flat[0]), d_prev=flat[14], k=flat[15])


def flatten_inputs(inputs: RelInputs) -> tuple:
    """(d, delta_x, delta_y, u_x, u_y), each a scalar or an array of any leading shape.

    Args:
      inputs: :class:`RelInputs` with any leading shape S (d S, delta and u_prev S + (2,)).
    Returns:
      5 leaves of shape S: d (m), delta_x, delta_y (m), u_x, u_y (m/s^2).
    """
    return (inputs.d, inputs.delta[..., 0], inputs.delta[..., 1], inputs.u_prev[..., 0], inputs.u_prev[..., 1])


class FlatOps(NamedTuple):
    """Structure-of-arrays form of a filter, for many trials at once without ``vmap``.

    ``step(flat_state, flat_inputs, params)`` runs on tuples of scalars or of (B,) arrays
    (elementwise arithmetic broadcasts over the batch), so the batch never gets stacked
    into (B, 4, 4) arrays inside a loop; on CPU that is about 3x faster than vmapping
    :attr:`RelativeFilter.step`. Numbers are the same arithmetic as ``step``.

    Attributes:
      flatten_state: :func:`flatten_state`, RelState (S + ...) -> 16 leaves of shape S.
      step: ``step(flat_state, flat_inputs, params) -> (flat_state, RelInfo)``: 16 state
        leaves and 5 input leaves (:func:`flatten_inputs`) of one broadcast shape S,
        :class:`RelFilterParams` (unbatched, broadcast); the info fields have S in front.
      unflatten_state: :func:`unflatten_state`, 16 leaves of shape S -> RelState.
      flatten_inputs: :func:`flatten_inputs`, RelInputs (S + ...) -> 5 leaves of shape S.
    """

    flatten_state: Callable
    step: Callable
    unflatten_state: Callable
    flatten_inputs: Callable


def _make_flat_step(dt: float, inflate: bool, compensate: bool, keep: bool = True):
    def flat_step(flat, inputs, params: RelFilterParams):
        """One filter step (eq:predictKFM, eq:relative_measurement_uav, eq:correctKFM) on flat leaves.

        Args:
          flat: 16 leaves of a shape S (layout of :func:`flatten_state`): the posterior of
            step k-1, d_{k-1} and k-1; their dtype is the computation dtype.
          inputs: 5 leaves broadcastable to S (layout of :func:`flatten_inputs`): d_ij,k (m),
            delta_ij,k (m), u_ij,k-1 (m/s^2); non-finite values are handled as in the module
            docstring.
          params: :class:`RelFilterParams` (q (4,), sigma_star (3,), sigma_delta (2,), a ()).
        Returns:
          (16 leaves of shape S: posterior of step k with d_prev = d_k (as given, possibly
          NaN) and k; :class:`RelInfo` with innovation S + (3,), S S + (3, 3), nis,
          updated, status S).
        """
        dtype = flat[0].dtype
        q = jnp.asarray(params.q, dtype)
        sig = jnp.asarray(params.sigma_star, dtype)
        sig_d = jnp.asarray(params.sigma_delta, dtype)
        d, dx, dy, ux, uy = (jnp.asarray(v, dtype) for v in inputs)
        d_prev, k_prev = flat[14], flat[15]

        finite_u = jnp.isfinite(ux) & jnp.isfinite(uy)
        finite_now = jnp.isfinite(d) & jnp.isfinite(dx) & jnp.isfinite(dy) & finite_u
        have_prev = jnp.isfinite(d_prev)
        valid = finite_now & have_prev
        # sanitise before any arithmetic so neither values nor gradients see NaN
        u_s = [jnp.where(finite_u, ux, 0.0), jnp.where(finite_u, uy, 0.0)]
        d_s = jnp.where(valid, d, 1.0)
        dp_s = jnp.where(valid, d_prev, 1.0)
        dl = [jnp.where(valid, dx, 0.0), jnp.where(valid, dy, 0.0)]

        x = list(flat[:4])
        P = [[None] * 4 for _ in range(4)]
        for n, (i, j) in enumerate(_UPPER):
            P[i][j] = P[j][i] = flat[4 + n]
        # the values read by many others stored once, forward and backward (adjoint.keep;
        # adjoint.barrier, backward only, with keep=False): the identity for the values, folded
        # away when q is a constant. Of the prior only the position block of P^- is stored
        # (P_pp + dt (P_pv + P_vp) + dt^2 P_vv + Q); the other entries of the prior are at
        # most one multiply-add of the posterior, cheaper to recompute where they are read
        # than to store (a stored value is one kernel looping over the batch: 1.2-1.3x on the
        # filter benchmark together with the update's, docs/design.md "Speed on CPU")
        one = adjoint.runtime_one(q)
        store = adjoint.keep if keep else adjoint.barrier
        xb, Pm = predict(x, P, u_s, [q[i] for i in range(4)], dt)
        Pm[0][0], Pm[0][1], Pm[1][1] = store((Pm[0][0], Pm[0][1], Pm[1][1]), one)
        Pm[1][0] = Pm[0][1]

        k = k_prev + 1.0
        dd = dl[0] * dl[0] + dl[1] * dl[1]
        if compensate:
            # p_k' delta* = (d_k^2 - d_{k-1}^2 + ||delta*||^2) / 2, E||delta||^2 = ||delta*||^2 + tr
            y = 0.5 * (d_s * d_s - dp_s * dp_s + dd - (sig_d[0] + sig_d[1]))
        else:
            y = 0.5 * (d_s * d_s - dp_s * dp_s - dd)  # the paper's y_ij,k
        xi = [dl[0] + dt * dt * u_s[0], dl[1] + dt * dt * u_s[1]]
        z = [y, xi[0], xi[1]]
        H = [[dl[0], dl[1], smallmat.ZERO, smallmat.ZERO],
             [smallmat.ZERO, smallmat.ZERO, dt, smallmat.ZERO],
             [smallmat.ZERO, smallmat.ZERO, smallmat.ZERO, dt]]
        r0 = sig[0]
        if inflate:  # eq:relative_measurement_covariance
            r0 = r0 + jnp.tanh(params.a * k) * (sig_d[0] * xb[0] * xb[0] + sig_d[1] * xb[1] * xb[1])
        if compensate:
            m0, m1 = xb[0] - dl[0], xb[1] - dl[1]
            r0 = r0 + (sig_d[0] * (m0 * m0 + Pm[0][0]) + sig_d[1] * (m1 * m1 + Pm[1][1])
                       + 0.5 * (sig_d[0] * sig_d[0] + sig_d[1] * sig_d[1]))
        r0, z[0] = store((r0, z[0]), one)  # the measurement's other entries are one operation of the inputs
        # Sigma is diagonal: the rows one at a time (sequential_update), the joint Joseph
        # update's x and P^+ in exact arithmetic
        xs, Ps, innov, nis, det = sequential_update(xb, Pm, z, H, [r0, sig[1], sig[2]], lambda t: store(t, one))
        if compensate:
            xs, Ps = _errors_in_variables_correction(xs, Ps, dl, [sig_d[0], sig_d[1]], r0, lambda t: store(t, one))
        R = [[r0, smallmat.ZERO, smallmat.ZERO], [smallmat.ZERO, sig[1], smallmat.ZERO], [smallmat.ZERO, smallmat.ZERO, sig[2]]]
        S = smallmat.symmetrize_upper(smallmat.add(smallmat.mm(H, smallmat.mm(Pm, smallmat.T(H))), R))  # for RelInfo

        x_new = tuple(jnp.where(valid, a, b) for a, b in zip(xs, xb))
        P_new = tuple(jnp.where(valid, Ps[i][j], Pm[i][j]) for i, j in _UPPER)
        status = jnp.where(
            ~finite_now, STATUS_NONFINITE_INPUT, jnp.where(have_prev, STATUS_OK, STATUS_NO_PREVIOUS_RANGE)
        ).astype(jnp.int32)
        logdet = jnp.log(jnp.where(valid, det, 1.0))
        info = RelInfo(
            innovation=jnp.where(valid[..., None], jnp.stack(innov, axis=-1), 0.0),
            S=smallmat.to_array(S, d_s),
            nis=jnp.where(valid, nis, 0.0),
            updated=valid,
            status=status,
            loglik=jnp.where(valid, -0.5 * (nis + logdet + 3.0 * _LOG_2PI), 0.0),
        )
        return x_new + P_new + (d, k), info

    return flat_step


def _make_filter(dt: float, inflate: bool, compensate: bool, name: str) -> "RelativeFilter":
    flat_step = _make_flat_step(dt, inflate, compensate)

    def step(state: RelState, inputs: RelInputs, params: RelFilterParams):
        """The array form of ``flat_step`` (the :attr:`RelativeFilter.step` of the KFs).

        Args:
          state: :class:`RelState` of step k-1 for one pair (x (4,), P (4, 4), d_prev (), k ());
            leading axes broadcast too (same arithmetic, elementwise).
          inputs: :class:`RelInputs` of step k (d (), delta (2,), u_prev (2,)), same leading axes.
          params: :class:`RelFilterParams`.
        Returns:
          (:class:`RelState` of step k, :class:`RelInfo` with innovation (3,), S (3, 3)).
        """
        flat, info = flat_step(flatten_state(state), flatten_inputs(inputs), params)
        return unflatten_state(flat), info

    return RelativeFilter(_init, step, name, FlatOps(flatten_state, flat_step, unflatten_state, flatten_inputs))


def classical_kf(dt: float = 0.1) -> RelativeFilter:
    """Classical KF: eq:predictKFM / eq:correctKFM with Sigma_k = Sigma*_ij.

    The measurement model eq:relative_measurement_uav is used with the measured
    delta_ij,k in place of delta*_ij,k (paper Sec. V-A), y_ij,k = (d_k^2 - d_{k-1}^2 -
    ||delta_ij,k||^2) / 2 and xi_ij,k = delta_ij,k + dt^2 u_ij,k-1.

    Args:
      dt: filter period (s), a Python float (static; baked into A, B and H).
    Returns:
      :class:`RelativeFilter` named ``"kf"``: init(params) -> :class:`RelState` (x (4,),
      P (4, 4)), step(state, inputs, params) -> (:class:`RelState`, :class:`RelInfo`)
      for one pair, and the :class:`FlatOps` form of the same step.
    """
    return _make_filter(dt, inflate=False, compensate=False, name="kf")


def modified_kf(dt: float = 0.1) -> RelativeFilter:
    """The paper's modified KF (eq:relative_measurement_cov ... eq:correctKFM).

    Same as :func:`classical_kf` but Sigma_ij,k = tanh(a k) diag(pbar' Sigma_delta pbar,
    0, 0) + Sigma*_ij (eq:relative_measurement_covariance), with pbar the prior position.
    With a -> 0 or Sigma_delta = 0 it is exactly the classical KF (DESIGN pitfall 3).

    Args:
      dt: filter period (s), a Python float (static).
    Returns:
      :class:`RelativeFilter` named ``"modified_kf"`` with the init/step/flat of
      :func:`classical_kf` (same shapes).
    """
    return _make_filter(dt, inflate=True, compensate=False, name="modified_kf")


def bias_compensated_kf(dt: float = 0.1) -> RelativeFilter:
    r"""Bias-compensated KF (this project's derivation; DESIGN pitfall 4).

    Derivation. Write delta = delta* + mu, mu ~ N(0, Sigma) (Sigma = Sigma_delta), and
    p = p_ij,k. Exact geometry gives d_k^2 - d_{k-1}^2 = 2 p' delta* - ||delta*||^2, so

    1. the paper's y = (d_k^2 - d_{k-1}^2 - ||delta||^2)/2 equals p_{k-1}' delta* (not
       p_k' delta*) plus -delta*'mu - (||mu||^2)/2: a one-step lag of the position and
       a mean offset -tr(Sigma)/2. We use instead the unbiased pseudo-measurement
       ytilde = (d_k^2 - d_{k-1}^2 + ||delta||^2 - tr Sigma)/2, for which
       ytilde - delta' p = -(p - delta*)' mu + (||mu||^2 - tr Sigma)/2 + (range noise)
       has zero mean;
    2. its variance (with p - delta* replaced by the prior pbar - delta, and the prior
       uncertainty of pbar included) is
       r = Sigma*_0 + (pbar - delta)' Sigma (pbar - delta) + tr(Sigma P^-_pp) + tr(Sigma^2)/2,
       which replaces the paper's tanh(a k) heuristic inflation (no tuning rate);
    3. errors in variables: the regressor delta in H is correlated with that noise,
       E[delta (ytilde - delta' p)] = -Sigma (p - delta*), which is what shrinks the
       classical estimate toward zero ("inside the ground-truth circle", Fig. 5). The
       corrected score (Deming / corrected least squares)
       J(p) = [(ytilde - delta' p)^2 - (p - delta)' Sigma (p - delta)] / r
       has a zero-mean gradient at the truth. Minimising
       (x - xbar)' (P^-)^-1 (x - xbar) + J(p) + (xi rows as usual) gives the normal
       equations (Lambda - E' Sigma E / r) x = Lambda x_s - E' Sigma delta / r, where
       x_s, P_s = Lambda^-1 are the ordinary Joseph-form update with R = diag(r,
       Sigma*_1, Sigma*_2) and E = [I_2, 0] selects p. By Woodbury,
       P_bc = P_s + C W C',  C = P_s E',  W = (r Sigma^-1 - P_s,pp)^-1 = (r I - Sigma P_s,pp)^-1 Sigma,
       x_bc = x_s + P_bc E' Sigma (p_s - delta) / r;
       computed as the two rows of a Kalman update with the measurement delta of the
       position and the covariance -r Sigma^-1, which is what the normal equations say in
       information form (``relative_kf_equations._errors_in_variables_correction``).
       The correction removes the expected shrinkage each step; over many steps the
       accumulated information sum(delta delta' - Sigma)/r is unbiased for
       sum(delta* delta*')/r. If r I - Sigma P_pp approached singular (large P with large
       Sigma), Sigma is damped by gamma = min(1, r / (2 lambda_max(Sigma P_pp))).

    The y-row noise is also correlated with the xi rows (both contain mu); that
    cross-covariance is neglected, as in the paper. Whether this filter beats the
    modified KF is measured by the relative-localization study, not assumed.

    Args:
      dt: filter period (s), a Python float (static).
    Returns:
      :class:`RelativeFilter` named ``"bias_compensated_kf"`` with the init/step/flat of
      :func:`classical_kf` (same shapes).
    """
    return _make_filter(dt, inflate=False, compensate=True, name="bias_compensated_kf")
