"""Setup of the real-uwb study: its variants (lever arms, Gaussian ranges, ...), configuration and constants."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from circumnav_jax.datasets import miluv

from circumnav_jax.estimation.range_initialisation import InitParams
from circumnav_jax.estimation.relative_kf import RelFilterParams
from circumnav_jax.estimation.vio_clock_kf import EventParams
from circumnav_jax.studies.relative_localization.setup import LABELS as _SIM_LABELS
from circumnav_jax.studies.relative_localization.setup import METHODS as PAPER_METHODS

__all__ = ["LABELS", "METHODS", "PAPER_METHODS", "RHO_MIN", "SIM_TABLE_I_FALLBACK", "VARIANTS", "StudyConfig",
           "Variant", "prior_event_params", "INIT_PARAMS", "MIN_BASELINE_S", "UWB_SIGMA_PRIOR"]

METHODS = PAPER_METHODS + ("range_ekf",)
"""The paper's four filters (on the VIO clock) and the range-EKF baseline."""

LABELS = dict(_SIM_LABELS, range_ekf="range EKF")

RHO_MIN = 0.1
"""Smallest planar range (m) kept when d^2 - h^2 is tiny or negative (noise at close range)."""

UWB_SIGMA_PRIOR = 0.15
"""A priori range error std (m): a typical DW1000 two-way-ranging figure, not read from this data."""

INIT_PARAMS = InitParams(range_var=UWB_SIGMA_PRIOR ** 2)
"""The grid posterior's settings (start when its major-axis std is below 0.3 m after 3 ranges)."""

SIM_TABLE_I_FALLBACK = {
    # circumnav study relative-localization --trials 1000 --seed 0 (the docs/results.md table, float64)
    "rls": {"rmse": 0.83, "rmse_steady": 0.21},
    "kf": {"rmse": 0.97, "rmse_steady": 0.45},
    "modified_kf": {"rmse": 0.98, "rmse_steady": 0.36},
    "bias_compensated_kf": {"rmse": 0.89, "rmse_steady": 0.31},
}
"""The simulation study's Table I (used when docs/results.md is not next to the package)."""

_TABLE_LABELS = {"RLS": "rls", "KF": "kf", "modified KF": "modified_kf",
                  "bias-compensated KF (ours)": "bias_compensated_kf"}


MIN_BASELINE_S = 1.0
"""The KFs' and RLS's minimum time between the two ranges of a pseudo-measurement (s)."""


def prior_event_params(vio_sigma: float = 0.01, dtype=np.float64, min_baseline: float = MIN_BASELINE_S) -> dict:
    """Per method, the noise assumed before seeing any data (the ``--noise prior`` run and the
    noise fit's starting point), per 0.1 s period:

    * Sigma_delta = Sigma*_1,2 = 2 vio_sigma^2 (the relative VIO noise; the VIO is simulated, so
      this is known), Q = diag(1e-5, 1e-5, 0.5, 0.5) (the position moves with the velocity;
      the velocity may change by about 0.7 m/s per period: a quadrotor's accelerations);
    * sigma_range = UWB_SIGMA_PRIOR^2, Sigma*_0 = 0.01 m^4 (a floor); RLS forgetting 0.999 per
      period (a 100 s memory: the VIO drift is slow); the EKF's Q adds 1e-5 m^2 per period to the VIO's;
    * Huber threshold 2 prior standard deviations on every range update (long-tailed errors);
    * the KFs and RLS pair ranges at least ``min_baseline`` s apart (at 10 Hz consecutive
      ranges carry almost no information in their difference; 1 s leaves the sparse sample's
      median gap of 1.4 s alone).
    """
    sd = 2.0 * vio_sigma ** 2
    rel = RelFilterParams(q=np.array([1e-5, 1e-5, 0.5, 0.5], dtype), sigma_star=np.array([0.01, sd, sd], dtype),
                          sigma_delta=np.array([sd, sd], dtype), a=np.asarray(0.05, dtype), p0=np.asarray(1.0, dtype),
                          rls_lambda=np.asarray(0.999, dtype), rls_p0=np.asarray(100.0, dtype))
    base = EventParams(rel=rel, sigma_range=np.asarray(UWB_SIGMA_PRIOR ** 2, dtype), gate=np.asarray(np.inf, dtype),
                       huber=np.asarray(2.0, dtype), period=np.asarray(0.1, dtype), init_p0=np.asarray(1.0, dtype),
                       min_baseline=np.asarray(min_baseline, dtype))
    out = {m: base for m in METHODS}
    out["range_ekf"] = base._replace(rel=rel._replace(q=np.array([1e-5, 1e-5, 0.0, 0.0], dtype)))
    return out


VARIANTS = {
    # name: (description, changes). Changes: gauss_ranges (1: gt_range + N(0, sigma^2) instead of the
    # real ranges), gauss_sigma (m; default the real data's robust sigma), lever_on (0: lever arms
    # ignored), grid_start (0: x_hat_0 = 0, the paper's start), vio_sigma, vio_bias (VIO noise),
    # dense (a synthetic range at every 0.1 s grid point), noise ("prior": the a-priori noise
    # instead of the fitted one), robust (0: no Huber weight)
    "real": ("real ranges, lever arms in the model, started from the grid posterior (headline)", {}),
    "paper_start": ("real ranges, x_hat_0 = 0 (the paper's start; no initialisation)", {"grid_start": 0.0}),
    "prior_noise": ("real ranges, the a-priori noise (not fitted)", {"noise": "prior"}),
    "no_robust": ("real ranges, no Huber weight on the range updates", {"robust": 0.0}),
    "lever_ignored": ("real ranges, lever arms ignored (tag ranges as centre ranges)", {"lever_on": 0.0}),
    "gaussian_ranges": ("gt_range + Gaussian noise of the real robust sigma at the real event times (no outliers)",
                        {"gauss_ranges": 1.0}),
    "vio_bias": ("real ranges, VIO velocity bias N(0, 0.02 m/s) per drone and axis", {"vio_bias": 0.02}),
    "perfect_data": ("gt_range at the real event times, no VIO noise (model error only)",
                     {"gauss_ranges": 1.0, "gauss_sigma": 0.0, "vio_sigma": 0.0}),
    "dense_gaussian_ranges": ("synthetic centre ranges every 0.1 s on the real trajectories, Gaussian noise of the "
                              "real robust sigma (the simulation's filter rate; no sparsity, no outliers)",
                              {"gauss_ranges": 1.0, "dense": True}),
}


class StudyConfig(NamedTuple):
    seeds: int = 50
    seed: int = 0
    data_dir: str | None = None  # default: $CIRCUMNAV_MILUV_DIR or the packaged copy (circumnav_jax/data/miluv)
    experiment: str = miluv.DEFAULT_EXPERIMENT
    period: float = 0.1  # VIO / evaluation period, and the period the filter parameters are given for
    burn_in_s: float = 30.0
    outlier_m: float = 0.5  # |range error| above this counts as an outlier
    variants: bool = True
    chunk_size: int = 50
    noise: str = "fitted"  # "fitted": ML noise fit, each pair's from the other pairs; "prior"; or a fit-noise JSON path
    fit_steps: int = 120  # optax (Adam, 0.05 on the log-variances) steps of each noise fit
    fit_seeds: int = 2  # VIO-noise draws the fit's likelihood averages over (apart from the study's seeds)


class Variant(NamedTuple):
    """Array switches of one run (one compiled function serves all variants).

    gauss_ranges: 1 to replace the real ranges by gt_range + N(0, gauss_sigma^2).
    lever_on: 1 lever arms in the measurement model, 0 ignored.
    gauss_sigma: the Gaussian ranges' std (m).
    grid_start: 1 started from the grid posterior, 0 from x_hat_0 = 0.
    """

    gauss_ranges: jnp.ndarray
    lever_on: jnp.ndarray
    gauss_sigma: jnp.ndarray
    grid_start: jnp.ndarray
