"""``report.md`` of the fault campaign, generated from its summary (:mod:`.campaign`)."""

from __future__ import annotations

from pathlib import Path

_ROWS = (
    ("packets", "bad packets sent to a flying runtime's neighbour link", "packets_sent_bad"),
    ("packets", "bad packets accepted (must be 0)", "packets_accepted_bad"),
    ("packets", "genuine packets accepted during the flood", "packets_accepted_good"),
    ("packets", "control steps flown during the flood", "steps"),
    ("packets", "deadline misses during the flood (load-dependent, reported)", "deadline_misses"),
    ("mavlink", "garbage bytes fed to the MAVLink reader", "mavlink_garbage_bytes"),
    ("mavlink", "well-formed but wrong MAVLink messages sent", "mavlink_wrong_sent"),
    ("mavlink", "wrong MAVLink messages accepted (must be 0)", "mavlink_wrong_accepted"),
    ("mavlink", "genuine MAVLink messages parsed amid the garbage (fraction)", "mavlink_good_accepted_fraction"),
    ("full_disk", "flight-log write errors on the full disk", "log_write_errors"),
    ("full_disk", "control steps flown after the disk filled", "steps_after_disk_full"),
    ("full_disk", "kept flying", "kept_flying"),
    ("full_disk", "said so", "disk_full_reported"),
    ("kill_resume", "SIGKILLs delivered during sweeps and tuning runs", "kills"),
    ("kill_resume", "killed runs resumed to the identical result (must equal the kills)", "resumes_identical"),
    ("torn_logs", "flight logs torn or corrupted at random offsets", "torn_logs"),
    ("torn_logs", "complete records lost (must be 0)", "complete_records_lost"),
    ("torn_logs", "partial or altered records returned (must be 0)", "partial_records_returned"),
)


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "NO"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def write_report(out_dir, summary: dict) -> Path:
    """Write ``out_dir/report.md`` from ``summary``; returns its path."""
    out = Path(out_dir)
    lines = ["# Fault campaign", "",
             f"{'Quick' if summary.get('quick') else 'Full'} campaign, seed {summary.get('seed')}, "
             f"{summary.get('seconds', 0.0):.0f} s. Verdict: **{'all invariants hold' if summary.get('ok') else 'FAILED'}**.",
             "", "| check | holds |", "|---|---|"]
    lines += [f"| {label} | {_fmt(v)} |" for label, v in summary.get("checks", {}).items()]
    lines += ["", "| section | measure | value |", "|---|---|---|"]
    lines += [f"| {sec} | {label} | {_fmt(summary[key])} |" for sec, label, key in _ROWS if key in summary]
    if summary.get("errors"):
        lines += ["", "## Errors", ""]
        lines += [f"- `{k}`: {v} (traceback in `{k.split('.')[0]}/error.txt`)" for k, v in summary["errors"].items()]
    lines += ["", "## Figures", ""]
    for name, png in summary.get("figures", {}).items():
        sec = summary["sections"].get(name, {})
        lines += [f"### {name} ({sec.get('seconds', 0.0):.0f} s)", "", f"![{name}]({png})", ""]
    lines += ["Each section's full result is under `sections` in `results.json`."]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
