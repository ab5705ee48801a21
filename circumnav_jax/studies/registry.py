"""The studies by name, for the command line, the sweep studies and the notebooks.

:data:`SWEEP_STUDIES`: name -> sweep adapter (:class:`~circumnav_jax.experiment.sweep_grid.SweepStudy`)
for :mod:`circumnav_jax.experiment.sweep`; :data:`TUNING_STUDIES`: name -> tuning study
(:class:`~circumnav_jax.experiment.tuner.TuningStudy`) for :mod:`circumnav_jax.experiment.tuning`.
"""

from __future__ import annotations

from circumnav_jax.studies.circumnavigation import sweep as _cn_sweep
from circumnav_jax.studies.circumnavigation import tuning as _cn_tuning
from circumnav_jax.studies.dkf_occlusion import sweep as _dk_sweep
from circumnav_jax.studies.relative_localization import sweep as _rl_sweep

__all__ = ["SWEEP_STUDIES", "TUNING_STUDIES", "sweep_study", "tuning_study"]

SWEEP_STUDIES = {s.name: s for s in (_rl_sweep.SWEEP, _dk_sweep.SWEEP, _cn_sweep.SWEEP)}
"""The sweepable studies: "relative-localization", "dkf-occlusion", "circumnavigation"."""

TUNING_STUDIES = {s.name: s for s in (_cn_tuning.TUNING,)}
"""The tuning scenarios: "circumnavigation"."""


def sweep_study(name: str):
    """The sweep adapter of the study ``name``; a clear error naming the sweepable studies otherwise."""
    if name not in SWEEP_STUDIES:
        raise ValueError(f"sweeps support {sorted(SWEEP_STUDIES)}; got {name!r}")
    return SWEEP_STUDIES[name]


def tuning_study(name: str):
    """The tuning study (scenario) ``name``; a clear error naming the available ones otherwise."""
    if name not in TUNING_STUDIES:
        raise ValueError(f"unknown tuning scenario {name!r}; available: {', '.join(TUNING_STUDIES)}")
    return TUNING_STUDIES[name]
