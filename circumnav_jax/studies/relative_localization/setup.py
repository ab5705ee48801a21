"""Setup of the relative-localization study: methods, labels, the paper's Table I, the hypotheses' settings."""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from circumnav_jax.sim.scenario import Params

__all__ = ["METHODS", "PAPER_RMSE", "StudyConfig"]


METHODS = ("rls", "kf", "modified_kf", "bias_compensated_kf")

SENSITIVITY = {
    # extra rows: (filter, which Sigma_delta)
    "bias_compensated_kf_paper_sigma": ("bias_compensated_kf", "paper"),
    "modified_kf_calibrated_sigma": ("modified_kf", "calibrated"),
}

LABELS = {
    "rls": "RLS", "kf": "KF", "modified_kf": "modified KF (paper)",
    "bias_compensated_kf": "bias-compensated KF",
    "bias_compensated_kf_paper_sigma": "bias-compensated KF, paper Sigma_delta",
    "modified_kf_calibrated_sigma": "modified KF, calibrated Sigma_delta",
}

PAPER_RMSE = {"rls": 0.63, "kf": 0.43, "modified_kf": 0.22}

HYPOTHESES = {
    "h1_correlated_uwb": dict(uwb_bias_sigma=0.10, uwb_bias_tau=2.0),
    "h2_vio_bias": dict(vio_bias=0.02),
    "h3_vio_bias_strong": dict(vio_bias=0.05),
}

HYPOTHESIS_TEXT = {
    "h1_correlated_uwb": "time-correlated UWB error (Ornstein-Uhlenbeck, sigma 0.10 m, tau 2 s, per link)",
    "h2_vio_bias": "VIO velocity bias (N(0, 0.02 m/s) per axis, per quadrotor and trial)",
    "h3_vio_bias_strong": "stronger VIO velocity bias (N(0, 0.05 m/s) per axis, per quadrotor and trial)",
}

HYPOTHESIS_SHORT = {"h1_correlated_uwb": "H1: correlated UWB", "h2_vio_bias": "H2: VIO bias 0.02 m/s",
                    "h3_vio_bias_strong": "H3: VIO bias 0.05 m/s"}


class StudyConfig(NamedTuple):
    trials: int = 1000
    seed: int = 0
    hypothesis_trials: int = 200
    chunk_size: int | None = None
    progress: bool | None = None  # tqdm over chunks; default: only when stderr is a terminal


def _all_methods():
    return METHODS + tuple(SENSITIVITY)


def method_filter_params(params: Params) -> dict:
    """Per-method RelFilterParams: the paper's, except Sigma_delta where stated."""
    calibrated = jnp.full(2, 2.0 * params.noise.vio_sigma ** 2, jnp.asarray(params.filt.q).dtype)
    out = {}
    for name in METHODS:
        out[name] = params.filt._replace(sigma_delta=calibrated) if name == "bias_compensated_kf" else params.filt
    for name, (_, which) in SENSITIVITY.items():
        out[name] = params.filt._replace(sigma_delta=calibrated) if which == "calibrated" else params.filt
    return out
