"""Setup of the real-uwb study: its variants (lever arms, Gaussian ranges, ...), configuration and constants."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from circumnav_jax.datasets import miluv
from circumnav_jax.studies.relative_localization.setup import LABELS, METHODS  # the methods compared, as in simulation

__all__ = ["LABELS", "METHODS", "RHO_MIN", "SIM_TABLE_I_FALLBACK", "VARIANTS", "StudyConfig", "Variant"]


RHO_MIN = 0.1
"""Smallest planar range (m) kept when d^2 - h^2 is tiny or negative (noise at close range)."""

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

LEVER_IGNORE, LEVER_ESTIMATE, LEVER_TRUE = 0, 1, 2

VARIANTS = {
    # name: (description, changes). Changes: gauss_ranges (1: gt_range + N(0, sigma^2) instead of the
    # real ranges), gauss_sigma (m; default the real data's robust sigma), lever_mode, vio_sigma,
    # vio_bias (params.noise), dense (a synthetic range at every 0.1 s grid point instead of the events)
    "real": ("real ranges, lever arms along the filter's own direction (headline)", {}),
    "lever_ignored": ("real ranges, lever arms ignored (rho_k used as the centre range)",
                      {"lever_mode": LEVER_IGNORE}),
    "lever_true_direction": ("real ranges, lever arms along the true direction (oracle)",
                             {"lever_mode": LEVER_TRUE}),
    "gaussian_ranges": ("gt_range + Gaussian noise of the real robust sigma at the real event times (no outliers)",
                        {"gauss_ranges": 1.0}),
    "unscaled_params": ("real ranges, the per-0.1 s Q, Sigma*, Sigma_delta used per event unscaled",
                        {"scale_params": 0.0}),
    "vio_bias": ("real ranges, VIO velocity bias N(0, 0.02 m/s) per drone and axis", {"vio_bias": 0.02}),
    "perfect_data": ("gt_range at the real event times, no VIO noise, true lever direction (model error only)",
                     {"gauss_ranges": 1.0, "gauss_sigma": 0.0, "vio_sigma": 0.0, "lever_mode": LEVER_TRUE}),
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


class Variant(NamedTuple):
    """Array switches of one run (one compiled function serves all variants).

    gauss_ranges: 1 to replace the real ranges by gt_range + N(0, gauss_sigma^2).
    lever_mode: 0 ignore the lever arms, 1 along the filter's prior direction, 2 true direction.
    scale_params: 1 to scale the per-0.1 s filter parameters to each step (:func:`~circumnav_jax.studies.real_uwb.per_trial.event_params`),
      0 to use them per event as they are.
    """

    gauss_ranges: jnp.ndarray
    lever_mode: jnp.ndarray
    gauss_sigma: jnp.ndarray
    scale_params: jnp.ndarray
