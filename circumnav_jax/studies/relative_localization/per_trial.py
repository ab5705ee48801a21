"""One trial of the relative-localization study: the two-quadrotor simulation through every relative filter."""

from __future__ import annotations

import jax.numpy as jnp

from circumnav_jax.estimation.filter_registry import make_filter, run_filter
from circumnav_jax.experiment import metrics
from circumnav_jax.sim.scenario import Params, Scenario
from circumnav_jax.sim.two_quadrotor import simulate_circle_pair
from circumnav_jax.studies.relative_localization.setup import SENSITIVITY, _all_methods, method_filter_params

__all__ = ["trial"]


def trial(key, params: Params, scenario: Scenario):
    """One trial: simulate, run every method, reduce to per-trial summaries and a coarse time grid."""
    tr = simulate_circle_pair(key, scenario, params)
    burn = scenario.burn_in_steps
    every = scenario.record_every
    fparams = method_filter_params(params)
    truth = (tr.p_ij,)
    out = {}
    for name in _all_methods():
        base = SENSITIVITY[name][0] if name in SENSITIVITY else name
        filt = make_filter(base, scenario.dt)

        def record(state, info, ex):
            (p,) = ex
            ph = state.x[:2]
            return (metrics.squared_error(ph, p), metrics.radial_error(ph, p),
                    metrics.error_components(ph, p), metrics.nees_2d(ph, p, state.P[:2, :2]),
                    info.nis, info.updated, ph)

        _, (e2, rad, comp, nees, nis, upd, ph) = run_filter(filt, fparams[name], tr.inputs, record, truth)
        steady = slice(burn, None)
        updf = upd.astype(e2.dtype)
        out[name] = dict(
            mse=jnp.mean(e2), mse_steady=jnp.mean(e2[steady]),
            radial=jnp.mean(rad), radial_steady=jnp.mean(rad[steady]),
            comp_steady=jnp.mean(comp[steady], axis=0),
            nees_steady=jnp.mean(nees[steady]),
            nis_steady=jnp.sum(nis[steady] * updf[steady]) / jnp.maximum(jnp.sum(updf[steady]), 1.0),
            err_t=jnp.sqrt(e2[every - 1::every]), rad_t=rad[every - 1::every], nees_t=nees[every - 1::every],
            p_hat_t=ph[every - 1::every],
        )
    out["uwb"] = dict(rejected=jnp.sum(tr.uwb.rejected), resets=jnp.sum(tr.uwb.resets),
                      d_err=jnp.sqrt(jnp.mean((tr.inputs.d[1:] - tr.d_true[1:]) ** 2)))
    out["truth"] = dict(p_t=tr.p_ij[every - 1::every])
    return out
