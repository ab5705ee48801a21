"""Kill and resume: SIGKILL a sweep and a tuning run at random times, resume each by re-running
the same command, and compare the result with an uninterrupted reference bit for bit.

Each job (:data:`JOBS`: a small ``circumnav sweep`` into a Zarr store of 36 blocks, a small
``circumnav tune`` with a checkpoint every 2 of its 40 steps) is a ``circumnav`` subprocess
(``sys.executable -m circumnav_jax.cli.main``); its progress is polled from its files
(finished sweep blocks: the ``done`` marker chunks; the tuning checkpoint's step, + 1 once
the tuned file is written):

1. the reference: the command once, uninterrupted, into a fresh ``--out``; its progress
   timeline is kept;
2. a killed run, in another fresh ``--out``: launch the same command; once this launch shows
   progress (start-up and compilation are over), a kill point is drawn uniformly over the
   work it still has, on the reference's timeline, and placed on this launch's progress
   (:class:`_KillPlan`); SIGKILL there; a kill counts only if the process was still running
   and died of signal 9. Re-launch the same command (the resume) and kill it again, until the
   job's kills are spent; then re-launch it to completion;
3. compare: a sweep's every variable and coordinate (values bit for bit, dtype, shape) and
   its attributes but the creation time; a tuning run's tuned file without its timings
   (values, arrays, loss curve, evaluation, configuration, fingerprint) and its final
   checkpoint (z, optimiser state, best point, history without timings).

A launch that finishes before its kill point is a miss: its run is complete and compared,
the job's remaining kills go to a new run (a resume that starts from the last checkpoint has
no progress left to kill in, and is not a miss). A resume that exits with an error, or hangs,
is recorded with its stderr and ends the job (a finding). All launches share a JAX persistent
compilation cache under ``out_dir`` (unless ``JAX_COMPILATION_CACHE_DIR`` is set), so a
resume does not compile for minutes; the reference, the first launch, compiles from scratch,
so the comparison also covers cached executables.

Two crash windows too narrow for random kills to hit often were found by reading the writes
and interrupting at them (``tests/faults/test_kill_resume.py``), and fixed: a sweep killed
while creating its store left a half-made store that every re-run refused as "a different
sweep" (the store is now built beside ``--out`` and renamed into place); a tuning run that
stopped early and was killed before writing its file resumed past its stopping step (the
checkpoint's patience count now stops it).

:func:`run_kill_resume` returns a JSON-serialisable dict; :func:`figure` draws each job's
launches, kills and resumes.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

__all__ = ["JOBS", "run_kill_resume", "figure", "compare_sweeps", "compare_tuned"]

_CHUNK = re.compile(r"^\d+\.\d+$")
_POLL_S = 0.02


class _Job(NamedTuple):
    name: str
    args: tuple  # the circumnav arguments, without --out
    out_name: str  # the --out inside a run's folder
    total: int  # progress units of a complete run
    progress: Callable  # (out path) -> a callable () -> units done now
    compare: Callable  # (reference out, run out) -> list of differences (empty: identical)


# -- progress ------------------------------------------------------------------------------

def _sweep_progress(store: Path):
    """Finished blocks: the ``done`` marker chunks (written after a block's data; each chunk
    file is written atomically, all-False chunks are not written)."""
    done = store / "done"

    def units() -> int:
        try:
            return sum(1 for n in os.listdir(done) if _CHUNK.match(n))
        except FileNotFoundError:
            return 0
    return units


def _tune_progress(out: Path):
    """The step of the tuning checkpoint (written atomically after every validation), and one
    more once the tuned file is written (atomically, after the final evaluation)."""
    ckpt = Path(str(out) + ".ckpt.npz")
    seen = {"sig": None, "step": 0}

    def units() -> int:
        step = _step()
        return step + 1 if out.exists() else step

    def _step() -> int:
        try:
            st = ckpt.stat()
        except FileNotFoundError:
            return 0
        sig = (st.st_ino, st.st_mtime_ns, st.st_size)
        if sig != seen["sig"]:
            try:
                with np.load(ckpt) as f:
                    seen["step"] = int(f["step"])
                seen["sig"] = sig
            except (OSError, ValueError, KeyError, EOFError):
                pass  # replaced while opening: read it at the next poll
        return seen["step"]
    return units


# -- comparison ----------------------------------------------------------------------------

def compare_sweeps(a: Path, b: Path) -> list[str]:
    """Differences between two sweep stores: every variable and coordinate (names, dims,
    dtype, values bit for bit, NaN = NaN), the attributes but ``created``; and both complete."""
    import xarray as xr

    da, db = xr.open_zarr(a, consolidated=False), xr.open_zarr(b, consolidated=False)
    diffs = []
    if set(da.variables) != set(db.variables):
        diffs.append(f"variables {sorted(da.variables)} != {sorted(db.variables)}")
    for v in sorted(set(da.variables) & set(db.variables)):
        x, y = da[v], db[v]
        if x.dims != y.dims or x.dtype != y.dtype or x.shape != y.shape:
            diffs.append(f"{v}: {x.dims} {x.dtype} {x.shape} != {y.dims} {y.dtype} {y.shape}")
            continue
        xv, yv = x.values, y.values
        nan_ok = xv.dtype.kind in "fc"
        if not np.array_equal(xv, yv, equal_nan=nan_ok):
            n = int(np.sum(~((xv == yv) | (np.isnan(xv) & np.isnan(yv))))) if nan_ok else int(np.sum(xv != yv))
            diffs.append(f"{v}: {n} of {xv.size} values differ")
    skip = {"created"}
    ka, kb = set(da.attrs) - skip, set(db.attrs) - skip
    if ka != kb:
        diffs.append(f"attributes {sorted(ka)} != {sorted(kb)}")
    diffs += [f"attribute {k}: {da.attrs[k]!r} != {db.attrs[k]!r}" for k in sorted(ka & kb) if da.attrs[k] != db.attrs[k]]
    for name, d in (("reference", da), ("run", db)):
        if "done" in d and not bool(np.all(d["done"].values)):
            diffs.append(f"the {name} store is not complete")
    return diffs


_TUNE_TIMINGS = {"seconds", "grad_cost_ratio", "grad_step_seconds_median", "forward_seconds_median",
                 "compile_seconds", "resumed_from"}
_HIST_TIMINGS = {"grad_seconds", "forward_seconds"}


def compare_tuned(a: Path, b: Path) -> list[str]:
    """Differences between two tuning runs: the tuned files (all but the timings, the step
    resumed from and the creation time) and their final checkpoints (every array; the history
    without its timings)."""
    diffs = []
    ra, rb = (json.loads(Path(p).read_text()) for p in (a, b))
    for r in (ra, rb):
        for k in _TUNE_TIMINGS:
            r.pop(k, None)
        r.get("provenance", {}).pop("created", None)
    for k in sorted(set(ra) | set(rb)):
        if ra.get(k) != rb.get(k):
            diffs.append(f"tuned file {k}: {json.dumps(ra.get(k))[:200]} != {json.dumps(rb.get(k))[:200]}")
    with np.load(str(a) + ".ckpt.npz") as fa, np.load(str(b) + ".ckpt.npz") as fb:
        if set(fa.files) != set(fb.files):
            diffs.append(f"checkpoint entries {sorted(fa.files)} != {sorted(fb.files)}")
        for k in sorted(set(fa.files) & set(fb.files)):
            x, y = fa[k], fb[k]
            if k == "hist":
                hx, hy = json.loads(str(x)), json.loads(str(y))
                hx, hy = ({n: v for n, v in h.items() if n not in _HIST_TIMINGS} for h in (hx, hy))
                if hx != hy:
                    diffs.append("checkpoint history differs")
            elif x.dtype != y.dtype or x.shape != y.shape or not np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"):
                diffs.append(f"checkpoint {k} differs")
    return diffs


# -- the jobs ------------------------------------------------------------------------------

JOBS = (
    _Job("sweep", ("sweep", "relative-localization", "--param", "a=0.05:0.4:6", "--param", "vio_sigma=0.01,0.03",
                   "--trials", "24", "--trial-chunk", "4", "--grid-rows", "1", "--steps", "400", "--seed", "3",
                   "--json"),
         "sweep.zarr", 36, _sweep_progress, compare_sweeps),
    _Job("tune", ("tune", "--params", "kp,kv", "--steps", "40", "--trials", "4", "--horizon", "3",
                  "--validation-trials", "4", "--test-trials", "4", "--eval-every", "2", "--patience", "100",
                  "--seed", "3", "--json"),
         "tuned.json", 41, _tune_progress, compare_tuned),
)


# -- launching and killing -----------------------------------------------------------------

def _tail(path: Path, n: int = 1500) -> str:
    try:
        return path.read_text(errors="replace")[-n:]
    except FileNotFoundError:
        return ""


class _KillPlan:
    """When to kill one launch. At its first progress (``u1`` units; start-up and compilation
    are over) a time is drawn uniformly over the reference's remaining work: from when the
    reference had ``u1`` units to when it was complete. Where the reference was at that time
    (``target`` units, and ``past`` seconds after reaching them) is where this launch is
    killed: once it has ``target`` units, ``past`` seconds later, scaled by this launch's
    speed against the reference's; so a loaded machine moves the kill time but not where in
    the work it falls; no kill once the result is complete (the last unit of progress)."""

    def __init__(self, rng: np.random.Generator, ref_events: list, total: int):
        self.rng, self.total = rng, total
        self.t = np.asarray([e[0] for e in ref_events], float)
        self.u = np.asarray([e[1] for e in ref_events])
        self.first = self.reached = None
        self.record: dict = {}

    def _t_ref(self, u: int) -> float:
        """When the reference first had ``u`` units or more."""
        return float(self.t[np.argmax(self.u >= u)])

    def __call__(self, now: float, u: int, u0: int) -> bool:
        if self.first is None:
            if u <= u0 or u >= self.total:
                return False
            self.first = (now, u)
            t_a, t_b = self._t_ref(u), self._t_ref(self.total)
            t_star = t_a + float(self.rng.uniform(0.0, t_b - t_a))
            i = int(np.searchsorted(self.t, t_star, side="right")) - 1
            self.target = max(int(self.u[i]), u)
            self.past = t_star - max(float(self.t[i]), t_a)
            self.record = {"drawn_s": round(t_star - t_a, 4), "of_s": round(t_b - t_a, 4),
                           "target_units": self.target}
        if u < self.target or u >= self.total:  # not there yet; or the result is complete: no kill
            return False
        if self.reached is None:
            t1, u1 = self.first
            ref_s = self._t_ref(self.target) - self._t_ref(u1)
            speed = (now - t1) / ref_s if ref_s > 0.5 else 1.0
            self.reached, self.speed = now, float(np.clip(speed, 0.25, 4.0))
            self.record["speed"] = round(self.speed, 3)
        return now >= self.reached + self.past * self.speed


def _watch(p, units, u0: int, plan, t0: float, t_job: float, timeout_s: float):
    """Poll a launch's progress until it exits, or SIGKILL it when ``plan`` says so (or at the
    timeout): (returncode, killed by the plan, timed out, kill time, progress events)."""
    events = [[round(t0 - t_job, 3), u0]]
    kill_time = None
    killed = timed_out = False
    while True:
        rc = p.poll()
        now = time.monotonic()
        u = units()
        if u != events[-1][1]:
            events.append([round(now - t_job, 3), u])
        if rc is not None:
            break
        due = plan is not None and plan(now, u, u0)
        if due or now - t0 > timeout_s:
            timed_out = not due
            if p.poll() is None:  # still running (not yet waited for: the pid is still ours)
                kill_time = time.monotonic()
                os.kill(p.pid, signal.SIGKILL)
                rc = p.wait()
                killed = rc == -signal.SIGKILL and not timed_out
            else:
                rc = p.returncode
            break
        time.sleep(_POLL_S)
    return rc, killed, timed_out, kill_time, events


def _launch(job: _Job, run_dir: Path, env: dict, t_job: float, plan: _KillPlan | None, timeout_s: float) -> dict:
    """One launch of the job's command into ``run_dir``, SIGKILLed when ``plan`` says so
    (None: run to completion)."""
    out = run_dir / job.out_name
    cmd = [sys.executable, "-m", "circumnav_jax.cli.main", *job.args, "--out", str(out)]
    units = job.progress(out)
    u0 = units()
    n = len(list(run_dir.glob("launch*.stderr")))
    f_out, f_err = run_dir / f"launch{n}.stdout", run_dir / f"launch{n}.stderr"
    t0 = time.monotonic()
    with open(f_out, "wb") as so, open(f_err, "wb") as se:
        p = subprocess.Popen(cmd, stdout=so, stderr=se, env=env, cwd=run_dir)
    try:
        rc, killed, timed_out, kill_time, events = _watch(p, units, u0, plan, t0, t_job, timeout_s)
    finally:
        if p.poll() is None:  # this process is being interrupted: leave no job running
            p.kill()
            p.wait()
    t1 = time.monotonic()
    u_end = units()
    if u_end != events[-1][1]:
        events.append([round(t1 - t_job, 3), u_end])
    rec = {"start": round(t0 - t_job, 3), "end": round(t1 - t_job, 3), "returncode": rc, "killed": killed,
           "timed_out": timed_out, "units_at_start": u0, "units_at_end": u_end, "events": events}
    if plan is not None:
        rec["plan"] = plan.record
    if killed:
        rec["kill_time"] = round(kill_time - t_job, 3)
        rec["kill_after_start_s"] = round(kill_time - t0, 3)
    if rc not in (0, -signal.SIGKILL) or timed_out:
        rec["stderr_tail"] = _tail(f_err)
    return rec


def _run_job(job: _Job, out_dir: Path, kills: int, rng: np.random.Generator, env: dict) -> dict:
    t_job = time.monotonic()
    root = out_dir / job.name
    shutil.rmtree(root, ignore_errors=True)
    (root / "reference").mkdir(parents=True)
    ref = _launch(job, root / "reference", env, t_job, None, timeout_s=3600)
    ref_ok = ref["returncode"] == 0 and ref["units_at_end"] == job.total
    result = {"name": job.name, "command": "circumnav " + " ".join(job.args) + f" --out {job.out_name}",
              "progress_units": job.total, "reference": ref, "reference_ok": ref_ok, "runs": []}

    left, misses = kills, 0
    while ref_ok and left > 0 and len(result["runs"]) < kills + 3:
        run_dir = root / f"run{len(result['runs'])}"
        run_dir.mkdir()
        run = {"out": str(run_dir / job.out_name), "launches": [], "kills": 0, "failed": False}
        while True:
            want_kill = left > 0
            plan = _KillPlan(rng, ref["events"], job.total) if want_kill else None
            la = _launch(job, run_dir, env, t_job, plan,
                         timeout_s=20 * (ref["end"] - ref["start"]) + 120)
            run["launches"].append(la)
            if la["killed"]:
                run["kills"] += 1
                left -= 1
                continue
            if la["returncode"] != 0 or la["timed_out"]:
                run["failed"] = True  # a resume that fails (or hangs) is a finding: the run ends here
            elif plan is not None and plan.first is not None:
                la["missed"] = True  # finished before its kill time: complete, the kills left go to a new run
                misses += 1
            break
        try:
            run["differences"] = (["a launch failed"] if run["failed"] else
                                  job.compare(root / "reference" / job.out_name, run_dir / job.out_name))
        except (OSError, ValueError, KeyError) as e:  # a missing or unreadable result
            run["differences"] = [f"cannot compare: {type(e).__name__}: {e}"]
        run["identical"] = not run["differences"]
        run["kill_times"] = [la["kill_after_start_s"] for la in run["launches"] if la["killed"]]
        result["runs"].append(run)
        if run["failed"]:
            break
    runs = [x for x in result["runs"] if x["kills"]]
    result.update(kills=sum(x["kills"] for x in runs), kill_misses=misses,
                  resumes_identical=sum(x["kills"] for x in runs if x["identical"]),
                  killed_runs=len(runs), runs_identical=sum(1 for x in runs if x["identical"]),
                  failed_resumes=sum(1 for x in result["runs"] if x["failed"]),
                  kill_times=[t for x in runs for t in x["kill_times"]],
                  identical=bool(runs) and all(x["identical"] for x in runs),
                  seconds=round(time.monotonic() - t_job, 3))
    return result


def run_kill_resume(out_dir: Path, *, seed: int = 0, quick: bool = False, jobs=None) -> dict:
    """Kill and resume each job of :data:`JOBS` (``jobs``: their names, default all) under
    ``out_dir``: 1 SIGKILL per job with ``quick``, else 3; kill times from
    ``numpy.random.default_rng([seed, job index])``.

    Returns ``kills`` (SIGKILLs delivered to a running job process, which died of signal 9),
    ``resumes_identical`` (kills whose run, resumed to completion, equals the reference
    bit for bit), ``killed_runs``, ``runs_identical``, ``kill_misses`` (launches that finished
    before their kill time), ``failed_resumes`` (resumes that exited with an error or hung),
    ``jobs`` (per job: ``command``, ``kill_times`` (s after each killed launch started),
    ``identical``, ``seconds``, the reference and every launch with its progress events),
    ``seconds``, ``seed``, ``quick``.
    """
    t0 = time.monotonic()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    selected = [j for j in JOBS if jobs is None or j.name in jobs]
    if jobs is not None and len(selected) != len(set(jobs)):
        raise ValueError(f"unknown job in {jobs!r}; the jobs are {', '.join(j.name for j in JOBS)}")
    env = dict(os.environ)
    env.setdefault("JAX_COMPILATION_CACHE_DIR", str(out_dir / "jax-cache"))
    kills = 1 if quick else 3
    res = [_run_job(j, out_dir, kills, np.random.default_rng([seed, JOBS.index(j)]), env) for j in selected]
    keys = ("kills", "resumes_identical", "killed_runs", "runs_identical", "kill_misses", "failed_resumes")
    return {**{k: int(sum(r[k] for r in res)) for k in keys}, "jobs": res,
            "seconds": round(time.monotonic() - t0, 3), "seed": int(seed), "quick": bool(quick)}


def _first_progress(la: dict) -> float:
    """When a launch first showed progress (its end when it showed none)."""
    moved = [e[0] for e in la["events"][1:] if e[1] > la["units_at_start"]]
    return moved[0] if moved else la["end"]


def figure(result: dict):
    """Per job, left: every launch on the job's timeline, start-up (import, compilation) in
    grey, work in colour, each SIGKILL a cross; right: progress (finished sweep blocks; the
    tuning checkpoint's step, + 1 once the tuned file is written) against the seconds of work
    (from a launch's first progress): the reference in grey, each launch of a killed run in its
    run's colour, each resume going on where its kill (a cross) was, a circle at the end of a
    run that equals the reference (a square: differs)."""
    from matplotlib.figure import Figure

    jobs = result.get("jobs", [])
    fig = Figure(figsize=(12, 3.4 * max(len(jobs), 1)), layout="constrained")
    axes = fig.subplots(max(len(jobs), 1), 2, squeeze=False, width_ratios=(1, 1.3))
    for (gx, ax), job in zip(axes, jobs):
        rows = [("reference", job["reference"], "0.5")]
        for i, run in enumerate(job["runs"]):
            rows += [(f"run {i}, launch {k}", la, f"C{i}") for k, la in enumerate(run["launches"])]
        for y, (label, la, color) in enumerate(rows):
            t1 = _first_progress(la)
            gx.barh(y, t1 - la["start"], left=la["start"], color="0.85", height=0.6)
            gx.barh(y, la["end"] - t1, left=t1, color=color, height=0.6)
            if la["killed"]:
                gx.plot(la["kill_time"], y, "x", color="red", ms=9, mew=2)
        gx.set_yticks(range(len(rows)), [r[0] for r in rows], fontsize=8)
        gx.invert_yaxis()
        gx.set(xlabel="seconds since the job started", title=f"{job['name']}: launches (grey: start-up)")
        gx.title.set_fontsize(9)

        ref = job["reference"]
        t1 = _first_progress(ref)
        ev = np.asarray([[t1, ref["units_at_start"]]] + [e for e in ref["events"] if e[0] > t1 - 1e-9], float)
        ax.step(ev[:, 0] - t1, ev[:, 1], where="post", color="0.6", lw=2, label="reference")
        for i, run in enumerate(job["runs"]):
            x0 = 0.0  # a resume's work goes on where the killed launch's stopped
            for k, la in enumerate(run["launches"]):
                t1 = _first_progress(la)
                e = [[t1, la["units_at_start"]]] + [ev_ for ev_ in la["events"] if ev_[0] > t1 - 1e-9]
                if la["killed"]:
                    e.append([la["kill_time"], la["units_at_end"]])
                e = np.asarray(e, float)
                ax.step(x0 + e[:, 0] - t1, e[:, 1], where="post", color=f"C{i}", lw=1.2,
                        label=f"run {i} ({run['kills']} kills)" if k == 0 else None)
                if la["killed"]:
                    ax.plot(x0 + la["kill_time"] - t1, la["units_at_end"], "x", color="red", ms=9, mew=2)
                else:
                    ax.plot(x0 + e[-1, 0] - t1, e[-1, 1], "o" if run["identical"] else "s", color=f"C{i}",
                            mfc="none" if run["identical"] else f"C{i}", ms=9)
                x0 += e[-1, 0] - t1
        unit = "blocks done" if job["name"] == "sweep" else "checkpoint step (+1: tuned file)"
        ax.set(xlabel="seconds of work (since the first progress; a resume goes on where its kill was)",
               ylabel=unit, title=f"{job['name']}: {job['kills']} kills, {job['resumes_identical']} resumed "
                                  "identically")
        ax.title.set_fontsize(9)
        ax.legend(loc="lower right", fontsize=8)
    return fig
