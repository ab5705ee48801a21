"""Step-latency and wake-up-jitter benchmark of the onboard runtime on this computer.

``python -m circumnav_onboard.bench ARTIFACTS [--seconds 30] [--json]`` (and ``circumnav
bench-onboard``, which exports first). Run it on the companion computer before a flight.

What is measured: every agent of the exported swarm size runs its real per-agent code
(:class:`.runtime.AgentCore`: the exported predict and update, packing, checks, the
flight-log copies) on a 10 Hz loop on absolute deadlines, as :class:`.runtime.Runtime` runs
it, at SCHED_FIFO priority when allowed, with the agents hovering about a still target
(exact ranges at 200 Hz, detections at 10 Hz, every message delivered). The agents run one
after another in one process, so each agent's step is timed as on its own computer (not
preempted by the others) but after the others have run (their code and data evict the
caches, as a busy companion computer's other processes would). Reported per agent: step
latency (predict + update) p50/p99/max, and the loop's wake-up jitter (wake time minus
deadline) p50/p99/max. The flight log: each agent writes its records (init, predict, update,
events) to a file in a temporary directory after its step, as the runtime does once the
setpoint is out (``flight_log=False``: none); ``flightlog_write_us_median`` (and ``_p99``) is
the time of one record's write (an agent's flush of a step divided by its records: encoding,
CRCs, ``os.write``), the median over every agent's steps; ``flightlog_records_per_step`` how
many an agent writes per step. (Moved here from a test: a time is a measurement, not a test.)

Never imports ``circumnav_jax``.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import tempfile
import time

import numpy as np

from .artifacts import load_artifacts
from .flightlog import FlightLogWriter
from .runtime import AgentCore, _realtime

__all__ = ["run_bench", "main"]


def run_bench(artifacts_dir: str, seconds: float = 30.0, *, realtime_priority: int | None = 10,
              period_s: float | None = None, gc_control: bool = True, flight_log: bool = True) -> dict:
    with tempfile.TemporaryDirectory(prefix="circumnav-bench-") as log_dir:
        return _run(artifacts_dir, seconds, realtime_priority, period_s, gc_control, log_dir if flight_log else None)


def _run(artifacts_dir, seconds, realtime_priority, period_s, gc_control, log_dir) -> dict:
    sched, note = _realtime(realtime_priority)  # first: XLA's threads inherit it
    art = load_artifacts(artifacts_dir)
    N, dt = art.n_agents, period_s or art.dt
    target = np.array([10.0, 0.0])
    ang = np.linspace(0.0, 2 * np.pi, N, endpoint=False) + 0.3
    pos = target + 3.0 * np.stack([np.cos(ang), np.sin(ang)], -1)
    psi = np.arctan2(target[1] - pos[:, 1], target[0] - pos[:, 0])
    logs = [None] * N if log_dir is None else [
        FlightLogWriter(os.path.join(log_dir, f"agent{i}.cnlog"), {"agent": i, "bench": True}) for i in range(N)]
    cores = [AgentCore(art, i, pos, log=logs[i]) for i in range(N)]
    R = [0.01, 0.0, 0.01]
    t0 = time.time() + 0.2
    for i, c in enumerate(cores):
        c.add_detection(True, pos[i] - target, R, t0)
        c.initialise(t0, np.r_[pos[i], 2.0], float(psi[i]))
    n_ticks = int(round(seconds / dt))
    if gc_control:  # as the runtime: no garbage collection inside a step (see runtime.Runtime.run)
        gc.collect()
        gc.freeze()
        gc.disable()
    lat = np.zeros((n_ticks, N))
    log_us, log_n = np.full((n_ticks, N), np.nan), np.zeros((n_ticks, N), int)
    jit = np.zeros(n_ticks)
    overruns = 0
    for k in range(n_ticks):
        t_k = t0 + (k + 1) * dt
        while True:
            now = time.time()
            if now >= t_k:
                break
            time.sleep(t_k - now)
        jit[k] = (time.time() - t_k) * 1e3
        for i, c in enumerate(cores):  # what arrived during the period (outside the timing)
            for j in c.nbr:
                d = float(np.linalg.norm(pos[i] - pos[j]))
                for _ in range(int(round(200 * dt))):
                    c.add_range(j, d, t_k)
            c.add_detection(True, pos[i] - target, R, t_k)
        wires, ta = [], []
        for i, c in enumerate(cores):
            s = time.perf_counter()
            wires.append(c.phase_a(k, t_k, np.r_[pos[i], 2.0], float(psi[i]), True))
            ta.append(time.perf_counter() - s)
        for i, c in enumerate(cores):
            for j, w in enumerate(wires):
                if j != i:
                    c.add_message(j, w, k)
        for i, c in enumerate(cores):
            s = time.perf_counter()
            cmd = c.phase_b(k, t_k, True, True)
            lat[k, i] = (ta[i] + time.perf_counter() - s) * 1e3
            log_n[k, i] = len(c.log_queue)
            if c.log is not None and log_n[k, i]:  # after the step, as the runtime once the setpoint is out
                s = time.perf_counter()
                c.flush_log()
                log_us[k, i] = (time.perf_counter() - s) * 1e6 / log_n[k, i]
            c.log_queue.clear()
            if not np.all(np.isfinite(cmd.u)):
                raise RuntimeError(f"agent {i}: non-finite command in the benchmark")
        if time.time() > t0 + (k + 2) * dt:
            overruns += 1
        if gc_control:
            gc.collect(0)  # between steps
    if gc_control:
        gc.enable()
    for w in logs:
        if w is not None:
            w.close()
    q = lambda a, p: float(np.percentile(a, p))  # noqa: E731
    lu = log_us[np.isfinite(log_us)]
    agents = {i: {"p50": q(lat[:, i], 50), "p99": q(lat[:, i], 99), "max": float(lat[:, i].max())} for i in range(N)}
    return {"n_agents": N, "period_s": dt, "ticks": n_ticks, "scheduler": sched, "scheduler_note": note,
            "cpu_count": os.cpu_count(), "step_latency_ms": agents,
            "step_latency_p99_ms": max(a["p99"] for a in agents.values()),
            "jitter_ms": {"p50": q(jit, 50), "p99": q(jit, 99), "max": float(jit.max())},
            "jitter_p99_ms": q(jit, 99), "overruns": overruns, "warmup_latency_ms": art.warmup_latency_ms,
            "flightlog_write_us_median": q(lu, 50) if lu.size else None,
            "flightlog_write_us_p99": q(lu, 99) if lu.size else None,
            "flightlog_records_per_step": float(log_n[1:].mean()) if log_dir is not None and n_ticks > 1 else 0.0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m circumnav_onboard.bench", description=__doc__.split("\n\n")[0])
    p.add_argument("artifacts")
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--no-realtime", action="store_true", help="the default scheduler instead of SCHED_FIFO")
    p.add_argument("--gc-in-steps", action="store_true", help="leave Python's garbage collector on during steps")
    p.add_argument("--no-flight-log", action="store_true", help="no flight log written (its cost not measured)")
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    r = run_bench(a.artifacts, a.seconds, realtime_priority=None if a.no_realtime else 10,
                  gc_control=not a.gc_in_steps, flight_log=not a.no_flight_log)
    if a.json:
        print(json.dumps(r, indent=2))
    else:
        print(f"{r['n_agents']} agents, {r['ticks']} ticks at {1 / r['period_s']:g} Hz ({r['scheduler']}): step latency "
              f"p99 {r['step_latency_p99_ms']:.3f} ms (worst agent), jitter p99 {r['jitter_p99_ms']:.3f} ms, "
              f"{r['overruns']} overruns" + ("" if r["flightlog_write_us_median"] is None else
              f", flight log {r['flightlog_write_us_median']:.0f} us per record (median)"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
