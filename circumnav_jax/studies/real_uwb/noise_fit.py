"""Noise fitting for the real-uwb study: Sigma*, Sigma_delta, Q and the range variance by maximum marginal likelihood.

Each filter's Info carries the per-step log-likelihood of its innovations
(:class:`~circumnav_jax.estimation.vio_clock_kf.EventInfo`); their sum over a run is the
marginal likelihood of the measurements under the assumed noise (the prediction-error
decomposition). The fit maximises it, averaged over the training pairs and a few VIO-noise
draws, over the logarithms of the method's noise parameters (:data:`FIT_FIELDS`), with
optax's Adam, starting from :func:`~circumnav_jax.studies.real_uwb.setup.prior_event_params`.
Only the steps after the filter's start count (before it the estimate is the grid
posterior's, and the filter's own innovations from x_hat_0 = 0 say nothing about the noise).

Held out: in the study each pair is evaluated with the noise fitted on the other pairs
(leave-one-pair-out: no pair's RMSE uses a fit to its own ranges); ``circumnav fit-noise``
fits on every pair of an experiment for use on another flight.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax

from circumnav_jax.estimation.vio_clock_kf import EventParams
from circumnav_jax.studies.real_uwb.data import PairArrays
from circumnav_jax.studies.real_uwb.per_trial import pair_setup, run_method, vio_positions
from circumnav_jax.studies.real_uwb.setup import Variant

__all__ = ["FIT_FIELDS", "apply_logs", "initial_logs", "fit_noise", "params_to_json", "params_from_json"]

FIT_FIELDS = {
    # name: (getter, setter) of one shared scalar (both axes of a diagonal share it)
    "q_position": ("rel.q", (0, 1)),
    "q_velocity": ("rel.q", (2, 3)),
    "sigma_star_y": ("rel.sigma_star", (0,)),
    "sigma_star_xi": ("rel.sigma_star", (1, 2)),
    "sigma_delta": ("rel.sigma_delta", (0, 1)),
    "sigma_range": ("sigma_range", ()),
}
"""The fitted noise parameters (all variances, fitted as logarithms)."""

METHOD_FIELDS = {
    "kf": tuple(f for f in FIT_FIELDS if f != "sigma_delta"),  # the classical KF does not model Sigma_delta
    "modified_kf": tuple(FIT_FIELDS), "bias_compensated_kf": tuple(FIT_FIELDS),
    "rls": ("sigma_star_y", "sigma_range"),
    "range_ekf": ("q_position", "sigma_delta", "sigma_range"),
}
"""Which noise parameters each method reads (the others would get no gradient)."""


def _get(ep: EventParams, name):
    path, idx = FIT_FIELDS[name]
    v = ep.rel._asdict()[path[4:]] if path.startswith("rel.") else ep._asdict()[path]
    v = jnp.asarray(v)
    return v[idx[0]] if idx else v


def _set(ep: EventParams, name, value) -> EventParams:
    path, idx = FIT_FIELDS[name]
    if path.startswith("rel."):
        f = path[4:]
        arr = jnp.asarray(getattr(ep.rel, f))
        for i in idx:
            arr = arr.at[i].set(value)
        return ep._replace(rel=ep.rel._replace(**{f: arr}))
    return ep._replace(**{path: value})


def initial_logs(method: str, base: EventParams) -> dict:
    """{field: log(value)} of the method's fitted fields at ``base``."""
    return {f: jnp.log(jnp.maximum(_get(base, f), 1e-12)) for f in METHOD_FIELDS[method]}


def apply_logs(base: EventParams, logs: dict) -> EventParams:
    """``base`` with each fitted field set to exp(log)."""
    ep = base
    for f, v in logs.items():
        ep = _set(ep, f, jnp.exp(v))
    return ep


def _objective(method, base, data: PairArrays, times, p_agents, keys, iparams, noise, period, k_init):
    """-(mean per-step log-likelihood after the start) per pair, averaged over keys: (logs) -> (P,).
    The inputs and the grid-posterior starts do not depend on the noise: computed once here."""
    variant = Variant(gauss_ranges=jnp.zeros(()), lever_on=jnp.ones(()), gauss_sigma=jnp.zeros(()),
                      grid_start=jnp.ones(()))
    dtype = times.dtype
    eps = jnp.zeros(data.ev_d.shape[1:], dtype)  # real ranges: no Gaussian draws

    @jax.jit
    def setups(keys):
        def per_key(key):
            odo = vio_positions(jax.random.split(key)[0], times, p_agents, noise[0], noise[1], period)
            return jax.vmap(lambda pa: pair_setup(pa, odo, eps, times, iparams, variant, period, k_init))(data)
        return jax.vmap(per_key)(keys)

    runs = setups(keys)  # PairRun with leading (S, P) axes

    def objective(logs):
        ep = apply_logs(base, logs)

        def one(run):
            _, _, info, use = run_method(method, ep, run, variant)
            ll = jnp.where(use, info.loglik, 0.0)
            return -jnp.sum(ll) / jnp.maximum(jnp.sum(use & (info.loglik != 0.0)), 1.0)

        return jnp.mean(jax.vmap(jax.vmap(one))(runs), axis=0)

    return objective


def fit_noise(method: str, base: EventParams, data: PairArrays, times, p_agents, keys, iparams, noise,
              train_masks, steps: int = 150, learning_rate: float = 0.05, period: float = 0.1, progress=None,
              k_init: int | None = None):
    """Fit the method's noise on the pairs of each training mask.

    Args:
      train_masks: (F, P) bool, one row per fit (fold): the pairs whose likelihood it maximises.
      keys: (S,) PRNG keys of the VIO-noise draws the likelihood averages over.
      progress: optional callable(step, losses (F,)).
      k_init: events the grid posterior runs over (:func:`~circumnav_jax.studies.real_uwb.per_trial.pair_setup`).
    Returns:
      ({field: (F,) fitted values}, history (steps, F) of the training loss, initial logs).
    """
    obj = _objective(method, base, data, times, p_agents, keys, iparams, noise, period, k_init)
    masks = jnp.asarray(train_masks, times.dtype)

    def loss(logs, mask):
        per_pair = obj(logs)
        return jnp.sum(per_pair * mask) / jnp.sum(mask)

    vg = jax.jit(jax.vmap(jax.value_and_grad(loss)))
    logs0 = initial_logs(method, base)
    F = masks.shape[0]
    logs = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (F,)), logs0)
    opt = optax.adam(learning_rate)
    state = opt.init(logs)
    hist = []
    for i in range(steps):
        val, g = vg(logs, masks)
        g = jax.tree_util.tree_map(lambda a: jnp.where(jnp.isfinite(a), a, 0.0), g)  # a flagged, harmless step
        upd, state = opt.update(g, state, logs)
        logs = optax.apply_updates(logs, upd)
        logs = jax.tree_util.tree_map(lambda v: jnp.clip(v, -25.0, 5.0), logs)
        hist.append(np.asarray(val))
        if progress is not None:
            progress(i, hist[-1])
    return {f: np.exp(np.asarray(v)) for f, v in logs.items()}, np.asarray(hist), logs0


def params_to_json(fitted: dict) -> dict:
    """{method: {field: value}} of one fit (values floats) for a fit-noise file."""
    return {m: {f: float(np.asarray(v).reshape(-1)[0]) for f, v in d.items()} for m, d in fitted.items()}


def params_from_json(path: str, base: dict) -> dict:
    """Per-method EventParams: ``base`` with the fields of a fit-noise file (``circumnav fit-noise``).

    Raises:
      ValueError: unreadable file, unknown method or field, or a non-positive value.
    """
    try:
        with open(path) as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"noise file {path}: {e}") from None
    fitted = doc.get("fitted", doc)
    out = dict(base)
    for m, fields in fitted.items():
        if m not in base:
            raise ValueError(f"noise file {path}: unknown method {m!r}; expected some of {sorted(base)}")
        for f, v in fields.items():
            if f not in FIT_FIELDS:
                raise ValueError(f"noise file {path}: unknown field {f!r} of {m}; expected some of {sorted(FIT_FIELDS)}")
            if not (isinstance(v, (int, float)) and v > 0 and np.isfinite(v)):
                raise ValueError(f"noise file {path}: {m}.{f} must be a positive number, got {v!r}")
            out[m] = _set(out[m], f, jnp.asarray(v, jnp.asarray(out[m].rel.q).dtype))
    return out
