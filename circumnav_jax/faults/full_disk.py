"""The flight log's disk fills while the runtime flies (``circumnav faults``, section
``full_disk``).

Two runtimes fly two test vehicles (:mod:`._flight`); agent 0's process gets a file-size
limit as soon as it is started (``RLIMIT_FSIZE`` with ``prlimit``; Python ignores SIGXFSZ),
so that once its flight log reaches the limit the kernel cuts the write short and then
refuses every further one with EFBIG, as a full disk does with ENOSPC. The limit is set to what the log holds after about a third of
the formation flight. The runtime must keep flying and say so (its flight-log writer flags the
error instead of raising, :class:`circumnav_onboard.runtime_stats.LogHealth` reports it).

Evidence from outside the runtime: a tap hears agent 0's neighbour-link packets (one a
control tick, sent before its setpoint), so its ticks per second before and after the failure
are counted by a listener; the test vehicle's own events say whether it ever lost its
setpoint stream (its offboard-loss failsafe fires after 1 s without one). From the runtime:
its stderr line, its ``log_write_failed`` event, its statistics (``log_write_errors``,
``log_disabled_at_step``, the setpoints sent at the failure and at the end) and the log
itself, read back (the records before the failure intact, the torn one at the end skipped).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ._flight import Flight

__all__ = ["run_full_disk", "figure", "log_limit"]

DT = 0.1


def log_limit(manifest: dict, ticks: int, *, head_bytes: int = 4096) -> int:
    """Bytes of a runtime's flight log after ``ticks`` control ticks (a predict and an update
    record each, their packed vectors' sizes from the manifest) plus ``head_bytes`` for the
    file header, the init record and the events before t0."""
    from circumnav_onboard.flightlog_format import encode_record

    per = 0
    for fn in ("predict", "update"):
        f = manifest["functions"][fn]
        arrays = {}
        for side, key in (("in", "inputs"), ("out", "outputs")):
            sz = f[key]["sizes"]
            arrays.update({f"{side}.f64": np.zeros(sz["float64"]), f"{side}.i32": np.zeros(sz["int32"], np.int32),
                           f"{side}.bool": np.zeros(sz["bool"], bool)})
        per += len(encode_record(fn, arrays, {"k": 1000, "t": 1.7e9 + 0.123456}, seq=1000))
    return int(head_bytes + ticks * per)


def _limit_files(limit: int):
    def apply(pid: int) -> None:
        import resource

        resource.prlimit(pid, resource.RLIMIT_FSIZE, (limit, limit))
    return apply


def run_full_disk(out_dir, *, seed: int = 0, quick: bool = False) -> dict:
    """Fly with agent 0's flight log hitting a full disk a third of the way in.

    Quick: 14 s of formation flight; else 40 s. Returns (JSON): ``log_write_errors`` (failed
    writes the runtime counted), ``log_disabled_at_step`` and ``t_disk_full_s`` (when, after
    t0), ``first_error``, ``records_skipped``, ``log_incomplete``, ``steps_after_disk_full``
    (ticks the tap heard from agent 0 after the failure, until the stop),
    ``steps_after_disk_full_runtime`` (the runtime's own count), ``steps_per_s_before`` and
    ``steps_per_s_after``, ``setpoints_per_s_after`` (the runtime's setpoints from the failure
    to the end of its stream), ``vehicle_offboard_loss`` (the test vehicle's failsafe events
    for agent 0 before the stop: none expected), ``kept_flying`` (after the failure: ticks and
    setpoints at >= 90 % of the rate before it, no offboard loss, a clean exit), ``reported``
    (the stderr line, the event and the statistics all say so), the log read back
    (``log_records``, ``log_truncated``, ``log_corrupt_records``, ``log_bytes``,
    ``log_limit_bytes``), series for the figure and ``seconds``."""
    from circumnav_onboard import link as L
    from circumnav_onboard.flightlog import read_flight_log

    t_start = time.perf_counter()
    out = Path(out_dir)
    duration = 14.0 if quick else 40.0
    fail_ticks = int(round(duration / 3 / DT))
    fl = Flight(out, n_agents=2, duration_s=duration, seed=seed, tap=(0,))
    try:
        limit = log_limit(fl.export(), fail_ticks)
        fl.on_spawn = {0: _limit_files(limit)}
        t0 = fl.start()
        res = fl.finish()
    finally:
        fl.close()
    st = res["stats"].get(0)
    if st is None:
        raise RuntimeError(f"agent 0 wrote no statistics (exit {res['returncodes'].get(0)}); see {out}")
    lg = st.get("log") or {}
    t_fail = lg.get("disabled_at_t")
    # -- the tap: agent 0's ticks as a listener hears them --------------------------------------
    ticks_heard = []
    for t, data, _ in fl.taps[0].heard:
        if len(data) >= L.HEADER.size:
            ts = L.HEADER.unpack_from(data, 0)[5]
            if ts >= t0 - 1e-3:
                ticks_heard.append(ts)
    ticks_heard = np.sort(np.asarray(ticks_heard, float))
    t_stop = res["t_stop"]
    stop_events = [e["t"] for e in st["events"] if e["event"] == "stop"]
    t_end = stop_events[0] if stop_events else t_stop
    if t_fail is not None:
        before = ticks_heard[ticks_heard < t_fail]
        after = ticks_heard[(ticks_heard > t_fail) & (ticks_heard < t_end)]
        rate_before = len(before) / max(t_fail - t0, 1e-9)
        rate_after = len(after) / max(t_end - t_fail, 1e-9)
        ends = [e["t"] for e in st["events"] if e["event"] in ("setpoints_stopped", "mode_exit_done")]
        t_sp_end = max(ends) if ends else t_end
        sp_after = (st["setpoints_sent"] - lg.get("setpoints_at_failure", 0)) / max(t_sp_end - t_fail, 1e-9)
    else:
        after = np.zeros(0)
        rate_before = rate_after = sp_after = float("nan")
    veh = [e for e in res["world"].get("vehicle_events", []) if e["agent"] == 0 and "offboard loss" in e["text"]
           and t0 + e["t_rel"] < t_end]
    lost_stream = [e for e in st["events"] if e["event"] in ("offboard_lost", "setpoints_stopped")
                   and e["t"] < t_end]
    stderr = res["stderr"].get(0, "")
    said = [ln for ln in stderr.splitlines() if "write failed" in ln and "flies on" in ln]
    events_failed = [e for e in st["events"] if e["event"] == "log_write_failed"]
    summary_line = res["stdout"].get(0, "").strip().splitlines()[-1:] or [""]
    kept = bool(t_fail is not None and len(after) > 0 and rate_after >= 0.9 * rate_before
                and sp_after >= 0.9 * rate_before and not veh and not lost_stream and res["returncodes"].get(0) == 0)
    reported = bool(said and events_failed and st.get("log_write_errors", 0) > 0
                    and st.get("log_disabled_at_step") is not None and '"log_write_errors": 0' not in summary_line[0])
    log = read_flight_log(fl.logs[0])
    rec_t = [r.t_write - t0 for r in log.records]
    rec_end = [r.offset for r in log.records[1:]] + [Path(fl.logs[0]).stat().st_size]
    runtime_after = None
    if st.get("log_disabled_at_step") is not None:
        runtime_after = int(st["ticks"] - (st["log_disabled_at_step"] + 1))
    return {
        "log_write_errors": int(st.get("log_write_errors", 0)),
        "log_disabled_at_step": st.get("log_disabled_at_step"),
        "t_disk_full_s": None if t_fail is None else float(t_fail - t0),
        "first_error": lg.get("first_error"), "records_skipped": int(lg.get("records_skipped", 0)),
        "log_incomplete": bool(lg.get("incomplete", False)),
        "steps_after_disk_full": int(len(after)), "steps_after_disk_full_runtime": runtime_after,
        "steps_per_s_before": float(rate_before), "steps_per_s_after": float(rate_after),
        "setpoints_per_s_after": float(sp_after),
        "vehicle_offboard_loss": [e["text"] for e in veh], "stream_lost_events": [e["event"] for e in lost_stream],
        "kept_flying": kept, "reported": reported,
        "stderr_line": said[0] if said else None, "summary_line": summary_line[0],
        "ticks": int(st["ticks"]), "overruns": int(st["overruns"]), "returncode": res["returncodes"].get(0),
        "log_records": len(log.records), "log_truncated": bool(log.truncated),
        "log_corrupt_records": int(log.corrupt_records), "log_skipped_bytes": int(log.skipped_bytes),
        "log_bytes": int(Path(fl.logs[0]).stat().st_size), "log_limit_bytes": int(limit),
        "duration_s": duration,
        "series": {"tick_t": [float(x - t0) for x in ticks_heard], "log_t": [float(x) for x in rec_t],
                   "log_bytes": [int(x) for x in rec_end], "t_stop": float(t_end - t0)},
        "seed": int(seed), "quick": bool(quick), "seconds": time.perf_counter() - t_start,
    }


def figure(result: dict) -> Figure:
    """Agent 0's ticks per second as a listener heard them and its flight log's size against
    time; the disk full and the stop marked."""
    fig = Figure(figsize=(10, 4.2), layout="constrained")
    ax = fig.subplots()
    s = result["series"]
    t = np.asarray(s["tick_t"])
    end = max(s["t_stop"], float(t.max()) if t.size else 0.0)
    bins = np.arange(0.0, end + 1.0, 1.0)
    cnt, edges = np.histogram(t, bins)
    ax.step(edges[:-1], cnt, where="post", label="ticks per second (heard on the link)")
    ax.set_ylim(0, max(12, int(cnt.max()) + 2) if cnt.size else 12)
    ax.set_xlabel("t - t0 (s)")
    ax.set_ylabel("control ticks per second")
    bx = ax.twinx()
    bx.plot(s["log_t"], np.asarray(s["log_bytes"]) / 1e3, color="tab:orange", label="flight log (kB written)")
    bx.axhline(result["log_limit_bytes"] / 1e3, color="tab:orange", ls=":", lw=1, label="disk full (file-size limit)")
    bx.set_ylabel("flight log size (kB)")
    if result["t_disk_full_s"] is not None:
        ax.axvline(result["t_disk_full_s"], color="red", lw=1.5, label="first failed write")
    ax.axvline(s["t_stop"], color="grey", ls="--", lw=1, label="SIGTERM (clean stop)")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = bx.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="lower right")
    t_full = result["t_disk_full_s"]
    ax.set_title(f"full disk at t = {'never' if t_full is None else f'{t_full:.1f} s'}: "
                 f"{result['log_write_errors']} write errors, {result['steps_after_disk_full']} ticks after, "
                 f"kept flying: {result['kept_flying']}, said so: {result['reported']}")
    return fig
