"""The Joseph update written symmetric (relative_kf_equations.joseph_posterior) is the Joseph
form (I - K H) P^- (I - K H)' + K R K' for any gain, not only the optimal one, and keeps the
Joseph form's first-order insensitivity to an error in the gain.

Tolerances: both sides are float64 products of O(1) matrices (P^- with eigenvalues in
[0.1, 10], K and H of order 1), so they agree to rounding: 1e-12 relative to the largest
entry is about 5e3 ulps of slack, far below a wrong term (which would be O(1) off)."""

import numpy as np
import pytest

from circumnav_jax.estimation.relative_kf_equations import joseph_posterior, joseph_update


def _lists(A):
    return [[float(v) for v in row] for row in np.atleast_2d(A)]


def _case(seed, n=4, m=3):
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    P = Q @ np.diag(rng.uniform(0.1, 10.0, n)) @ Q.T
    H = rng.normal(size=(m, n))
    L = rng.normal(size=(m, m))
    R = L @ L.T + 0.1 * np.eye(m)
    return P, H, R, P @ H.T, H @ P @ H.T + R


def _product_form(P, H, R, K):
    A = np.eye(len(P)) - K @ H
    return A @ P @ A.T + K @ R @ K.T


@pytest.mark.parametrize("seed", range(5))
def test_symmetric_joseph_equals_the_product_form_for_any_gain(seed):
    P, H, R, PHt, S = _case(seed)
    K = np.random.default_rng(100 + seed).normal(size=PHt.shape)  # far from the optimal gain
    got = np.array(joseph_posterior(_lists(P), _lists(PHt), _lists(K), _lists(S)))
    want = _product_form(P, H, R, K)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12 * np.abs(want).max())
    assert np.array_equal(got, got.T)  # symmetric term by term, not only to rounding


@pytest.mark.parametrize("seed", range(3))
def test_first_order_insensitive_to_an_error_in_the_gain(seed):
    """P^+(K* + h E) - P^+(K*) = O(h^2): halving h quarters the change (the standard form
    P^- - K H P^- changes by O(h))."""
    P, H, R, PHt, S = _case(seed)
    K = PHt @ np.linalg.inv(S)
    E = np.random.default_rng(200 + seed).normal(size=K.shape)
    base = np.array(joseph_posterior(_lists(P), _lists(PHt), _lists(K), _lists(S)))
    d = [np.abs(np.array(joseph_posterior(_lists(P), _lists(PHt), _lists(K + h * E), _lists(S))) - base).max()
         for h in (1e-3, 5e-4)]
    assert 3.5 < d[0] / d[1] < 4.5, d
    std = [np.abs((P - (K + h * E) @ H @ P) - (P - K @ H @ P)).max() for h in (1e-3, 5e-4)]
    assert 1.8 < std[0] / std[1] < 2.2, std


def test_joseph_update_matches_textbook_kalman_update():
    """joseph_update on the relative filters' structure (H = [[delta', 0], [0, dt I]], zeros
    structural): x and P^+ of the textbook update with the optimal gain."""
    from circumnav_jax.numerics import smallmat

    P, _, _, _, _ = _case(7)
    dt, dl, R = 0.1, np.array([0.3, -0.2]), np.diag([0.05, 0.002, 0.003])
    H = np.array([[dl[0], dl[1], 0, 0], [0, 0, dt, 0], [0, 0, 0, dt]])
    xb, z = np.array([1.0, -2.0, 0.3, 0.1]), np.array([0.2, 0.03, 0.01])
    Z = smallmat.ZERO
    Hn = [[dl[0], dl[1], Z, Z], [Z, Z, dt, Z], [Z, Z, Z, dt]]
    Rn = [[R[0, 0], Z, Z], [Z, R[1, 1], Z], [Z, Z, R[2, 2]]]
    xs, Ps, innov, S, Si = joseph_update(list(xb), _lists(P), list(z), Hn, Rn)
    S_ = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S_)
    np.testing.assert_allclose(np.array(xs, float), xb + K @ (z - H @ xb), rtol=1e-12)
    np.testing.assert_allclose(np.array(Ps, float), P - K @ S_ @ K.T, rtol=0, atol=1e-12 * np.abs(P).max())


def _sequential_case(seed):
    """The relative filters' structure with a random prior, delta, Sigma and measurement."""
    from circumnav_jax.numerics import smallmat

    P, _, _, _, _ = _case(seed)
    rng = np.random.default_rng(300 + seed)
    dt, dl = 0.1, rng.normal(size=2)
    r = rng.uniform(0.001, 0.1, 3)
    H = np.array([[dl[0], dl[1], 0, 0], [0, 0, dt, 0], [0, 0, 0, dt]])
    xb, z = rng.normal(size=4), rng.normal(size=3)
    Z = smallmat.ZERO
    Hn = [[dl[0], dl[1], Z, Z], [Z, Z, dt, Z], [Z, Z, Z, dt]]
    return P, H, np.diag(r), xb, z, Hn


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("stored", [False, True])
def test_sequential_update_is_the_joint_update(seed, stored):
    """sequential_update (one row at a time, Sigma diagonal) against the joint textbook update
    with the optimal gain: x, P^+, the innovation against the prior, the NIS nu' S^-1 nu and
    det S; with and without the stores (an identity here). Tolerance as the module's: the
    rows' rounding is O(1) products, a wrong term would be O(1) off."""
    from circumnav_jax.estimation.relative_kf_equations import sequential_update

    P, H, R, xb, z, Hn = _sequential_case(seed)
    store = (lambda t: tuple(t)) if stored else None
    xs, Ps, innov, nis, det = sequential_update(list(xb), _lists(P), list(z), Hn, list(np.diag(R)), store)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    nu = z - H @ xb
    np.testing.assert_allclose(np.array(xs, float), xb + K @ nu, rtol=0, atol=1e-12 * np.abs(xb + K @ nu).max())
    got = np.array(Ps, float)
    np.testing.assert_allclose(got, P - K @ S @ K.T, rtol=0, atol=1e-12 * np.abs(P).max())
    assert np.array_equal(got, got.T)
    np.testing.assert_allclose(np.array(innov, float), nu, rtol=1e-14, atol=0)
    np.testing.assert_allclose(float(nis), nu @ np.linalg.solve(S, nu), rtol=1e-11)
    np.testing.assert_allclose(float(det), np.linalg.det(S), rtol=1e-11)


def test_sequential_update_of_an_invalid_row_changes_nothing():
    """delta = 0 makes the range row's h zero (the flat step's sanitised invalid step): that row
    leaves x and P as they were, and the velocity rows update as alone."""
    from circumnav_jax.estimation.relative_kf_equations import sequential_update
    from circumnav_jax.numerics import smallmat

    P, H, R, xb, z, Hn = _sequential_case(1)
    Z = smallmat.ZERO
    Hn[0] = [0.0, 0.0, Z, Z]
    xs, Ps, _, _, _ = sequential_update(list(xb), _lists(P), list(z), Hn, list(np.diag(R)))
    Hv, Rv = H[1:], R[1:, 1:]
    Kv = P @ Hv.T @ np.linalg.inv(Hv @ P @ Hv.T + Rv)
    np.testing.assert_allclose(np.array(xs, float), xb + Kv @ (z[1:] - Hv @ xb), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(Ps, float), P - Kv @ Hv @ P, rtol=0, atol=1e-12 * np.abs(P).max())
