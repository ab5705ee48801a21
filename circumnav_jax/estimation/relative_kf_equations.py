"""The relative filters' equations on scalar leaves (nested lists of arrays of one broadcast shape):

* :func:`predict` -- eq:predictKFM, xbar = A xhat + B u, P^- = A P^+ A' + Q;
* :func:`joseph_update` -- eq:correctKFM in Joseph form, written symmetric
  (:func:`joseph_posterior`), for any measurement covariance;
* :func:`sequential_update` -- the same update for a diagonal one, one measurement row at a
  time (what the relative filters run);
* :func:`_errors_in_variables_correction` -- the bias-compensation step of the
  bias-compensated KF (:func:`~circumnav_jax.estimation.relative_kf.bias_compensated_kf`).

Elementwise arithmetic only (:mod:`~circumnav_jax.numerics.smallmat`), so one function serves
one pair, a batch of trials and an agent's neighbours; the filters of
:mod:`~circumnav_jax.estimation.relative_kf` are built from them.
"""

from __future__ import annotations

import jax.numpy as jnp

from circumnav_jax.numerics import adjoint, smallmat

__all__ = ["predict", "joseph_update", "joseph_posterior", "sequential_update"]


def predict(x, P, u, q, dt):
    """eq:predictKFM on nested lists: xbar = A xhat + B u, P^- = A P^+ A' + Q.

    A = [[I, dt I], [0, I]], B = [0; dt I] (eq:dynamic_uav, eq:relative_dynamic_uav). Every
    entry below is a scalar leaf of one common (broadcast) shape S: () for one pair, (B,)
    for a batch, (M,) + A for an agent's neighbours; elementwise arithmetic only.

    Args:
      x: 4 leaves, the posterior xhat_ij,k-1 = [p_x, p_y, v_x, v_y] (m, m, m/s, m/s).
      P: 4 x 4 nested list of leaves, the posterior P^+_ij,k-1.
      u: 2 leaves (x, y), the relative control u_ij,k-1 (m/s^2), already finite.
      q: 4 leaves (or scalars), the diagonal of Q_ij (m^2, m^2, m^2/s^2, m^2/s^2).
      dt: filter period (s), a Python float (static).
    Returns:
      (xbar, P^-): a list of 4 leaves (m, m, m/s, m/s) and a 4 x 4 nested list, exactly
      symmetric (upper triangle mirrored).
    """
    xb = [x[0] + dt * x[2], x[1] + dt * x[3], x[2] + dt * u[0], x[3] + dt * u[1]]
    A = [[1.0, smallmat.ZERO, dt, smallmat.ZERO],
         [smallmat.ZERO, 1.0, smallmat.ZERO, dt],
         [smallmat.ZERO, smallmat.ZERO, 1.0, smallmat.ZERO],
         [smallmat.ZERO, smallmat.ZERO, smallmat.ZERO, 1.0]]
    Pm = smallmat.symmetrize_upper(smallmat.mm(smallmat.mm(A, P), smallmat.T(A)))
    Pm = [[Pm[i][j] + q[i] if i == j else Pm[i][j] for j in range(4)] for i in range(4)]
    return xb, Pm


def joseph_update(xb, Pm, z, H, R, cotangent_one=None, keep: bool = True):
    """eq:correctKFM in Joseph form, written symmetric (upper triangle computed, mirrored).

    K = P^- H' (H P^- H' + R)^-1, xhat = xbar + K (z - H xbar),
    P^+ = (I - K H) P^- (I - K H)' + K R K'.

    The Joseph product is expanded with S = H P^- H' + R:
    (I - K H) P^- (I - K H)' + K R K' = P^- - K (P^- H')' - (P^- H') K' + K S K'
    = P^- - (K G' + G K'),  G = P^- H' - K S / 2,
    an identity for *any* gain K (not only the optimal one), so the posterior keeps the Joseph
    form's first-order insensitivity to errors in K, and it is symmetric term by term. (For
    the optimal K, K S = P^- H' and G = P^- H' / 2.) It costs 12 + 60 multiply-adds after K
    where the product form costs 136, and it needs no non-symmetric intermediate.

    Returns (xhat, P^+, innovation, S, S^-1) as nested lists. ``cotangent_one``: a runtime
    1; with it S^-1, K and G are stored once (``keep``: :func:`adjoint.keep`, forward and
    backward) or only their cotangents (``keep`` False: :func:`adjoint.barrier`); the values
    do not change beyond the last bits. Neither P^- H' nor S is stored: each entry of P^- H'
    is a few multiply-adds of P^- and H, cheaper to recompute where it is read than to store
    (a stored value is one kernel of its own looping over the batch), and S left to XLA ran
    the modified KF 1.04-1.08x faster than S stored, when the relative filters still ran
    this joint update (docs/design.md "Speed on CPU"; they now run :func:`sequential_update`).

    The measurement dimension is fixed at 3 (z = [y, xi_x, xi_y], eq:relative_measurement_uav);
    every entry is a scalar leaf of one common (broadcast) shape S, or the structural zero
    ``smallmat.ZERO`` (skipped in the products).

    Args:
      xb: 4 leaves, the prior xbar_ij,k (m, m, m/s, m/s).
      Pm: 4 x 4 nested list, the prior P^-_ij,k (symmetric).
      z: 3 leaves, the measurement z_ij,k = [y (m^2), xi_x (m), xi_y (m)].
      H: 3 x 4 nested list, the measurement matrix H_ij,k = [[delta', 0], [0, dt I]] (m, s).
      R: 3 x 3 nested list, the measurement covariance Sigma_ij,k (symmetric; m^4, m^2).
      cotangent_one: None, or a () runtime 1 (:func:`adjoint.runtime_one`).
    Returns:
      (xhat: 4 leaves, P^+: 4 x 4 nested, innovation: 3 leaves, S: 3 x 3 nested, S^-1: 3 x 3 nested).
    """
    store = adjoint.keep if keep else adjoint.barrier
    PHt = smallmat.mm(Pm, smallmat.T(H))
    S = smallmat.symmetrize_upper(smallmat.add(smallmat.mm(H, PHt), R))
    Si = _stored_symmetric(smallmat.inv3_sym(S), store, cotangent_one)
    K = store(smallmat.mm(PHt, Si), cotangent_one)
    innov = [z[m] - smallmat.mm(H, smallmat.vec(xb))[m][0] for m in range(3)]
    xs = [xb[i] + smallmat.mm(K, smallmat.vec(innov))[i][0] for i in range(4)]
    return xs, joseph_posterior(Pm, PHt, K, S, lambda G: store(G, cotangent_one)), innov, S, Si


def sequential_update(xb, Pm, z, H, r, store=None):
    """eq:correctKFM in Joseph form for a diagonal Sigma, one measurement row at a time.

    With Sigma = diag(r_0, .., r_{m-1}) the rows of z = H x + mu are independent, and
    updating with them one after the other is the joint update (sequential processing:
    Bar-Shalom, Li and Kirubarajan, "Estimation with Applications to Tracking and
    Navigation", Sec. 7.2; Grewal and Andrews, "Kalman Filtering", Sec. 6.5): the same
    xhat and P^+ as eq:correctKFM in exact arithmetic. Row m, with h the m-th row of H and x,
    P what the rows before it left:

        s = h P h' + r_m,  K = P h' / s,  nu = z_m - h x,  x <- x + K nu,
        P <- P - (K g' + g K'),  g = P h' - K s / 2    (:func:`joseph_posterior` with m = 1),

    the Joseph form of each scalar update, so each keeps its first-order insensitivity to an
    error in K. The joint update's NIS and log-determinant are sums over the rows:
    nu' S^-1 nu = sum nu_m^2 / s_m and det S = prod s_m (the chain rule of the Gaussian
    likelihood, nu_m the innovation against the rows before it).

    Why rows: each scalar update needs no matrix inverse and its P^+ entries read five
    values, where the joint update's read the twelve entries of K and G (every entry of K
    depends on all of S^-1). The modified KF ran 1.43x and the KF 1.33x faster this way,
    pinned to one core (docs/design.md "Speed on CPU").

    ``store``: None, or a function storing a tuple of leaves once (:func:`adjoint.keep`);
    with it the first row stores K, g and its P (its h, the measured delta, is data: every
    entry of what follows reads them) and every other row but the last its P (the last
    row's P is the step's output).

    Args:
      xb: n leaves, the prior xbar.
      Pm: n x n nested list, the prior P^- (symmetric).
      z: m leaves, the measurement.
      H: m x n nested list, the measurement matrix (leaves or ``smallmat.ZERO``).
      r: m leaves (or scalars), the diagonal of Sigma, each > 0.
      store: None, or a function of a tuple of leaves returning them stored.
    Returns:
      (xhat: n leaves, P^+: n x n nested list (exactly symmetric), innovation: m leaves
      z - H xbar (against the prior, as the joint update's), nis: nu' S^-1 nu,
      det: det S, with S = H P^- H' + Sigma).
    """
    keep = (lambda t: t) if store is None else store
    n, m = len(xb), len(z)
    innov = [z[a] - smallmat.mm([H[a]], smallmat.vec(xb))[0][0] for a in range(m)]
    x, P = xb, Pm  # each row builds new lists; neither is changed in place
    nis, det = 0.0, 1.0
    for a in range(m):
        h = H[a]
        Ph = [smallmat.mm([P[i]], smallmat.vec(h))[0][0] for i in range(n)]
        s = smallmat.mm([h], smallmat.vec(Ph))[0][0] + r[a]
        si = 1.0 / s
        K = [Ph[i] * si for i in range(n)]
        first, last = a == 0, a == m - 1
        if first:
            K = list(keep(tuple(K)))
        nu = z[a] - smallmat.mm([h], smallmat.vec(x))[0][0]
        x = [x[i] + K[i] * nu for i in range(n)]
        P = joseph_posterior(P, [[v] for v in Ph], [[v] for v in K], [[s]],
                             (lambda G: [[v] for v in keep(tuple(g[0] for g in G))]) if first else None)
        if not last:
            P = smallmat.sym_from_upper(keep(smallmat.upper(P)), n)
        nis = nis + nu * nu * si
        det = det * s
    return x, P, innov, nis, det


def joseph_posterior(Pm, PHt, K, S, store_g=None):
    """The Joseph-form posterior (I - K H) P^- (I - K H)' + K R K' for any gain K, as
    P^- - (K G' + G K') with G = P^- H' - K S / 2 and S = H P^- H' + R (see
    :func:`joseph_update`); upper triangle computed, mirrored.

    Args:
      Pm: n x n nested list, P^- (symmetric).
      PHt: n x m nested list, P^- H'.
      K: n x m nested list, the gain (any, not only P^- H' S^-1).
      S: m x m nested list, H P^- H' + R (symmetric).
      store_g: None, or a function storing the nested list G once (:func:`adjoint.keep`).
    Returns:
      P^+, n x n nested list, exactly symmetric.
    """
    n, m = len(K), len(K[0])
    KS = smallmat.mm(K, S)
    G = [[PHt[i][c] - 0.5 * KS[i][c] for c in range(m)] for i in range(n)]
    if store_g is not None:
        G = store_g(G)
    Ps = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            kg = smallmat.mm([K[i]], smallmat.vec(G[j]))[0][0] + smallmat.mm([G[i]], smallmat.vec(K[j]))[0][0]
            Ps[i][j] = Ps[j][i] = Pm[i][j] - kg
    return Ps


def _stored_symmetric(A, store, one):
    """A symmetric nested list with its upper triangle passed through ``store`` (each entry
    stored once), mirrored."""
    return smallmat.sym_from_upper(store(smallmat.upper(A), one), len(A))


def _errors_in_variables_correction(xs, Ps, delta, sig_d, r0, store=None):
    """Bias-compensation step of :func:`~circumnav_jax.estimation.relative_kf.bias_compensated_kf` (see its docstring).

    Lambda_bc = Lambda_s - E' Sigma E / r0 and Lambda_bc x_bc = Lambda_s x_s - E' Sigma delta / r0
    (Lambda = P^-1, E = [I_2, 0]) is the information form of a Kalman update of (x_s, P_s)
    with the measurement delta of the position and the covariance -r0 Sigma^-1. Sigma is
    diagonal, so it runs as two scalar rows (as :func:`sequential_update`), row k with
    w = Sigma_kk / r0 and the k-th column c of P:

        K = w c / (w P_kk - 1),  x <- x + K (delta_k - x_k),  P <- P - (K c' + c K') / 2,

    the same P_bc = P_s + C W C' (C = P_s E', W = (r0 I - Sigma P_s,pp)^-1 Sigma, Woodbury) and
    x_bc = x_s + P_bc E' Sigma (p_s - delta) / r0 in exact arithmetic; w = 0 (Sigma_kk = 0)
    leaves both as they were, exactly. Sigma is damped by gamma = min(1, r0 / (2
    lambda_max(Sigma P_pp))), so that r0 I - Sigma P_pp stays well conditioned: the rows'
    pivots 1 - w P_kk are at least 1/2 (gamma = 1 in all the paper's set-ups).

    ``store``: None, or a function storing a tuple of leaves once (:func:`adjoint.keep`); with
    it the first row's K and P are stored, which everything after reads (the rows ran the
    bias-compensated KF 1.1x faster than the Woodbury form with its stores, pinned to one
    core, docs/design.md "Speed on CPU")."""
    keep = (lambda t: t) if store is None else store
    Ppp = [[Ps[0][0], Ps[0][1]], [Ps[1][0], Ps[1][1]]]
    # lambda_max of Sigma P_pp (real, >= 0: a product of two PSD matrices)
    SP = [[sig_d[0] * Ppp[0][0], sig_d[0] * Ppp[0][1]], [sig_d[1] * Ppp[1][0], sig_d[1] * Ppp[1][1]]]
    tr = SP[0][0] + SP[1][1]
    det = SP[0][0] * SP[1][1] - SP[0][1] * SP[1][0]
    # double-where so neither sqrt'(0) (isotropic Sigma P_pp, Sigma = 0) nor r0 / 0 reaches a gradient
    disc = tr * tr - 4.0 * det
    pos = disc > 0
    lam = 0.5 * (tr + jnp.where(pos, jnp.sqrt(jnp.where(pos, disc, 1.0)), 0.0))
    damp = 2.0 * lam > r0
    gamma = jnp.where(damp, r0 / (2.0 * jnp.where(damp, lam, 1.0)), 1.0)
    x, P = list(xs), [row[:] for row in Ps]
    for k in range(2):
        w = gamma * sig_d[k] / r0
        c = [P[i][k] for i in range(4)]
        f = w / (w * P[k][k] - 1.0)
        K = [c[i] * f for i in range(4)]
        if k == 0:
            K = list(keep(tuple(K)))
        nu = delta[k] - x[k]
        x = [x[i] + K[i] * nu for i in range(4)]
        u = tuple(P[i][j] - 0.5 * (K[i] * c[j] + c[i] * K[j]) for i in range(4) for j in range(i, 4))
        P = smallmat.sym_from_upper(keep(u) if k == 0 else u, 4)
    return x, P
