"""Monte-Carlo summary statistics against closed forms and simulation."""

import numpy as np
from scipy import stats

from circumnav_jax.experiment import metrics


def test_chi2_mean_bounds_cover_the_mean_of_chi2_samples():
    # 2000 repetitions of the mean of 100 chi2(2) samples: the 95 % bounds should hold
    # ~95 % of them; tolerance 3 binomial standard errors (sqrt(.95 * .05 / 2000) = 0.5 %)
    rng = np.random.default_rng(0)
    lo, hi = metrics.chi2_mean_bounds(2, 100)
    means = rng.chisquare(2, size=(2000, 100)).mean(1)
    cover = np.mean((means >= lo) & (means <= hi))
    assert abs(cover - 0.95) < 3 * np.sqrt(0.95 * 0.05 / 2000)
    assert lo < 2.0 < hi


def test_mean_ci_coverage():
    rng = np.random.default_rng(1)
    hits = 0
    for _ in range(1000):
        x = rng.normal(1.0, 2.0, size=40)
        _, lo, hi = metrics.mean_ci(x)
        hits += lo <= 1.0 <= hi
    assert abs(hits / 1000 - 0.95) < 3 * np.sqrt(0.95 * 0.05 / 1000)


def test_paired_difference_detects_shift_and_matches_ttest():
    rng = np.random.default_rng(2)
    base = rng.normal(size=200)
    a, b = base + 0.1 + 0.05 * rng.normal(size=200), base
    r = metrics.paired_difference(a, b)
    assert r["ci"][0] > 0 and abs(r["mean"] - 0.1) < 0.02
    assert np.isclose(r["p_value"], stats.ttest_rel(a, b).pvalue)


def test_rmse_ci_and_radial_error():
    mse = np.array([1.0, 4.0, 9.0, 16.0])
    r, lo, hi = metrics.rmse_ci(mse)
    assert np.isclose(r, np.sqrt(7.5)) and lo <= r <= hi
    p = np.array([[3.0, 4.0]])
    assert np.allclose(np.asarray(metrics.radial_error(0.9 * p, p)), -0.5)
    comp = np.asarray(metrics.error_components(np.array([[3.0, 5.0]]), p))
    assert np.allclose(comp, [[0.8, 0.6]])


def test_nees_2d_matches_dense_solve():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(5, 2, 2))
    P = A @ A.transpose(0, 2, 1) + np.eye(2)
    e = rng.normal(size=(5, 2))
    want = np.einsum("ni,nij,nj->n", e, np.linalg.inv(P), e)
    got = np.asarray(metrics.nees_2d(e, np.zeros_like(e), P))
    assert np.allclose(got, want)
