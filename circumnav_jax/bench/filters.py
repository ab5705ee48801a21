"""``circumnav bench``: relative-filter throughput against the NumPy batched oracle.

Both run the same filter on the same simulated inputs in the same process; the result
is filter-steps per second (trials x steps / seconds, median over repeats) and their
ratio. The JAX side is a
``lax.scan`` over time with the step vmapped over trials on time-major inputs
(:func:`~circumnav_jax.estimation.filter_registry.run_filter_batch`), split over the visible devices
(the CLI exposes each CPU core as a host device), with the NIS reduced inside the loop so
the Info is computed but not written out per step.
"""

from __future__ import annotations

import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from circumnav_jax.reference import numpy_filters
from circumnav_jax.estimation.filter_registry import make_filter, run_filter_batch
from circumnav_jax.sim.scenario import Scenario, default_params
from circumnav_jax.sim.two_quadrotor import simulate_circle_pair

__all__ = ["run"]


def _median_time(fn, repeats):
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), ts


def _sharded_over_trials(fn, devices, trials):
    """jit(fn) with the trial axis (axis 1 of the time-major inputs) split over devices."""
    if len(devices) > 1 and trials % len(devices) == 0:
        from jax.sharding import Mesh, PartitionSpec as P

        mesh = Mesh(np.array(devices), ("trials",))
        fn = jax.shard_map(fn, mesh=mesh, in_specs=(P(None, "trials"), P()), out_specs=P("trials"),
                           check_vma=False)
    return jax.jit(fn)


def _constant_h_kf_seconds(z0, repeats, dt):
    """Median seconds of a textbook constant-H KF (generic matrices) on (B, T) data."""
    dtype = z0.dtype
    A = jnp.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1]], dtype)
    H = jnp.array([[1, 0, 0, 0], [0, 0, dt, 0], [0, 0, 0, dt]], dtype)
    Q = 2e-4 * jnp.eye(4, dtype=dtype)
    R = jnp.diag(jnp.array([0.025, 0.002, 0.002], dtype))

    def step(c, zk):
        x, P = c
        x, P = A @ x, A @ P @ A.T + Q
        S = H @ P @ H.T + R
        K = jnp.linalg.solve(S, H @ P).T
        return (x + K @ (jnp.stack([zk, 0.1 * zk, -0.1 * zk]) - H @ x), P - K @ S @ K.T), None

    fn = jax.jit(jax.vmap(lambda z: jax.lax.scan(step, (jnp.zeros(4, dtype), jnp.eye(4, dtype=dtype)), z)[0][0]))
    jax.block_until_ready(fn(z0))
    return _median_time(lambda: jax.block_until_ready(fn(z0)), repeats)[0]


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

    def batch(inp, p):  # time-major (T, B) inputs; NIS summed inside the loop
        def record(state, info, ex):
            return info.nis

        state, nis = run_filter_batch(filt, p, inp, record)
        return state.x, jnp.sum(nis, axis=0)

    devices = jax.devices()
    tm_inputs = jax.tree_util.tree_map(lambda a: jnp.swapaxes(a[:, :steps], 0, 1), inputs)
    fn = _sharded_over_trials(batch, devices, trials)
    jax.block_until_ready(fn(tm_inputs, params.filt))  # compile and warm up
    t_jax, ts_jax = _median_time(lambda: jax.block_until_ready(fn(tm_inputs, params.filt)), repeats)

    np_inputs = jax.tree_util.tree_map(lambda a: np.asarray(a)[:numpy_trials, :numpy_steps], inputs)
    np_params = jax.tree_util.tree_map(np.asarray, params.filt)
    numpy_filters.run_numpy_filter(method, np_params, np_inputs)  # warm caches
    t_np, ts_np = _median_time(lambda: numpy_filters.run_numpy_filter(method, np_params, np_inputs),
                               max(3, repeats // 2))

    # yardstick from the issue: a plain constant-H KF of the same size (4 states, 3
    # measurements) under jit(vmap(scan)) with generic @ and solve, same trials and steps
    t_ref = _constant_h_kf_seconds(jnp.swapaxes(tm_inputs.delta[..., 0], 0, 1), repeats, sc.dt)
    jax_rate = trials * steps / t_jax
    np_rate = numpy_trials * numpy_steps / t_np
    key = method.replace("-", "_")
    return {
        f"{key}_steps_per_s": jax_rate,
        "numpy_oracle_steps_per_s": np_rate,
        "constant_h_kf_steps_per_s": trials * steps / t_ref,
        "ratio_vs_constant_h_kf": (trials * steps / t_jax) / (trials * steps / t_ref),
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
