"""Study ``relative-localization``: the paper's Table I and Fig. 5 in simulation (Sec. V-A).

Two quadrotors on a 2 m circle about the origin, symmetric, 30 s a revolution, 90 s;
filters with Q = 0.0002 I, Sigma* = diag(0.025, 0.002, 0.002), Sigma_delta = diag(0.002,
0.002), xhat_0 = 0, P_0 = I, a = 0.05 (DESIGN.md). All methods run on the same simulated
measurements of each trial (common random numbers) and are compared with paired
statistics. "Steady" metrics exclude one revolution (30 s) of burn-in.

The bias-compensated KF subtracts the displacement noise explicitly, so it is run with
Sigma_delta calibrated to the simulated VIO noise (2 vio_sigma^2 per axis for the
difference of two quadrotors); its run with the paper's Sigma_delta, and the modified KF
with the calibrated one, are reported as sensitivity rows.

Two hypotheses for why RLS can beat the KFs in simulation but not in the paper's real
flights are tested by re-running the study with (H1) time-correlated UWB errors and (H2)
VIO velocity bias.

Modules: ``setup`` (constants, configuration, scenario), ``per_trial`` (one trial), ``report``
(figures and REPORT.md), ``study`` (the study: trials, summary, outputs), ``sweep`` (its sweep
adapter). The trial and the report read the setup, never each other.
"""

from circumnav_jax.studies.relative_localization.study import main_summary, run
from circumnav_jax.studies.relative_localization.setup import (
    HYPOTHESES,
    HYPOTHESIS_SHORT,
    HYPOTHESIS_TEXT,
    LABELS,
    METHODS,
    PAPER_RMSE,
    SENSITIVITY,
    StudyConfig,
    method_filter_params,
)
from circumnav_jax.studies.relative_localization.per_trial import trial

__all__ = ["HYPOTHESES", "HYPOTHESIS_SHORT", "HYPOTHESIS_TEXT", "LABELS", "METHODS", "PAPER_RMSE", "SENSITIVITY",
           "StudyConfig", "main_summary", "method_filter_params", "run", "trial"]
