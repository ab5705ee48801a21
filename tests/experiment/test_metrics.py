"""Monte-Carlo summary statistics against closed forms and simulation."""

import numpy as np
import pytest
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


# ---- consistency: time-pooled ANEES and per-instant coverage ---------------------------

def _ar_nees(rng, trials, steps, a, scale=1.0, dof=2):
    """NEES of consistent errors correlated in time: e_k = a e_{k-1} + sqrt(1 - a^2) w_k
    (stationary N(0, I), so each NEES_k = |scale e_k|^2 is chi2(dof) when scale = 1; the
    correlation time of the NEES is (1 + a^2) / (1 - a^2) steps)."""
    e = np.empty((trials, steps, dof))
    x = rng.standard_normal((trials, dof))
    for k in range(steps):
        x = a * x + np.sqrt(1 - a * a) * rng.standard_normal((trials, dof))
        e[:, k] = x
    return np.sum((scale * e) ** 2, -1)


def test_pooled_anees_is_the_t_interval_over_trials_and_the_ratio_estimator():
    rng = np.random.default_rng(10)
    nees = rng.chisquare(2, size=(30, 50))
    r = metrics.pooled_anees(nees.sum(1), 50, 2)
    per_trial = nees.mean(1)  # equal counts: the t interval of the per-trial time means
    h = stats.t.ppf(0.975, 29) * per_trial.std(ddof=1) / np.sqrt(30)
    assert np.isclose(r["anees"], per_trial.mean(), rtol=1e-12)
    assert np.allclose(r["ci"], [per_trial.mean() - h, per_trial.mean() + h], rtol=1e-12)
    assert r["trials"] == 30 and r["dof"] == 2
    # unequal counts (a phase): ratio of sums, delta-method variance var(S) - 2 R cov(S, n) + R^2 var(n)
    n = rng.integers(0, 40, size=30)
    S = np.array([rng.chisquare(2, k).sum() for k in n])
    r = metrics.pooled_anees(S, n, 2)
    k = n > 0
    R = S[k].sum() / n[k].sum()
    c = np.cov(S[k], n[k])
    se = np.sqrt((c[0, 0] - 2 * R * c[0, 1] + R * R * c[1, 1]) / k.sum()) / n[k].mean()
    h = stats.t.ppf(0.975, k.sum() - 1) * se
    assert r["trials"] == k.sum() and np.isclose(r["anees"], R, rtol=1e-12)
    assert np.allclose(r["ci"], [R - h, R + h], rtol=1e-10)
    assert metrics.pooled_anees([3.0], [2], 2)["verdict"] == "undetermined"


def test_pooled_anees_ci_covers_dof_on_correlated_errors_where_the_naive_bound_fails():
    """200 repetitions of 40 trials x 200 steps of consistent errors whose NEES has an
    integrated correlation time of (1 + a^2) / (1 - a^2) = 9.5 steps (a = 0.9). The t interval
    over trials must contain 2 in 95 % of them: tolerance 3 binomial standard errors
    (sqrt(.95 .05 / 200) = 1.5 %). The naive chi2(M T 2)/(M T) bounds treat the 8000
    correlated values as independent: the mean's SD is sqrt(9.5) times what they assume, so
    they hold with probability about 2 Phi(1.96 / sqrt(9.5)) - 1 = 0.48 (measured 0.44-0.50
    over four seeds); asserted < 0.65, 5 binomial standard errors above 0.48."""
    rng = np.random.default_rng(11)
    R, M, T = 200, 40, 200
    hit = naive = 0
    lo_n, hi_n = metrics.chi2_mean_bounds(2, M * T)
    for _ in range(R):
        nees = _ar_nees(rng, M, T, 0.9)
        hit += metrics.pooled_anees(nees.sum(1), T, 2)["verdict"] == "consistent"
        naive += lo_n <= nees.mean() <= hi_n
    assert abs(hit / R - 0.95) < 3 * np.sqrt(0.95 * 0.05 / R), hit / R
    assert naive / R < 0.65, naive / R


@pytest.mark.parametrize("scale, verdict, side", [(1.5, "optimistic", "above"), (1 / 1.5, "pessimistic", "below")])
def test_scaled_errors_are_flagged(scale, verdict, side):
    """Errors 1.5 times larger (smaller) than the covariance says: NEES x 2.25 (/ 2.25),
    many standard errors away at 40 trials, so the verdict is certain, and every instant
    (per-instant bounds about +-20 % at 40 trials) lies on that side."""
    nees = _ar_nees(np.random.default_rng(12), 40, 200, 0.9, scale)
    assert metrics.pooled_anees(nees.sum(1), 200, 2)["verdict"] == verdict
    c = metrics.instant_coverage(nees, 2)
    assert not c["ok"] and c["coverage"] < 0.05 and c[side] > 0.95, c


def test_instant_anees_bounds_follow_the_number_of_trials_in_the_phase():
    rng = np.random.default_rng(13)
    nees = rng.chisquare(2, size=(20, 6))
    mask = np.zeros((20, 6), bool)
    mask[:10, 0] = True
    mask[:, 1] = True
    mask[:3, 2] = True
    r = metrics.instant_anees(nees, 2, mask=mask, min_trials=5)
    assert list(r["n"]) == [10, 20, 3, 0, 0, 0] and list(r["used"]) == [True, True, False, False, False, False]
    assert np.isclose(r["anees"][0], nees[:10, 0].mean()) and np.isclose(r["anees"][1], nees[:, 1].mean())
    assert np.allclose([r["lo"][0], r["hi"][0]], metrics.chi2_mean_bounds(2, 10))
    assert np.allclose([r["lo"][1], r["hi"][1]], metrics.chi2_mean_bounds(2, 20))
    assert np.all(np.isnan(r["anees"][2:])) and not r["inside"][2:].any()


def test_effective_sample_size_of_white_and_ar1_series():
    """White noise: n_eff = n; AR(1) with a = 0.9: tau = (1 + a) / (1 - a) = 19. Geyer's
    estimate on 20000 samples is within 10 % (white) and 25 % (AR(1)) of these (its relative
    SD there is a few per cent)."""
    rng = np.random.default_rng(14)
    n = 20000
    assert abs(metrics.effective_sample_size(rng.standard_normal(n)) / n - 1) < 0.1
    x = np.empty(n)
    x[0] = rng.standard_normal()
    for k in range(1, n):
        x[k] = 0.9 * x[k - 1] + np.sqrt(1 - 0.81) * rng.standard_normal()
    assert abs(metrics.effective_sample_size(x) / (n / 19.0) - 1) < 0.25
    assert metrics.effective_sample_size(np.ones(10)) == 10


def test_instant_coverage_of_consistent_errors_is_near_the_level_within_its_tolerance():
    """100 repetitions of 60 trials x 300 instants of correlated consistent errors: the mean
    coverage is 0.95 within 3 standard errors of the mean over repetitions, and the stated
    tolerance holds in at least 90 % of them (it errs wide by construction: measured 100 %
    here; an honest 95 % tolerance would hold in 95 %)."""
    rng = np.random.default_rng(15)
    cov, ok = [], 0
    for _ in range(100):
        c = metrics.instant_coverage(_ar_nees(rng, 60, 300, 0.9), 2)
        cov.append(c["coverage"])
        ok += c["ok"]
    cov = np.array(cov)
    assert abs(cov.mean() - 0.95) < 3 * cov.std(ddof=1) / np.sqrt(cov.size), cov.mean()
    assert ok >= 90, ok


def test_proportion_ci_is_exact_at_the_edges():
    """Clopper-Pearson at n of n successes has the closed form lower = (alpha/2)^(1/n)
    (and 0 of n upper = 1 - (alpha/2)^(1/n)); a Wald interval would give [1, 1] and [0, 0]."""
    from circumnav_jax.experiment import metrics as mx

    for n in (4, 20, 200):
        lo, hi = mx.proportion_ci(n, n)
        assert hi == 1.0 and abs(lo - 0.025 ** (1 / n)) < 1e-9
        lo, hi = mx.proportion_ci(0, n)
        assert lo == 0.0 and abs(hi - (1 - 0.025 ** (1 / n))) < 1e-9
    lo, hi = mx.proportion_ci(10, 20)  # symmetric about 1/2
    assert abs((lo + hi) - 1.0) < 1e-12 and lo < 0.5 < hi
