"""``circumnav bench``: relative-filter throughput against the NumPy batched oracle.

Both run the same filter on the same simulated inputs in the same process; the result
is filter-steps per second (trials x steps / seconds, median over repeats) and their
ratio. The JAX side is what the Monte-Carlo engine runs: ``vmap`` over trials of a
``lax.scan`` over time, split over the visible devices (the CLI exposes each CPU core
as a host device), with the NIS reduced inside the loop so the Info is computed but not
written out per step.
"""

from __future__ import annotations

import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from . import numpy_reference
from .montecarlo import _compile, default_chunk_size
from .relative_filters import make_filter, run_filter
from .scenario import Scenario, default_params
from .simulation import simulate_circle_pair

__all__ = ["run"]


def _median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), ts


def run(trials: int = 8192, steps: int = 900, numpy_trials: int | None = None, numpy_steps: int = 100,
        repeats: int = 5, method: str = "modified_kf", dtype=np.float64, seed: int = 0) -> dict:
    """Time ``method`` over ``trials`` x ``steps`` in JAX and the NumPy oracle over
    ``numpy_trials`` x ``numpy_steps`` (default: same trials, fewer steps: the oracle's
    cost per step does not depend on the step index)."""
    numpy_trials = numpy_trials or trials
    sc = Scenario(n_steps=max(steps, numpy_steps))
    params = default_params(dtype)
    keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(jax.random.PRNGKey(seed), jnp.arange(trials))
    sim = jax.jit(jax.vmap(lambda k: simulate_circle_pair(k, sc, params).inputs))
    inputs = jax.block_until_ready(sim(keys))
    filt = make_filter(method, sc.dt)

    def per_trial(inp, p):
        inp = jax.tree_util.tree_map(lambda a: a[:steps], inp)

        def body(carry, x):
            state, acc = carry
            state, info = filt.step(state, x, p)
            return (state, acc + info.nis), None

        (state, acc), _ = jax.lax.scan(body, (filt.init(p), jnp.zeros((), dtype)), inp)
        return state.x, acc

    devices = jax.devices()
    chunk = default_chunk_size(trials, len(devices), cap=trials)
    fn = _compile(lambda inp, p: per_trial(inp, p), 1, chunk, tuple(devices))
    jax.block_until_ready(fn(inputs, params.filt))  # compile and warm up
    t_jax, ts_jax = _median_time(lambda: jax.block_until_ready(fn(inputs, params.filt)), repeats)

    np_inputs = jax.tree_util.tree_map(lambda a: np.asarray(a)[:numpy_trials, :numpy_steps], inputs)
    np_params = jax.tree_util.tree_map(np.asarray, params.filt)
    numpy_reference.run_numpy_filter(method, np_params, np_inputs)  # warm caches
    t_np, ts_np = _median_time(lambda: numpy_reference.run_numpy_filter(method, np_params, np_inputs),
                               max(3, repeats // 2))

    jax_rate = trials * steps / t_jax
    np_rate = numpy_trials * numpy_steps / t_np
    key = method.replace("-", "_")
    return {
        f"{key}_steps_per_s": jax_rate,
        "numpy_oracle_steps_per_s": np_rate,
        "ratio_vs_numpy": jax_rate / np_rate,
        "dtype": np.dtype(dtype).name,
        "trials": trials,
        "steps": steps,
        "numpy_trials": numpy_trials,
        "numpy_steps": numpy_steps,
        "repeats": repeats,
        "jax_seconds_median": t_jax,
        "jax_seconds_all": ts_jax,
        "numpy_seconds_median": t_np,
        "devices": [str(d) for d in devices],
        "backend": jax.default_backend(),
        "jax_version": jax.__version__,
        "machine": platform.machine(),
        "method": method,
    }
