"""The dkf-occlusion study's sweep adapter (:data:`SWEEP`, for :mod:`circumnav_jax.experiment.sweep`).

The study's *walking* variant by default (target_speed=0 and target_jitter=0 give the still
one). Parameters: the loops' Params fields, the DKF's epsilon and Q_i0, the occlusion
fraction, the target's speed and jitter. Metrics per method (event_dkf, always_fuse_dkf,
ci_dkf, local_kf, centralized_kf): ``mse_occluded`` (squared error of the target estimate
over both quadrotors' hidden steps after the burn-in, NaN in a trial without any),
``mse_visible`` and ``anees`` (position NEES averaged over the steps after the burn-in); per
trial ``occluded_share`` (hidden share of the quadrotor-steps after the burn-in).

The occlusion fraction is the share of the circle, seen from the target, that the box hides:
the box (centre at distance d from the target, half-thickness hl along the line to the
target, half-length hw across it) hides the directions within atan(hw / (d - hl)) of its
axis, so ``occlusion_fraction = atan(hw / (d - hl)) / pi`` and the sweep sets
hw = (d - hl) tan(pi f) (the study's box: d = 0.9, hl = 0.1, hw = 0.7, f = 0.229, 6.9 s of
each 30 s revolution). With the quadrotors on the 2 m circle this holds up to f = 0.369
(directions beyond 66 deg never reach the box's near face inside the circle); the sweep
accepts 0 <= f <= 0.35 (0: no occlusion, the occluded metrics are NaN).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from circumnav_jax.experiment.sweep_grid import (
    LOOP_PARAMS,
    SweepParameter,
    SweepStudy,
    element_parameter,
    field_parameter,
    params_parameters,
)
from circumnav_jax.studies.dkf_occlusion.per_trial import trial
from circumnav_jax.studies.dkf_occlusion.setup import METHODS, default_scenario, dkf_params, variant_params

__all__ = ["DkfOcclusionArgs", "METRICS", "SWEEP", "VARIABLES", "box_half_length_for_fraction", "occlusion_fraction"]


class DkfOcclusionArgs(NamedTuple):
    """The array arguments of a dkf-occlusion trial."""

    params: object  # Params
    ol: object  # OpenLoopParams
    dkf: object  # DkfParams


METRICS = ("mse_occluded", "mse_visible", "anees")

VARIABLES = {
    "mse_occluded": ("m^2", "mean squared error of the target estimate over the hidden steps after the burn-in"),
    "mse_visible": ("m^2", "mean squared error of the target estimate over the visible steps after the burn-in"),
    "anees": ("1", "average position NEES of the target estimate after the burn-in (2 if consistent)"),
    "occluded_share": ("1", "hidden share of the quadrotor-steps after the burn-in"),
}
"""Units and long name of each metric's variable in the store."""


def occlusion_fraction(boxes):
    """Share of the circle hidden by the first box (..., Nb, 5), seen from the target:
    atan(hw / (d - hl)) / pi (module docstring)."""
    b = np.asarray(boxes)[..., 0, :]
    d = np.hypot(b[..., 0], b[..., 1])
    return np.arctan2(b[..., 3], d - b[..., 2]) / np.pi


def box_half_length_for_fraction(boxes, fraction):
    """The boxes (..., Nb, 5) with the first box's half-length across the line of sight (hw,
    entry 3) set so that :func:`occlusion_fraction` is ``fraction``."""
    b = np.array(boxes, copy=True)
    f = np.asarray(fraction, b.dtype)
    d = np.hypot(b[..., 0, 0], b[..., 0, 1])
    b[..., 0, 3] = (d - b[..., 0, 2]) * np.tan(np.pi * f)
    return b


def _get_fraction(a):
    return occlusion_fraction(a.ol.occluders.boxes)


def _set_fraction(a, v):
    occ = a.ol.occluders
    return a._replace(ol=a.ol._replace(occluders=occ._replace(boxes=box_half_length_for_fraction(occ.boxes, v))))


def _parameters() -> dict:
    p = params_parameters(LOOP_PARAMS, ("params",))
    p.update({
        "epsilon": field_parameter(("dkf", "epsilon"), "DKF consensus gain epsilon (default 0.5)", lo=0.0, hi=1.0,
                                   lo_open=True, hi_open=True, units="1",
                                   long_name="consensus gain epsilon of the DKF"),
        "dkf_q_pos": element_parameter(("dkf", "q"), slice(0, 2), "position entries of the DKF's Q_i0 (default 1e-5)",
                                       lo=0.0, units="m^2", long_name="position entries of the DKF's process noise "
                                       "Q_i0 per step"),
        "dkf_q_vel": element_parameter(("dkf", "q"), slice(2, 4), "velocity entries of the DKF's Q_i0 (default dt^2 "
                                       "(accel_sigma^2 + 0.05^2) = 4.25e-4)", lo=0.0, units="m^2/s^2",
                                       long_name="velocity entries of the DKF's process noise Q_i0 per step"),
        "occlusion_fraction": SweepParameter(_get_fraction, _set_fraction,
                                             "share of the circle hidden by the box, atan(hw / (d - hl)) / pi "
                                             "(the box's length across the line of sight is scaled; default 0.229)",
                                             lo=0.0, hi=0.35, units="1",
                                             long_name="share of the circle hidden by the box, seen from the target"),
        "target_speed": field_parameter(("ol", "target", "speed"), "target walking speed (m/s; default 0.5)", lo=0.0,
                                        units="m/s", long_name="target walking speed"),
        "target_jitter": field_parameter(("ol", "target", "jitter"), "target acceleration jitter (m/s^2; default 0.05)",
                                         lo=0.0, units="m/s^2", long_name="target acceleration jitter"),
    })
    return p


def _base(scenario, params):
    return DkfOcclusionArgs(params, variant_params("walking", scenario, params), dkf_params(params, scenario.dt))


def _params_of(args):
    return args.params


def _metrics(scenario):
    def fn(key, a: DkfOcclusionArgs):
        out = trial(key, a.params, a.ol, a.dkf, scenario)
        dg = out["diag"]
        n_vis, n_occ, n_after = jnp.sum(dg["n_vis"]), jnp.sum(dg["n_occ"]), jnp.sum(dg["n_after"])
        return {
            "mse_occluded": jnp.stack([jnp.where(n_occ > 0, jnp.sum(out[m]["sse_occ"]) / jnp.maximum(n_occ, 1), jnp.nan)
                                       for m in METHODS]),
            "mse_visible": jnp.stack([jnp.sum(out[m]["sse_vis"]) / jnp.maximum(n_vis, 1) for m in METHODS]),
            "anees": jnp.stack([jnp.sum(out[m]["nees_sum"]) / jnp.maximum(n_after, 1) for m in METHODS]),
            "occluded_share": n_occ / jnp.maximum(n_after, 1),
        }

    return fn, METHODS, METRICS, ("occluded_share",)


SWEEP = SweepStudy("dkf-occlusion", _parameters(), default_scenario, _base, _metrics, _params_of,
                   variables=VARIABLES)
"""The dkf-occlusion sweep."""
