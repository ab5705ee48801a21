"""Writing the MILUV layout of an imported flight (:mod:`.flight_import`): tags.yaml,
timeshift.yaml, per drone mocap.csv and uwb_range.csv, and the PROVENANCE files that say what
the folder holds. Floats are written with ``repr`` (shortest text that reads back exactly)."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from circumnav_jax.datasets import miluv

__all__ = ["tags_yaml", "write_layout"]

_FOLDER_PROVENANCE = """# Imported flights (circumnav import-flight)

Each experiment folder here was written by `circumnav import-flight` from PX4 ULogs (one per
drone) and a NoopLoop LinkTrack UWB capture, in the MILUV layout that `circumnav study
real-uwb --data DIR --experiment NAME` reads. Its own PROVENANCE.md and import.json name the
inputs, the clocks and offsets, and what was left out.

**`mocap.csv` is not motion capture.** It holds PX4's own estimate of each drone's pose (the
ULog's `vehicle_local_position` and `vehicle_attitude`, in ENU / FLU). The `gt_range` column
of `uwb_range.csv` is the distance of the tags in those estimated poses: "errors against
ground truth" in a study on this folder are errors against the autopilot's estimate.

`tags.yaml`: drone -> {tag id: lever arm "[x, y, z]" in the body frame (x forward, y left,
z up), m}; tag id = 100 + LinkTrack node id.
"""


def _f(x) -> str:
    return repr(float(x))


def tags_yaml(tags: dict, drones: list) -> str:
    """tags.yaml text: drones in ``drones`` order (the study's agent order), tags sorted."""
    lines = ["# UWB tag lever arms in each body frame (FLU, m); tag id = 100 + LinkTrack node id",
             "# written by circumnav import-flight"]
    for d in drones:
        lines.append(f'"{d}":')
        for tid in sorted(t for t, (dd, _) in tags.items() if dd == d):
            arm = tags[tid][1]
            lines.append(f'  "{tid}": "[{", ".join(_f(x) for x in arm)}]"')
    return "\n".join(lines) + "\n"


def _timeshift(t0: float) -> str:
    s = math.floor(t0)
    ns = int(round((t0 - s) * 1e9))
    if ns >= 1_000_000_000:
        s, ns = s + 1, ns - 1_000_000_000
    return (f"# common-clock time (ULog log-start clock, not UTC) of t = 0, s + 1e-9 ns\n"
            f"timeshift_s: {int(s)}\ntimeshift_ns: {ns}\n")


def _write_csv(path: Path, header, rows) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _provenance(summary: dict) -> str:
    c, r = summary["clock"], summary["ranges"]
    off = f"{c['uwb_offset_s']:.6f} s ({c['uwb_offset_source']}"
    if c["alignment"]:
        a = c["alignment"]
        off += (f": median |range - estimate| {a['median_abs_residual_m']:.3f} m over {a['ranges_in_span']} ranges, "
                f"searched {a['searched_s'][0]:.1f}..{a['searched_s'][1]:.1f} s")
    off += ")"
    lines = [
        f"# {summary['experiment']}: an imported flight (circumnav import-flight)", "",
        "**Ground truth here is PX4's estimate, not motion capture**: each drone's `mocap.csv` is its",
        "ULog's `vehicle_local_position` (NED -> ENU) with the `vehicle_attitude` quaternion (FLU -> ENU)",
        "interpolated onto its samples; `gt_range` is the distance of the tags in those poses.", "",
        "## Inputs", "",
        *[f"- {d}: `{p}`" for d, p in summary["ulogs"].items()],
        f"- LinkTrack capture: `{summary['uwb']}` ({summary['capture']['bytes']} bytes, frames "
        f"{summary['capture']['frames']}, {summary['capture']['bytes_skipped']} bytes skipped)", "",
        "## Tags (tag id = 100 + LinkTrack node id; lever arm in the body FLU frame, m)", "",
        *[f"- tag {tid}: node {v['node']} on {v['drone']}, lever arm {v['lever_arm_m']}"
          for tid, v in summary["tags"].items()], "",
        "## Clocks", "",
        "- ULog time: seconds since each log's start (ULog header timestamp), plus the per-drone offset: "
        + ", ".join(f"{d} {o:+g} s" for d, o in c["ulog_offsets_s"].items()),
        f"- LinkTrack time: each frame's `{c['uwb_clock']}_time` / 1000 plus the offset {off}",
        f"- t = 0 of this folder: common-clock {c['t0_s']:.6f} s (timeshift.yaml); every drone has a pose "
        f"from {c['pose_span_s'][0]:.3f} to {c['pose_span_s'][1]:.3f} s",
        "- world origins (ENU, m, added to each drone's positions): "
        + ", ".join(f"{d} {o}" for d, o in c["origins_enu_m"].items()), "",
        "## Ranges", "",
        f"- {r['read']} read, {r['kept']} kept; dropped: " + ", ".join(f"{k} {v}" for k, v in r["dropped"].items()),
        f"- range - estimated tag distance: median |.| {r['median_abs_range_minus_estimate_m']:.3f} m, "
        f"mean {r['mean_range_minus_estimate_m']:+.3f} m",
        "- columns: range = range_raw = the LinkTrack distance; bias = range - gt_range; std = 0 (not reported)",
        "",
    ]
    return "\n".join(lines)


def write_layout(out: Path, experiment: str, tags_text: str, poses: dict, t0: float, t, ev: dict, gt,
                 summary: dict) -> None:
    """Write the folder (see :mod:`.flight_import`); ``t`` the events' common-clock times."""
    tags = {}
    for tid, v in summary["tags"].items():
        tags[int(tid)] = v["drone"]
    per_drone = {}
    for d in poses:
        m = np.array([tags[int(a)] == d or tags[int(b)] == d for a, b in zip(ev["from_tag"], ev["to_tag"])], bool)
        if not m.any():
            raise ValueError(f"drone {d} has no range left after the import's checks ({summary['ranges']['dropped']})")
        per_drone[d] = np.flatnonzero(m)
    exp_dir = out / experiment
    exp_dir.mkdir(parents=True, exist_ok=True)
    (out / "tags.yaml").write_text(tags_text)
    if not (out / "PROVENANCE.md").exists():
        (out / "PROVENANCE.md").write_text(_FOLDER_PROVENANCE)
    (exp_dir / "timeshift.yaml").write_text(_timeshift(t0))
    for d, p in poses.items():
        (exp_dir / d).mkdir(exist_ok=True)
        _write_csv(exp_dir / d / "mocap.csv", miluv.MOCAP_COLUMNS,
                   ([_f(tt - t0), *map(_f, pos), *map(_f, q)] for tt, pos, q in zip(p.t, p.position, p.quaternion)))
        rows = []
        for k in per_drone[d]:
            rows.append([_f(t[k] - t0), _f(ev["distance"][k]), _f(ev["distance"][k]), int(ev["from_tag"][k]),
                         int(ev["to_tag"][k]), _f(gt[k]), _f(ev["distance"][k] - gt[k]), "0.0"])
        _write_csv(exp_dir / d / "uwb_range.csv", miluv.UWB_COLUMNS, rows)
    (exp_dir / "PROVENANCE.md").write_text(_provenance(summary))
