"""The relative-localization study's sweep adapter (:data:`SWEEP`, for :mod:`circumnav_jax.experiment.sweep`).

Parameters: the :class:`~circumnav_jax.sim.scenario.Params` fields of
:data:`~circumnav_jax.experiment.sweep_grid.PARAMETERS` (the trial's arguments are the Params).
Metrics per trial and method (RLS, KF, modified KF, bias-compensated KF): mse_steady,
radial_steady, nees_steady, nis_steady.
"""

from __future__ import annotations

import jax.numpy as jnp

from circumnav_jax.experiment.sweep_grid import PARAMETERS, SweepStudy, params_parameters
from circumnav_jax.sim.scenario import Scenario
from circumnav_jax.studies.relative_localization.per_trial import trial
from circumnav_jax.studies.relative_localization.setup import METHODS

__all__ = ["METRICS", "SWEEP", "VARIABLES"]

METRICS = ("mse_steady", "radial_steady", "nees_steady", "nis_steady")

VARIABLES = {
    "mse_steady": ("m^2", "steady-state mean squared error of the relative position"),
    "radial_steady": ("m", "steady-state mean radial error ||p_hat|| - ||p|| of the relative position "
                           "(negative: inward)"),
    "nees_steady": ("1", "steady-state mean NEES of the relative position (2 if consistent)"),
    "nis_steady": ("1", "steady-state mean NIS over the updated steps"),
}
"""Units and long name of each metric's variable in the store."""


def _scenario():
    return Scenario(n_agents=2, n_steps=900, dt=0.1)


def _base(scenario, params):
    return params


def _params_of(args):
    return args


def _metrics(scenario):
    def fn(key, params):
        out = trial(key, params, scenario)
        return {m: jnp.stack([out[meth][m] for meth in METHODS]) for m in METRICS}

    return fn, METHODS, METRICS, ()


SWEEP = SweepStudy("relative-localization", params_parameters(PARAMETERS, ()), _scenario, _base, _metrics,
                   _params_of, variables=VARIABLES, digest_args=False)
"""The relative-localization sweep (its stores' fingerprints carry no digest of the arguments, as before)."""
