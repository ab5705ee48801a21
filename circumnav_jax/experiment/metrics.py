"""Metrics: per-step quantities (JAX, inside the compiled loop) and Monte-Carlo summaries
(NumPy/SciPy, on per-trial values).

Confidence intervals are over independent trials (t intervals; with M >= 30 trials the
normal approximation is fine). RMSE intervals are the interval of the mean squared error
mapped through the square root. NEES/NIS bounds are the two-sided chi-square bounds for
the average of n_samples *independent* chi-square(dof) variables.

Consistency (NEES) has two valid summaries here, and one invalid one:

* per instant (:func:`instant_anees`, :func:`instant_coverage`): at one time step k the
  NEES of M independent trials (one agent) are i.i.d. chi2(dof) for a consistent filter,
  so M ANEES_k ~ chi2(M dof) and the bounds chi2(M dof)/M hold at every k (Bar-Shalom, Li
  & Kirubarajan 2001, Sec. 5.4.2). The share of instants inside them ("coverage") is then
  near the level; instants are correlated, so its tolerance uses an effective number of
  instants (:func:`effective_sample_size`).
* pooled over time (:func:`pooled_anees`): the trials are the independent units; the
  per-trial time-mean NEES has mean dof for a consistent filter, so the pooled ANEES gets
  a t interval over trials and the filter is called consistent only if dof lies inside.
* invalid: chi2(M N T dof)/(M N T) bounds on the mean over M trials, N agents and T steps.
  They assume M N T independent chi-square values, but a filter's error is correlated in
  time (correlation time ~ 1 / the steady gain, ~100 steps for the relative KF, see
  tests/estimation/test_consistency.py) and agents of one trial share the target and
  exchange information, so the variance of the mean is larger by about the correlation
  time and the naive band is far too narrow (tests/experiment/test_metrics.py measures
  its coverage on correlated consistent errors).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from scipy import stats

__all__ = [
    "squared_error", "radial_error", "error_components", "nees_2d",
    "mean_ci", "rmse_ci", "paired_difference", "proportion_ci", "chi2_mean_bounds", "fraction_inside",
    "consistency_verdict", "pooled_anees", "instant_anees", "instant_coverage", "effective_sample_size",
]


# ---- per step (JAX) -------------------------------------------------------------------

def squared_error(p_hat, p):
    """||phat - p||^2."""
    e = p_hat - p
    return jnp.sum(e * e, axis=-1)


def radial_error(p_hat, p):
    """||phat|| - ||p||: negative when the estimate lies inside the true circle (Fig. 5)."""
    return jnp.sqrt(jnp.sum(p_hat * p_hat, axis=-1)) - jnp.sqrt(jnp.sum(p * p, axis=-1))


def error_components(p_hat, p):
    """Error phat - p resolved along the true radial and tangential directions of p."""
    e = p_hat - p
    r = p / jnp.sqrt(jnp.sum(p * p, axis=-1, keepdims=True))
    t = jnp.stack([-r[..., 1], r[..., 0]], axis=-1)
    return jnp.stack([jnp.sum(e * r, axis=-1), jnp.sum(e * t, axis=-1)], axis=-1)


def nees_2d(p_hat, p, P_pp):
    """Position NEES e' P^-1 e for a 2x2 covariance (chi-square with 2 dof if consistent)."""
    e = p_hat - p
    a, b, d = P_pp[..., 0, 0], P_pp[..., 0, 1], P_pp[..., 1, 1]
    det = a * d - b * b
    return (d * e[..., 0] ** 2 - 2 * b * e[..., 0] * e[..., 1] + a * e[..., 1] ** 2) / det


# ---- Monte-Carlo summaries (NumPy) ------------------------------------------------------

def mean_ci(x, level: float = 0.95, axis: int = 0):
    """Mean and two-sided t confidence interval of the mean along ``axis``."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[axis]
    m = x.mean(axis=axis)
    if n < 2:
        return m, m * np.nan, m * np.nan
    se = x.std(axis=axis, ddof=1) / np.sqrt(n)
    h = stats.t.ppf(0.5 + level / 2, n - 1) * se
    return m, m - h, m + h


def rmse_ci(mse_per_trial, level: float = 0.95):
    """sqrt(mean MSE) with the CI of the mean MSE mapped through sqrt (clipped at 0)."""
    m, lo, hi = mean_ci(mse_per_trial, level)
    return np.sqrt(m), np.sqrt(np.maximum(lo, 0.0)), np.sqrt(hi)


def paired_difference(a, b, level: float = 0.95):
    """Mean of a - b over paired trials, its CI, and the two-sided paired t-test p-value."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    m, lo, hi = mean_ci(d, level)
    p = stats.ttest_1samp(d, 0.0).pvalue if d.size > 1 else np.nan
    return {"mean": float(m), "ci": [float(lo), float(hi)], "p_value": float(p), "n": int(d.size)}


def proportion_ci(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact (Clopper-Pearson) two-sided interval for a success probability from ``successes``
    of ``n`` independent trials. Unlike the Wald interval p +- z sqrt(p(1-p)/n) it does not
    collapse to a point at 0 or n successes (20 of 20 gives [0.832, 1])."""
    from scipy import stats

    r = stats.binomtest(int(successes), int(n)).proportion_ci(confidence_level=level, method="exact")
    return float(r.low), float(r.high)


def chi2_mean_bounds(dof: int, n_samples: int, level: float = 0.95):
    """Two-sided bounds for the mean of n_samples chi-square(dof) variables: chi2(n dof)/n."""
    alpha = 1.0 - level
    lo = stats.chi2.ppf(alpha / 2, n_samples * dof) / n_samples
    hi = stats.chi2.ppf(1 - alpha / 2, n_samples * dof) / n_samples
    return float(lo), float(hi)


def fraction_inside(values, bounds):
    v = np.asarray(values)
    return float(np.mean((v >= bounds[0]) & (v <= bounds[1])))


# ---- consistency: per-instant and time-pooled NEES (module docstring) -------------------

def consistency_verdict(lo, hi, dof) -> str:
    """"consistent" if lo <= dof <= hi; "optimistic" if the whole interval is above dof (the
    errors are larger than the covariance says); "pessimistic" if it is below."""
    if lo > dof:
        return "optimistic"
    if hi < dof:
        return "pessimistic"
    return "consistent"


def pooled_anees(nees_sum, count, dof: int, level: float = 0.95) -> dict:
    """Time-pooled ANEES with a confidence interval over independent trials.

    nees_sum: (M,) per-trial sum of the NEES over the steps (and agents) of a phase;
    count: (M,) or scalar, how many NEES values each sum holds. Trials with count 0 drop out.

    The estimate is the ratio R = sum_i S_i / sum_i n_i (with equal counts: the mean over
    trials of the per-trial time-mean NEES). Trials are i.i.d.; the steps and agents inside
    one trial are not, so they are never treated as independent samples. For a consistent
    filter E[S_i] = dof E[n_i] (each NEES_k has mean dof given anything the filter knows at
    k, e.g. whether the target was visible), so R -> dof. Its standard error is the ratio
    estimator's (Cochran 1977, Sec. 6.4): se = sqrt(sum_i d_i^2 / (M (M - 1))) / mean(n),
    d_i = S_i - R n_i, which with equal counts is the t interval's SD / sqrt(M). The
    interval is R +- t_{M-1} se; the verdict is :func:`consistency_verdict` of it.

    Returns {"anees", "ci", "dof", "trials", "verdict"} (NaN and "undetermined" with fewer
    than two trials).
    """
    S = np.asarray(nees_sum, np.float64).ravel()
    n = np.broadcast_to(np.asarray(count, np.float64), S.shape).ravel()
    keep = n > 0
    S, n = S[keep], n[keep]
    M = int(S.size)
    if M < 2:
        r = float(S.sum() / n.sum()) if M else float("nan")
        return {"anees": r, "ci": [float("nan"), float("nan")], "dof": int(dof), "trials": M,
                "verdict": "undetermined"}
    R = S.sum() / n.sum()
    d = S - R * n
    se = np.sqrt(np.sum(d * d) / (M * (M - 1))) / n.mean()
    h = stats.t.ppf(0.5 + level / 2, M - 1) * se
    lo, hi = float(R - h), float(R + h)
    return {"anees": float(R), "ci": [lo, hi], "dof": int(dof), "trials": M,
            "verdict": consistency_verdict(lo, hi, dof)}


def instant_anees(nees, dof: int, mask=None, level: float = 0.95, min_trials: int = 1) -> dict:
    """Per-instant ANEES over independent trials and its chi-square bounds.

    nees: (M, K) NEES of one agent, trial by instant. mask: (M, K) bool, which samples
    belong to the phase (e.g. target hidden); it must be something the filter knows at
    that instant, so that a consistent filter's NEES is still chi2(dof) given it. At
    instant k with n_k = sum of the mask, n_k ANEES_k ~ chi2(n_k dof) for a consistent
    filter, so the two-sided bounds are chi2.ppf((1 -+ level)/2, n_k dof) / n_k. Instants
    with n_k < min_trials are not used.

    Returns arrays over K: "anees", "n", "lo", "hi", "used", "inside" (used and inside the
    bounds), "above", "below".
    """
    x = np.asarray(nees, np.float64)
    w = np.ones(x.shape, bool) if mask is None else np.asarray(mask, bool)
    n = w.sum(0)
    used = n >= max(int(min_trials), 1)
    ns = np.maximum(n, 1)
    anees = np.where(used, np.where(w, x, 0.0).sum(0) / ns, np.nan)
    a = 1.0 - level
    lo = np.where(used, stats.chi2.ppf(a / 2, ns * dof) / ns, np.nan)
    hi = np.where(used, stats.chi2.ppf(1 - a / 2, ns * dof) / ns, np.nan)
    with np.errstate(invalid="ignore"):
        above, below = used & (anees > hi), used & (anees < lo)
    return {"anees": anees, "n": n, "lo": lo, "hi": hi, "used": used, "inside": used & ~above & ~below,
            "above": above, "below": below}


def effective_sample_size(x) -> float:
    """n / tau for a stationary series x; tau = -1 + 2 sum_m (rho_{2m} + rho_{2m+1}) is the
    integrated autocorrelation time by Geyer's initial positive sequence (Geyer 1992, Stat.
    Sci. 7, Sec. 3.3: sum the pairs while they are positive). At least 1; a constant
    series gives n (nothing to correlate)."""
    x = np.asarray(x, np.float64).ravel()
    n = x.size
    if n < 2:
        return float(n)
    x = x - x.mean()
    v = np.dot(x, x) / n
    if v <= 0:
        return float(n)
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n] / (n * v)
    pairs = acf[: 2 * (n // 2)].reshape(-1, 2).sum(1)
    stop = np.flatnonzero(pairs <= 0)
    s = pairs[: stop[0] if stop.size else pairs.size].sum()
    return float(max(n / max(2.0 * s - 1.0, 1.0), 1.0))


def instant_coverage(nees, dof: int, mask=None, level: float = 0.95, min_trials: int = 1) -> dict:
    """Share of instants whose per-instant ANEES (:func:`instant_anees`) lies inside its
    bounds, with a binomial tolerance.

    For a consistent filter each used instant is inside with probability ``level``, so the
    coverage has mean ``level``; consecutive instants are correlated (the same trials'
    errors persist), so its standard error is the binomial sqrt(level (1 - level) / n_eff)
    with n_eff = :func:`effective_sample_size` of the per-instant ANEES series over the used
    instants (in time order), and ``tolerance`` = z_{(1+level)/2} times it. The ANEES
    series' correlation time is used rather than the inside indicator's: the indicator is a
    thresholded ANEES, less correlated, but its rare outside events make its own estimate
    too short on strongly correlated series (on AR(1) errors with correlation time 100
    steps over 300 instants the indicator's estimate held the tolerance half the time,
    the ANEES series' 96 %); the tolerance errs wide. ``ok``: the
    coverage is within the tolerance of ``level``. ``above`` / ``below``: shares of used
    instants above / below the bounds (which way it fails).
    """
    r = instant_anees(nees, dof, mask, level, min_trials)
    used = r["used"]
    k = int(used.sum())
    if k == 0:
        return {"coverage": float("nan"), "above": float("nan"), "below": float("nan"), "instants": 0,
                "n_eff": 0.0, "tolerance": float("nan"), "ok": False}
    ind = r["inside"][used].astype(np.float64)
    n_eff = effective_sample_size(r["anees"][used])
    tol = float(stats.norm.ppf(0.5 + level / 2) * np.sqrt(level * (1 - level) / n_eff))
    cov = float(ind.mean())
    return {"coverage": cov, "above": float(r["above"][used].mean()), "below": float(r["below"][used].mean()),
            "instants": k, "n_eff": n_eff, "tolerance": tol, "ok": bool(abs(cov - level) <= tol)}
