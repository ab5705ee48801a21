"""Study ``dkf-occlusion``: target estimation under occlusion (paper Sec. V-B, Fig. 7) in simulation.

Two quadrotors circumnavigate the target (2 m, 30 s a revolution, opposite each other,
yaw pointing the camera at the target). A box (1.4 m x 0.2 m, 0.9 m from the target)
hides the target from one quadrotor at a time, for about 7 s a revolution each. Two
variants share one compiled function:

* ``still``: a stationary target (the paper's indoor experiment);
* ``walking``: the target walks at 0.5 m/s and turns by 90 deg (alternately left and
  right, over 2 s) in the middle of every occlusion, while one quadrotor cannot see it;
  the box is carried with the target so the occlusion geometry is the same.

Every agent runs Algorithm 1 and the paper's modified KF to its neighbour on the simulated
UWB/VIO, and the target filters on its stereo measurement and the neighbour's messages:

* ``event_dkf`` -- the paper's event-triggered DKF, literally (eq:direct_measure ... eq:updateDKF);
* ``always_fuse_dkf`` -- neighbours' indirect measurements fused at every step;
* ``ci_dkf`` -- the paper's trigger with covariance intersection for the indirect measurement and
  the consensus (this project's variant: it never counts the neighbour's information twice;
  how consistent it is, is measured, see ``consistency``);
* ``local_kf`` -- own measurements only;
* ``centralized_kf`` -- the oracle with every quadrotor's true position (the lower bound);
* diagnostics ``event_dkf_true_rel`` and ``always_fuse_dkf_true_rel``: the same filters fed
  the *true* relative state (covariance 1e-4 I) instead of the relative filter's estimate,
  which isolates what the relative-localization error costs.

All target filters use the same Q_i0, matched to the simulated disturbances (DESIGN.md:
0.2 m/s^2 per quadrotor, 0.05 m/s^2 target jitter, velocity entries dt^2 (0.2^2 + 0.05^2),
position entries 1e-5); epsilon = 0.5 (the paper gives only 0 < epsilon < 1). Neither is
tuned to favour any method. Metrics exclude 30 s of burn-in (the relative filters start at
xhat_0 = 0, as in the paper, and converge in about a revolution).

Modules: ``setup`` (constants, configuration, scenario), ``per_trial`` (one trial),
``consistency`` (time-pooled ANEES CIs over trials and per-instant coverage), ``report``
(figures and REPORT.md), ``study`` (the study: trials, summary, outputs), ``sweep`` (its sweep
adapter). The trial and the report read the setup, never each other.
"""

from circumnav_jax.studies.dkf_occlusion.study import main_summary, run
from circumnav_jax.studies.dkf_occlusion.setup import (
    ALL,
    BOX,
    DIAGNOSTICS,
    EPSILON,
    FACTORIES,
    GROUPS,
    LABELS,
    METHODS,
    SINCE_BIN_S,
    SINCE_BINS,
    TRUE_REL_VAR,
    VARIANTS,
    StudyConfig,
    default_scenario,
    dkf_params,
    occlusion_centres,
    variant_params,
)
from circumnav_jax.studies.dkf_occlusion.per_trial import trial

__all__ = ["ALL", "BOX", "DIAGNOSTICS", "EPSILON", "FACTORIES", "GROUPS", "LABELS", "METHODS", "SINCE_BINS",
           "SINCE_BIN_S", "StudyConfig", "TRUE_REL_VAR", "VARIANTS", "default_scenario", "dkf_params",
           "main_summary", "occlusion_centres", "run", "trial", "variant_params"]
