"""The tuned-parameter file (``circumnav tune`` writes it, ``circumnav export`` / ``sitl`` / the
studies apply it): format ``circumnav-tuned/1``, a JSON object whose ``values`` are
{tunable name: value}.

:data:`TUNABLE` says where each tunable lives in the (params, cl) pair of the closed loop
(:class:`~circumnav_jax.sim.scenario.Params`, :class:`~circumnav_jax.sim.closed_loop.ClosedLoopParams`)
and how it is constrained; :func:`load_tuned` checks a file, :func:`apply_tuned` applies it.
NumPy only (this is what flies).
"""

from __future__ import annotations

import json
from typing import NamedTuple

import numpy as np

from circumnav_jax.numerics.tree_paths import field_path

__all__ = ["ALIASES", "FORMAT", "TUNABLE", "Tunable", "apply_tuned", "canonical_names", "load_tuned"]

FORMAT = "circumnav-tuned/1"


class Tunable(NamedTuple):
    """A tunable scalar: where it lives in (params, cl), how it is constrained.

    kind: "positive" (v = v0 exp(z)), "unit" (v in (0, 1), v = sigmoid(z)) or "scale" (a
    positive factor s = exp(z) multiplying an array field, reported as s).
    """

    path: tuple  # field path in the (params, cl) pair, e.g. ("cl", "control", "kp")
    kind: str
    doc: str


TUNABLE = {
    "kp": Tunable(("cl", "control", "kp"), "positive", "formation PD gain kp of u1"),
    "kv": Tunable(("cl", "control", "kv"), "positive", "formation PD gain kv of u1"),
    "k_rho": Tunable(("cl", "control", "k_rho"), "positive", "radius gain k_rho of u2"),
    "k_psi": Tunable(("cl", "control", "k_psi"), "unit", "yaw gain per step, in (0, 1)"),
    "U1": Tunable(("cl", "control", "u1_max"), "positive", "saturation bound U1 of u1 (m/s^2)"),
    "U2": Tunable(("cl", "control", "u2_max"), "positive", "saturation bound U2 of u2 (m/s^2)"),
    "g": Tunable(("cl", "control", "g"), "positive", "oscillator coupling G_l for this swarm size"),
    "a": Tunable(("params", "filt", "a"), "unit", "tanh rate a of the modified KF, in (0, 1)"),
    "epsilon": Tunable(("cl", "dkf", "epsilon"), "unit",
                       "DKF consensus gain epsilon, in (0, 1) (used by the paper's DKF, --target-filter event_dkf; "
                       "the default covariance-intersection DKF has no epsilon)"),
    "q_scale": Tunable(("params", "filt", "q"), "scale", "factor on the relative filters' process noise Q"),
    "sigma_star_scale": Tunable(("params", "filt", "sigma_star"), "scale",
                                "factor on the relative filters' measurement-noise sigmas sigma*"),
    "sigma_delta_scale": Tunable(("params", "filt", "sigma_delta"), "scale",
                                 "factor on the relative filters' VIO-noise sigmas sigma_delta"),
    "dkf_q_scale": Tunable(("cl", "dkf", "q"), "scale", "factor on the DKF's process noise Q_i0"),
}
ALIASES = {"krho": "k_rho", "kpsi": "k_psi", "u1": "U1", "u2": "U2", "G": "g", "eps": "epsilon"}


class _Args(NamedTuple):
    """The (params, cl) pair the paths of :data:`TUNABLE` start from."""

    params: object
    cl: object


def canonical_names(names) -> tuple:
    """Tunable names (aliases resolved, order kept); a clear error for an unknown or repeated one."""
    out = []
    for n in (names.split(",") if isinstance(names, str) else names):
        n = n.strip()
        c = ALIASES.get(n, n)
        if c not in TUNABLE:
            raise ValueError(f"unknown tunable parameter {n!r}; choose from {', '.join(TUNABLE)} "
                             f"(aliases: {', '.join(f'{a}={b}' for a, b in ALIASES.items())})")
        if c in out:
            raise ValueError(f"tunable parameter {n!r} given twice")
        out.append(c)
    if not out:
        raise ValueError("no parameters to tune")
    return tuple(out)


def load_tuned(path: str) -> dict:
    """A tuned-parameter file, checked: format, known names, finite values within their constraints."""
    try:
        with open(path) as fh:
            d = json.load(fh)
    except FileNotFoundError:
        raise FileNotFoundError(f"tuned-parameter file {path!r} not found") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"tuned-parameter file {path!r} is not valid JSON: {e}") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT or not isinstance(d.get("values"), dict):
        raise ValueError(f"{path!r} is not a circumnav tuned-parameter file (format {FORMAT} with 'values')")
    for n, v in d["values"].items():
        if n not in TUNABLE:
            raise ValueError(f"{path!r}: unknown tuned parameter {n!r}")
        if not isinstance(v, (int, float)) or not np.isfinite(v) or v <= 0 or (TUNABLE[n].kind == "unit" and v >= 1):
            raise ValueError(f"{path!r}: {n} = {v!r} is not a valid value ({TUNABLE[n].doc})")
    return d


def apply_tuned(tuned: dict, params, cl=None):
    """(params, cl) with the tuned values of ``tuned`` (from :func:`load_tuned`) applied:
    gains and DKF values into ``cl`` (skipped when cl is None), filter values into params;
    scale factors multiply the given arrays."""
    args = _Args(params, cl)
    for n, v in tuned["values"].items():
        t = TUNABLE[n]
        if t.path[0] == "cl" and cl is None:
            continue
        get, put = field_path(t.path)
        old = np.asarray(get(args))
        new = old * v if t.kind == "scale" else np.full_like(old, v)
        args = put(args, new.astype(old.dtype))
    return args.params, args.cl
