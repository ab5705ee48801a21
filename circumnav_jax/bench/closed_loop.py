"""Closed-loop benchmark for ``circumnav bench``: trial-steps per second of the whole loop.

A trial-step is one 0.1 s step of one trial of :func:`~circumnav_jax.sim.closed_loop.simulate_closed_loop`
with everything in it: random-number generation (drawn inside the compiled loop), truth,
UWB preprocessing of 20 raw samples per link, every relative filter, the DKFs, message
delivery with loss, liveness, oscillator, formation and yaw control, and streaming metrics
(running sums reduced in the loop, nothing per step leaves it). Scenario: the
circumnavigation study's (walking target past four trees), N agents, no failure (N = 3 with
the study's failure at 60 s when the horizon reaches it).

In the same process, on the same scenario:
* JAX: the batched loop (trials as the fast axis), the chunk split over the host devices;
* NumPy: :func:`~circumnav_jax.reference.numpy_batched_loop.closed_loop_numpy_batched` (vectorised over
  trials), on pre-drawn noise whose generation is *not* timed (favours NumPy), at 256 and
  1024 trials; the ratio is against the faster;
* filterpy: :func:`~circumnav_jax.reference.numpy_batched_loop.closed_loop_filterpy`, one trial at a
  time, filterpy KalmanFilter objects for the relative filters and the DKF's Kalman part
  (noise not timed either).
Rates are medians over repeats; ratios are JAX rate / baseline rate.

Scaling (:func:`scaling`) runs each trial count in a fresh subprocess and reports its peak
resident memory (``VmHWM`` of /proc/self/status: the whole process, Python and XLA
included), so one size's buffers do not count against the next.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["closed_loop_case", "jax_rate", "numpy_rate", "filterpy_rate", "run_closed_loop_bench", "scaling"]


def closed_loop_case(n_agents: int, steps: int, dtype=np.float64):
    """(scenario, params, closed-loop params) of the benchmark."""
    from circumnav_jax.sim.scenario import Scenario, default_params
    from circumnav_jax.studies import circumnavigation as cn

    params = default_params(dtype)
    sc = Scenario(n_agents=n_agents, n_steps=steps, dt=0.1, burn_in_s=min(30.0, 0.5 * steps * 0.1), record_every=1)
    fail_slot = 1 if (n_agents == 3 and steps * 0.1 > cn.T_FAIL) else None
    cl = cn.scenario_params(n_agents, fail_slot, params, dtype, n_slots=n_agents)
    return sc, params, cl


def _reduce(rho):
    def update(acc, v, k):  # streaming metrics: radius and target-estimate squared errors
        rel = v.x_quads[:, :2] - v.x_target[None, :2]
        r = jnp.sqrt(jnp.sum(rel * rel, -1)) - rho
        e = jnp.sum((v.p_i0_hat - rel) ** 2, -1)
        w = v.alive.astype(r.dtype)
        return acc + jnp.stack([jnp.sum(w * r * r), jnp.sum(w * e), jnp.sum(w)])

    return update


def _compiled(sc, params, cl, chunk: int, devices):
    from circumnav_jax.sim.closed_loop import simulate_closed_loop

    dtype = np.asarray(params.traj.radius).dtype
    red = (jnp.zeros(3, dtype), _reduce(cl.control.rho))

    def fn(keys, p, c):
        return simulate_closed_loop(keys, sc, p, c, reduce=red)[0]

    if len(devices) > 1 and chunk % len(devices) == 0:
        from jax.sharding import Mesh, PartitionSpec as P

        mesh = Mesh(np.array(devices), ("trials",))
        fn = jax.shard_map(fn, mesh=mesh, in_specs=(P("trials"), P(), P()), out_specs=P("trials"), check_vma=False)
    return jax.jit(fn)


def jax_rate(n_agents: int, trials: int, steps: int, repeats: int = 3, dtype=np.float64, chunk: int = 2048,
             seed: int = 0) -> dict:
    """Trial-steps/s of the JAX loop over ``trials`` (chunks of ``chunk``), with compile time."""
    from circumnav_jax.experiment.montecarlo import trial_keys

    sc, params, cl = closed_loop_case(n_agents, steps, dtype)
    devices = jax.devices()
    chunk = min(chunk, trials)
    chunk = -(-chunk // len(devices)) * len(devices)
    fn = _compiled(sc, params, cl, chunk, devices)
    key = jax.random.PRNGKey(seed)
    n_chunks = -(-trials // chunk)
    t0 = time.perf_counter()
    jax.block_until_ready(fn(trial_keys(key, 0, chunk), params, cl))
    first = time.perf_counter() - t0

    def once():
        out = [fn(trial_keys(key, c * chunk, chunk), params, cl) for c in range(n_chunks)]
        return jax.block_until_ready(out)

    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        once()
        ts.append(time.perf_counter() - t0)
    t = float(np.median(ts))
    run1 = t / n_chunks
    return {"trial_steps_per_s": n_chunks * chunk * steps / t, "seconds_median": t, "seconds_all": ts,
            "trials": n_chunks * chunk, "steps": steps, "chunk": chunk,
            "compile_seconds": max(0.0, first - run1), "devices": len(devices)}


def _noise(n_agents, trials, steps, dtype, seed):
    from circumnav_jax.sim.closed_loop import draw_loop_noise
    from circumnav_jax.experiment.montecarlo import trial_keys

    sc, params, cl = closed_loop_case(n_agents, steps, dtype)
    keys = trial_keys(jax.random.PRNGKey(seed), 0, trials)
    nz = jax.jit(jax.vmap(lambda k: draw_loop_noise(k, sc, params)))(keys)
    return sc, params, cl, jax.tree_util.tree_map(np.asarray, nz)


def numpy_rate(n_agents: int, trials: int, steps: int, repeats: int = 3, seed: int = 0) -> dict:
    from circumnav_jax.reference.numpy_batched_loop import closed_loop_numpy_batched

    sc, params, cl, nz = _noise(n_agents, trials, steps, np.float64, seed)
    np_params = jax.tree_util.tree_map(np.asarray, params)
    np_cl = jax.tree_util.tree_map(np.asarray, cl)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        closed_loop_numpy_batched(nz, sc, np_params, np_cl)
        ts.append(time.perf_counter() - t0)
    t = float(np.median(ts))
    return {"trial_steps_per_s": trials * steps / t, "trials": trials, "steps": steps, "seconds_median": t}


def filterpy_rate(n_agents: int, trials: int, steps: int, seed: int = 0) -> dict:
    from circumnav_jax.reference.numpy_batched_loop import closed_loop_filterpy

    sc, params, cl, nz = _noise(n_agents, trials, steps, np.float64, seed)
    np_params = jax.tree_util.tree_map(np.asarray, params)
    np_cl = jax.tree_util.tree_map(np.asarray, cl)
    one = jax.tree_util.tree_map(lambda a: a[0], nz)
    closed_loop_filterpy(one, sc, np_params, np_cl, n_steps=min(3, steps))  # imports, caches
    t0 = time.perf_counter()
    for b in range(trials):
        closed_loop_filterpy(jax.tree_util.tree_map(lambda a: a[b], nz), sc, np_params, np_cl)
    t = time.perf_counter() - t0
    return {"trial_steps_per_s": trials * steps / t, "trials": trials, "steps": steps, "seconds": t}


def run_closed_loop_bench(trials: int = 4096, steps: int = 600, numpy_trials=(256, 1024), numpy_steps: int = 60,
                          filterpy_trials: int = 2, filterpy_steps: int = 60, repeats: int = 3,
                          dtype=np.float64, agents=(3, 6)) -> dict:
    """The ``closed_loop`` section of the bench JSON: per N, JAX rate and ratios vs NumPy and
    filterpy measured in this process. NumPy runs at each batch size in ``numpy_trials``
    and the ratio uses its fastest (its rate peaks at about a thousand trials: smaller
    batches pay Python's per-call cost, larger ones fall out of the caches)."""
    missing = filterpy_missing()
    out = {}
    for n in agents:
        j = jax_rate(n, trials, steps, repeats, dtype)
        sizes = (numpy_trials,) if np.isscalar(numpy_trials) else tuple(numpy_trials)
        runs = [numpy_rate(n, m, numpy_steps, max(1, repeats - 1)) for m in sizes]
        npr = dict(max(runs, key=lambda r: r["trial_steps_per_s"]), by_trials=runs)
        fp = {"skipped": missing} if missing else filterpy_rate(n, filterpy_trials, filterpy_steps)
        out[str(n)] = {"trial_steps_per_s": j["trial_steps_per_s"], "ratio_vs_numpy": j["trial_steps_per_s"] / npr["trial_steps_per_s"],
                       "ratio_vs_filterpy": None if missing else j["trial_steps_per_s"] / fp["trial_steps_per_s"],
                       "compile_seconds": j["compile_seconds"], "jax": j, "numpy": npr, "filterpy": fp}
    return out


def filterpy_missing() -> str | None:
    """Why the filterpy baseline cannot run (it is an optional extra), or None when it can."""
    import importlib.util

    if importlib.util.find_spec("filterpy") is None:
        return 'filterpy is not installed (pip install "circumnav-jax[bench]")'
    return None


def float32_vs_float64(trials: int = 4096, steps: int = 600, repeats: int = 3) -> dict:
    """N = 3 closed loop in float32 (x64 still enabled: only the data are float32) vs float64."""
    r64 = jax_rate(3, trials, steps, repeats, np.float64)
    r32 = jax_rate(3, trials, steps, repeats, np.float32)
    return {"float64_trial_steps_per_s": r64["trial_steps_per_s"], "float32_trial_steps_per_s": r32["trial_steps_per_s"],
            "ratio_f32_over_f64": r32["trial_steps_per_s"] / r64["trial_steps_per_s"]}


_CHILD = r"""
import json, os, resource, sys
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=%d"
import jax
jax.config.update("jax_enable_x64", True)
from circumnav_jax.bench.closed_loop import jax_rate
r = jax_rate(%d, %d, %d, repeats=1, chunk=%d)
# VmHWM: this process's peak resident set (ru_maxrss would include the parent's at fork)
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")]
r["peak_rss_gib"] = (int(hwm[0].split()[1]) if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) / 2**20
print(json.dumps(r))
"""


def scaling(trial_counts=(100, 1000, 10000, 100000), steps: int = 600, n_agents: int = 3, chunk: int = 2048,
            n_devices: int | None = None, progress=None) -> list:
    """Throughput and peak memory (GiB, the whole process) per trial count, each in a fresh
    subprocess; trials run in chunks of ``chunk`` with streaming metrics."""
    n_devices = n_devices or len(jax.devices())
    rows = []
    for m in trial_counts:
        code = _CHILD % (n_devices, n_agents, m, steps, min(chunk, m))
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env={**os.environ, "XLA_FLAGS": ""})
        if res.returncode != 0:
            raise RuntimeError(f"scaling run with {m} trials failed:\n{res.stderr[-2000:]}")
        r = json.loads(res.stdout.strip().splitlines()[-1])
        r["wall_seconds"] = time.perf_counter() - t0
        rows.append({k: r[k] for k in ("trials", "steps", "chunk", "trial_steps_per_s", "peak_rss_gib",
                                       "compile_seconds", "wall_seconds")})
        if progress:
            progress(rows[-1])
    return rows
