"""``circumnav fit-noise``: the relative filters' noise fitted to every pair of one recording."""

from __future__ import annotations

import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.datasets import miluv
from circumnav_jax.numerics.provenance import git_commit
from circumnav_jax.studies.real_uwb import noise_fit
from circumnav_jax.studies.real_uwb.data import prepare
from circumnav_jax.studies.real_uwb.setup import INIT_PARAMS, METHODS, StudyConfig, prior_event_params

__all__ = ["fit_experiment"]


def fit_experiment(data_dir: str | None = None, experiment: str | None = None, steps: int = 120, seeds: int = 2,
                   seed: int = 0, float32: bool = False, out: str | None = None, progress: bool = True,
                   vio_sigma: float = 0.01, methods=METHODS) -> dict:
    """Fit each method's noise (:mod:`~circumnav_jax.studies.real_uwb.noise_fit`) on all pairs of
    ``experiment`` (MILUV layout; default the shipped sample) and write the JSON file ``out``.

    Returns {"fitted": {method: {field: value}}, "prior": ..., "loss": {method: [initial, final]},
    "experiment", "data_dir", "steps", "seeds", "seconds", "git_commit"}.
    """
    t0 = time.perf_counter()
    dtype = np.float32 if float32 else np.float64
    cfg = StudyConfig()
    exp = miluv.load_experiment(data_dir, experiment or cfg.experiment)
    names, arrays, times, p_agents, _ = prepare(exp, cfg.period, cfg.burn_in_s)
    jarr = jax.tree_util.tree_map(
        lambda v: jnp.asarray(v, dtype) if np.asarray(v).dtype.kind == "f" else jnp.asarray(v), arrays)
    prior = prior_event_params(vio_sigma, dtype)
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 1_000_003)
    keys = jax.vmap(lambda s: jax.random.fold_in(key, s))(jnp.arange(seeds))
    masks = np.ones((1, len(names)), bool)
    k_init = int(arrays.ev_valid.sum(axis=1).max())
    fitted, losses = {}, {}
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    for m in methods:
        t1 = time.perf_counter()
        f, hist, _ = noise_fit.fit_noise(m, prior[m], jarr, jnp.asarray(times, dtype), jnp.asarray(p_agents, dtype),
                                         keys, INIT_PARAMS, (jnp.asarray(vio_sigma, dtype), jnp.asarray(0.0, dtype)),
                                         masks, steps=steps, period=cfg.period, k_init=k_init)
        fitted[m] = {k: float(v[0]) for k, v in f.items()}
        losses[m] = [float(hist[0][0]), float(hist[-1][0])]
        if progress:
            print(f"fit-noise {m}: {steps} steps in {time.perf_counter() - t1:.0f} s, "
                  f"-loglik per step {losses[m][0]:.3f} -> {losses[m][1]:.3f}", file=sys.stderr, flush=True)
    doc = {
        "fitted": fitted,
        "prior": noise_fit.params_to_json(
            {m: {f: noise_fit._get(prior[m], f) for f in noise_fit.METHOD_FIELDS[m]} for m in methods}),
        "loss": losses, "units": "variances per 0.1 s period (m^2, m^2/s^2 for q_velocity, m^4 for sigma_star_y)",
        "experiment": exp.name, "data_dir": exp.data_dir, "pairs": names, "steps": steps, "seeds": seeds,
        "seed": seed, "vio_sigma": vio_sigma, "seconds": time.perf_counter() - t0, "git_commit": git_commit(),
    }
    if out:
        d = os.path.dirname(out)
        if d:
            os.makedirs(d, exist_ok=True)
        tmp = out + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(doc, fh, indent=2)
        os.replace(tmp, out)
    return doc
