"""Metrics: per-step quantities (JAX, inside the compiled loop) and Monte-Carlo summaries
(NumPy/SciPy, on per-trial values).

Confidence intervals are over independent trials (t intervals; with M >= 30 trials the
normal approximation is fine). RMSE intervals are the interval of the mean squared error
mapped through the square root. NEES/NIS bounds are the two-sided chi-square bounds for
the average of n_samples independent chi-square(dof) variables.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from scipy import stats

__all__ = [
    "squared_error", "radial_error", "error_components", "nees_2d",
    "mean_ci", "rmse_ci", "paired_difference", "chi2_mean_bounds", "fraction_inside",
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


def chi2_mean_bounds(dof: int, n_samples: int, level: float = 0.95):
    """Two-sided bounds for the mean of n_samples chi-square(dof) variables: chi2(n dof)/n."""
    alpha = 1.0 - level
    lo = stats.chi2.ppf(alpha / 2, n_samples * dof) / n_samples
    hi = stats.chi2.ppf(1 - alpha / 2, n_samples * dof) / n_samples
    return float(lo), float(hi)


def fraction_inside(values, bounds):
    v = np.asarray(values)
    return float(np.mean((v >= bounds[0]) & (v <= bounds[1])))
