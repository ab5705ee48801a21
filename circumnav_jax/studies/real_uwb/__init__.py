"""Study ``real-uwb``: the relative-localization filters on real UWB ranges (MILUV layout).

Data: any experiment directory in the MILUV layout (``--data DIR --experiment NAME``); the
default is the shipped sample ``cirObstacles_3_random_0`` (three quadrotors among obstacles,
about 75 s; :mod:`circumnav_jax.datasets.miluv`). For each drone pair (i, j), i < j, the
filters estimate the planar relative position p_ij = p_i - p_j in the motion-capture axes,
with the relative height known. Truth: motion capture.

Design (all choices general, none tuned on this flight):

* The filters run on the VIO clock (:mod:`circumnav_jax.estimation.vio_clock_kf`): one step
  per sample of the time base (the 10 Hz grid and the range instants), each range taken when
  it arrives (0.13-9.4 s apart here), y and H from the tag displacement accumulated since the
  pair's previous range, the lever arms of the tags in the measurement model, process noise
  scaled with the elapsed time. The range EKF (|p + l|, :mod:`circumnav_jax.estimation.range_ekf`)
  is the baseline beside the paper's four. Range updates carry a Huber weight (2 sigma).
* Initialisation: until the grid posterior over the ranges so far has a major-axis standard
  deviation below 0.3 m (:mod:`circumnav_jax.estimation.range_initialisation`) the pair's
  estimate is that posterior; then every filter starts from it. The paper's x_hat_0 = 0 is
  the ``paper_start`` variant.
* Noise: fitted by maximum marginal likelihood (optax), each pair's noise on the other pairs'
  ranges (:mod:`circumnav_jax.studies.real_uwb.noise_fit`); ``noise="prior"`` uses the
  a-priori values of :func:`~circumnav_jax.studies.real_uwb.setup.prior_event_params`.
* VIO: motion capture plus simulated VIO noise (the sample has none): per drone a Brownian
  motion with std ``params.noise.vio_sigma`` per 0.1 s per axis. Seed s of S uses
  fold_in(PRNGKey(seed), s); CIs are over these seeds only (one real flight).
* Metric: RMSE over the 10 Hz grid from the pair's first range ("whole") and from 30 s after
  it ("steady"); dead reckoning = x_hat_0 = 0 at the first range, then VIO only.

Variants (:data:`VARIANTS`, same VIO draws) separate the causes: the paper's start, the
a-priori noise, no Huber weight, lever arms ignored, Gaussian ranges, VIO bias, perfect
data, and synthetic ranges every 0.1 s.

Modules: ``setup`` (constants, configuration, a-priori noise), ``data`` (the recording's
preparation), ``per_trial`` (one trial), ``noise_fit`` (the likelihood fit), ``report``
(figures and report.md), ``study`` (``run``).
"""

from circumnav_jax.studies.real_uwb.data import (
    PairArrays,
    center_range,
    dense_arrays,
    fixed_period_usable_updates,
    planar_range,
    prepare,
    range_error_stats,
    takeoff_time,
)
from circumnav_jax.studies.real_uwb.per_trial import trial
from circumnav_jax.studies.real_uwb.setup import (
    LABELS,
    METHODS,
    RHO_MIN,
    SIM_TABLE_I_FALLBACK,
    VARIANTS,
    StudyConfig,
    Variant,
)
from circumnav_jax.studies.real_uwb.study import main_summary, run, simulated_table_i

__all__ = ["LABELS", "METHODS", "PairArrays", "RHO_MIN", "SIM_TABLE_I_FALLBACK", "StudyConfig", "VARIANTS",
           "Variant", "center_range", "dense_arrays", "fixed_period_usable_updates", "main_summary",
           "planar_range", "prepare", "range_error_stats", "run", "simulated_table_i", "takeoff_time",
           "trial"]
