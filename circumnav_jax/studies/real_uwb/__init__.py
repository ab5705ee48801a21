"""Study ``real-uwb``: the four relative-localization filters on real UWB ranges (MILUV).

Data: the MILUV sample ``cirObstacles_3_random_0`` (three quadrotors among obstacles, about
75 s; :mod:`circumnav_jax.datasets.miluv`). For each drone pair (i, j), i < j, the filters estimate
the planar relative position p_ij = p_i - p_j (the paper's convention, eq:relative_displacement;
"drone j seen from i" is -p_ij, the RMSE is the same) in the motion-capture (world) axes,
with the relative height known. Truth: motion capture.

Design choices (all measured against, none tuned on, the real data):

* Filter period = the interval between consecutive range events of the pair (event-driven
  steps, Delta t_k = t_k - t_{k-1}, 0.13 .. 9.4 s, median about 1.4 s). A fixed 0.1 s period
  with NaN where no range arrived does not work with these filters: the pseudo-measurement
  y_ij,k = (d_k^2 - d_{k-1}^2 - ||delta_k||^2)/2 (eq:relative_measurement_uav) needs ranges
  at both ends of the step, and a NaN range at k-1 makes step k prediction-only
  (``STATUS_NO_PREVIOUS_RANGE``); with isolated ~1 Hz ranges almost no step would update
  (the count is in results.json, ``fixed_period_usable_updates``). The filters' ``dt`` is
  a traced value, so one compiled step serves every interval; the per-0.1 s parameters of
  the simulation study are scaled with n_k = Delta t_k / 0.1 s: Q_k = n_k Q,
  Sigma*_k = diag(Sigma*_0, n_k Sigma*_1, n_k Sigma*_2), Sigma_delta,k = n_k Sigma_delta
  (white per-period noise adds up over n_k periods); a (tanh(a k)) and the RLS forgetting
  factor count events. u_ij = 0 (no control inputs in the data). Algorithm 1 is not applied:
  its 3-sigma gate against the last kept value and its EWM assume 200 Hz samples, and
  between ranges 1-8 s apart the true range changes by metres; the filters see every
  real range, outliers included.
* Ranges: the dataset's calibrated ``range`` between tag a on i and tag b on j. The known
  relative height of the two tags h_k (motion capture + lever arms in tags.yaml) gives the
  planar tag-to-tag range rho_k = sqrt(d_k^2 - h_k^2) (clipped at ``RHO_MIN``). The tags
  sit up to 0.45 m apart in the plane, so the tag-to-tag vector is p_ij + l_k with the
  planar lever l_k = (C_i a - C_j b)_xy, known to the drones (own attitude, the
  neighbour's sent with its VIO). The filters estimate the centre-to-centre p_ij: each
  step converts rho_k to a centre range along the filter's own prior direction
  u = (phat_{k-1} + delta_k)/||.||: solving ||r u + l_k|| = rho_k,
  r = -u'l_k + sqrt(rho_k^2 - ||l_k||^2 + (u'l_k)^2) (:func:`center_range`).
* VIO: relative displacements from motion capture plus simulated VIO noise: per drone a
  Brownian motion whose 0.1 s increments have std ``params.noise.vio_sigma`` (0.01 m, the
  library's default per filter period) per axis, sampled at the union of the 10 Hz grid and
  the event times, shared by the drone's pairs; optionally a constant velocity bias
  (``vio_bias``, sensitivity row). S seeds: seed s uses fold_in(PRNGKey(seed), s).
* Metric: the estimate every 0.1 s between events is the last posterior moved by the
  relative VIO since then (what a drone would fly on); RMSE over the 10 Hz grid from the
  pair's first to last range ("whole run") and from 30 s after its first range ("steady",
  the simulation study's burn-in). CIs are over VIO-noise seeds only: there is one real
  flight, so the range errors are one fixed realisation (the three pairs are three).

Variants (:data:`VARIANTS`, same VIO draws, one compiled function) separate the causes:
lever arms ignored / along the true direction; Gaussian ranges of the real robust sigma at
the real times (no outliers); perfect data (model error only); unscaled parameters; VIO
bias; and synthetic ranges every 0.1 s on the real trajectories (no sparsity).

Why the KFs and RLS part ways here (measured, see the report): with steps of seconds the
displacement between ranges is metres, and two approximations of the paper's KFs that are
negligible at 0.1 s dominate: y_ij,k = p_{k-1}'delta_k is used as p_k'delta_k (an offset of
||delta_k||^2; the bias-compensated KF's consistent index removes it) and the
constant-velocity prediction p_k = p_{k-1} + dt v_{k-1} lags a velocity change within the
interval. RLS carries p = theta + sum(delta) and has neither.

Modules: ``setup`` (constants, configuration, scenario), ``data`` (the recording's preparation),
``per_trial`` (one trial), ``report`` (figures and REPORT.md), ``run`` (the study: trials, summary,
outputs). The trial and the report read the setup, never each other.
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
from circumnav_jax.studies.real_uwb.per_trial import event_params, run_events, trial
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
           "Variant", "center_range", "dense_arrays", "event_params", "fixed_period_usable_updates", "main_summary",
           "planar_range", "prepare", "range_error_stats", "run", "run_events", "simulated_table_i", "takeoff_time",
           "trial"]
