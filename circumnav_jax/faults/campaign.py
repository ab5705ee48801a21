"""The fault campaign behind ``circumnav faults``: every section, one summary, a report.

Sections (each a module of this package, each ``run_*(out_dir, *, seed, quick) -> dict`` and
``figure(result) -> Figure``):

- ``packets``: the neighbour link of a flying runtime under forged, replayed, duplicated,
  reordered, truncated and oversized packets at a high rate (:mod:`.packets`);
- ``mavlink``: the MAVLink reader fed garbage bytes and well-formed but wrong messages
  (:mod:`.mavlink_faults`);
- ``full_disk``: the flight log's disk full while the loop flies (:mod:`.full_disk`);
- ``kill_resume``: SIGKILL at random times during a sweep and a tuning run, each resumed and
  compared with an uninterrupted run (:mod:`.kill_resume`);
- ``torn_logs``: flight logs torn and corrupted at random offsets, read back
  (:mod:`.torn_logs`).

The summary's top-level keys are the campaign's verdict in numbers; :data:`INVARIANTS` names
the ones that must hold (``ok`` is their conjunction, and ``circumnav faults`` exits 1 when one
fails). Each section's own result is under ``sections``; a section that raises is recorded as
an error (and the campaign is not ``ok``), the others still run.
"""

from __future__ import annotations

import json
import time
import traceback
from pathlib import Path
from typing import Callable

SECTIONS = ("packets", "mavlink", "full_disk", "kill_resume", "torn_logs")

HEADLINE = {
    # summary key: (section, key in the section's result)
    "packets_sent_bad": ("packets", "packets_sent_bad"),
    "packets_accepted_bad": ("packets", "packets_accepted_bad"),
    "packets_accepted_good": ("packets", "packets_accepted_good"),
    "deadline_misses": ("packets", "deadline_misses"),
    "steps": ("packets", "steps"),
    "mavlink_garbage_bytes": ("mavlink", "mavlink_garbage_bytes"),
    "mavlink_wrong_sent": ("mavlink", "mavlink_wrong_sent"),
    "mavlink_wrong_accepted": ("mavlink", "mavlink_wrong_accepted"),
    "mavlink_good_accepted_fraction": ("mavlink", "mavlink_good_accepted_fraction"),
    "log_write_errors": ("full_disk", "log_write_errors"),
    "steps_after_disk_full": ("full_disk", "steps_after_disk_full"),
    "kept_flying": ("full_disk", "kept_flying"),
    "disk_full_reported": ("full_disk", "reported"),
    "kills": ("kill_resume", "kills"),
    "resumes_identical": ("kill_resume", "resumes_identical"),
    "torn_logs": ("torn_logs", "torn_logs"),
    "complete_records_lost": ("torn_logs", "complete_records_lost"),
    "partial_records_returned": ("torn_logs", "partial_records_returned"),
}

INVARIANTS: dict[str, tuple[str, Callable[[dict], bool]]] = {
    "no bad packet accepted": ("packets", lambda s: s["packets_sent_bad"] > 0 and s["packets_accepted_bad"] == 0),
    "genuine packets still accepted": ("packets", lambda s: s["packets_accepted_good"] > 0),
    "no wrong MAVLink message accepted": (
        "mavlink", lambda s: s["mavlink_wrong_sent"] > 0 and s["mavlink_wrong_accepted"] == 0),
    "the loop kept flying on a full disk and said so": (
        "full_disk", lambda s: bool(s["kept_flying"]) and bool(s["disk_full_reported"])),
    "every kill resumed to the identical result": (
        "kill_resume", lambda s: s["kills"] > 0 and s["resumes_identical"] == s["kills"]),
    "no complete record lost from a torn log": (
        "torn_logs", lambda s: s["torn_logs"] > 0 and s["complete_records_lost"] == 0),
    "no partial record returned from a torn log": ("torn_logs", lambda s: s["partial_records_returned"] == 0),
}
"""What must hold: label -> (the section that shows it, a predicate on the summary; a missing
number fails it)."""


def _section(name: str):
    """(run, figure) of one section, imported lazily (each pulls in different dependencies)."""
    if name == "packets":
        from . import packets as m

        return m.run_packet_faults, m.figure
    if name == "mavlink":
        from . import mavlink_faults as m

        return m.run_mavlink_faults, m.figure
    if name == "full_disk":
        from . import full_disk as m

        return m.run_full_disk, m.figure
    if name == "kill_resume":
        from . import kill_resume as m

        return m.run_kill_resume, m.figure
    if name == "torn_logs":
        from . import torn_logs as m

        return m.run_torn_logs, m.figure
    raise ValueError(f"unknown fault section {name!r}; available: {', '.join(SECTIONS)}")


def _check(summary: dict, sections) -> dict[str, bool]:
    """Each invariant of the sections that ran: True when it holds."""
    out = {}
    for label, (section, pred) in INVARIANTS.items():
        if section not in sections:
            continue
        try:
            out[label] = bool(pred(summary))
        except (KeyError, TypeError):  # the section failed or lacks the number: not shown
            out[label] = False
    return out


def run_campaign(out_dir, *, seed: int = 0, quick: bool = False, sections=SECTIONS,
                 progress: Callable[[str], None] | None = None) -> dict:
    """Run ``sections`` in order into ``out_dir/<section>/``; write ``results.json``,
    ``report.md`` and one PNG per section into ``out_dir``; return the summary.

    Each section gets its own seed stream (``seed`` and the section's index), so running one
    section alone gives the same numbers as in the whole campaign.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    unknown = [n for n in sections if n not in SECTIONS]
    if unknown:  # before anything runs
        raise ValueError(f"unknown fault section {unknown[0]!r}; available: {', '.join(SECTIONS)}")
    t0 = time.perf_counter()
    results, errors, figures = {}, {}, {}
    for name in sections:
        run, figure = _section(name)
        if progress:
            progress(f"faults: {name} ...")
        sub = out / name
        sub.mkdir(exist_ok=True)
        ts = time.perf_counter()
        try:
            r = run(sub, seed=seed + 1000 * SECTIONS.index(name), quick=quick)
        except Exception as e:  # recorded, the campaign goes on (and is not ok)
            errors[name] = f"{type(e).__name__}: {e}"
            (sub / "error.txt").write_text(traceback.format_exc())
            if progress:
                progress(f"faults: {name} FAILED: {errors[name]}")
            continue
        r = dict(r)
        r.setdefault("seconds", time.perf_counter() - ts)
        results[name] = r
        try:
            fig = figure(r)
            fig.savefig(out / f"{name}.png", dpi=110)
            figures[name] = f"{name}.png"
        except Exception as e:  # a figure that fails is named, the numbers stay
            errors[f"{name}.figure"] = f"{type(e).__name__}: {e}"
        if progress:
            progress(f"faults: {name} done in {r['seconds']:.1f} s")
    summary = {k: results[s][key] for k, (s, key) in HEADLINE.items() if s in results and key in results[s]}
    checks = _check(summary, sections)
    summary.update(quick=bool(quick), seed=seed, sections=results, errors=errors, figures=figures,
                   checks=checks, ok=not errors and all(checks.values()),
                   seconds=time.perf_counter() - t0)
    (out / "results.json").write_text(json.dumps(summary, indent=2, default=float))
    from .report import write_report

    write_report(out, summary)
    return summary
