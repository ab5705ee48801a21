"""Bring your own flight: PX4 ULogs (one per drone) and a LinkTrack UWB capture into the MILUV
layout, so that ``circumnav study real-uwb --data DIR --experiment NAME`` runs on it unchanged
(``circumnav import-flight``; the layout is the one :func:`circumnav_jax.datasets.miluv.load_experiment`
reads).

What is written (``DIR`` = ``out``, ``NAME`` = ``experiment``)::

    DIR/tags.yaml                    drone -> {tag id: "[x, y, z]"} lever arms (body FLU, m)
    DIR/PROVENANCE.md                what the folder is (written once; kept if present)
    DIR/NAME/timeshift.yaml          the common-clock time of t = 0 (timeshift_s, timeshift_ns)
    DIR/NAME/PROVENANCE.md           this import: inputs, clocks, offsets, counts
    DIR/NAME/import.json             the same, as the importer's summary
    DIR/NAME/<drone>/mocap.csv       the ULog's pose (see "ground truth" below)
    DIR/NAME/<drone>/uwb_range.csv   every drone-to-drone range this drone took part in

The decisions (also in docs/design.md, "Your own flight in the real-uwb study"):

* **Ground truth is PX4's estimate.** ``mocap.csv`` holds the ULog's
  ``vehicle_local_position`` (x, y, z; NED -> ENU) at its own sample times and the
  ``vehicle_attitude`` quaternion (FRD -> NED as FLU -> ENU, :mod:`.ulog`) interpolated onto
  them (normalised linear interpolation). It is the autopilot's EKF output, not motion
  capture: the study's "error against ground truth" is then an error against PX4's estimate,
  and ``gt_range`` is the distance of the tags in the two estimated poses. Samples whose
  position is not finite or flagged invalid (``xy_valid`` / ``z_valid`` false), or outside the
  attitude samples' time span, are left out (counted).
* **One world frame.** The drones' local frames must share an origin and orientation (as with
  external vision / motion-capture fusion); otherwise ``origins`` {drone: (east, north, up)}
  shifts a drone's positions (m, added).
* **Clocks.** A ULog's time is seconds since its log start (the ULog header timestamp; PX4 logs
  from arming by default, so drones armed together start together), plus ``ulog_offsets``
  {drone: s} (default 0): t_common = t_log + offset. A LinkTrack range's time is its frame's
  ``system_time`` (the network-synchronised ms clock; ``clock="local"``: the module's own)
  / 1000 plus ``uwb_offset``: t_common = t_uwb + uwb_offset. ``uwb_offset="auto"`` picks the
  offset (:func:`align_uwb`) that minimises the median |range - estimated tag distance|.
  Written timestamps are t_common - t0, t0 the first pose sample of any drone;
  ``timeshift.yaml`` holds t0 (a ULog-log-start clock, not UTC).
* **Nodes to tags.** Each LinkTrack node id maps to a drone (``tag_map`` {node: drone}, zero
  lever arm, or ``tags_file``: drone -> {node id: "[x, y, z]"}, MILUV's tags.yaml format keyed
  by node ids). The tag id written is ``TAG_ID_BASE + node id`` (MILUV's ids 0-5 are anchors).
  A node id in the capture that is not mapped (and not in ``ignore_nodes``) is an error, and
  so are a mapped drone without a ULog and a ULog drone without a node.
* **Ranges.** Every (reporting module, node) distance of a valid frame is one event, from_id =
  the reporting module's tag. Dropped (counted): distances <= 0 or not finite, two tags on one
  drone, events outside the span in which every drone has a pose, repeated (time, from, to).
  ``range`` = ``range_raw`` = the LinkTrack distance (it reports one calibrated value),
  ``gt_range`` from the poses and lever arms, ``bias`` = range - gt_range, ``std`` = 0 (the
  LinkTrack reports none; the study does not read it).

Errors: a missing input raises FileNotFoundError; a bad option, mapping or input raises
ValueError naming it (``circumnav`` turns both into one line and exit status 2).
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path

import numpy as np

from circumnav_jax.datasets import miluv
from circumnav_jax.datasets import ulog as U

__all__ = ["TAG_ID_BASE", "parse_ulog_args", "parse_tag_map", "read_tags_file", "read_capture", "ulog_pose",
           "align_uwb", "import_flight"]

TAG_ID_BASE = 100
"""Tag id written for LinkTrack node n: TAG_ID_BASE + n (MILUV reserves 0-5 for anchors)."""
_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.]*$")
_COARSE_MAX = 5000  # candidate offsets of the coarse alignment pass
_COARSE_EVENTS = 2000  # events the coarse pass uses (evenly spaced)


# ---- options -------------------------------------------------------------------------------

def _check_name(name: str, what: str) -> str:
    if not _NAME.match(name):
        raise ValueError(f"{what} {name!r}: a drone name is letters, digits, '_' and '.' (no '-': the study "
                         "names pairs A-B)")
    return name


def parse_ulog_args(values) -> dict:
    """``[NAME=]PATH`` strings -> {drone: path}; the name defaults to the file's stem."""
    out = {}
    for v in values or ():
        name, sep, path = v.partition("=")
        if not sep or os.path.exists(v) or "/" in name or os.sep in name:
            name, path = Path(v).stem, v
        _check_name(name, f"--ulog {v}: drone")
        if name in out:
            raise ValueError(f"--ulog {v}: drone {name!r} given twice (name them: --ulog NAME=PATH)")
        out[name] = path
    if len(out) < 2:
        raise ValueError(f"need a ULog per drone, at least two (--ulog A.ulg --ulog B.ulg), got {len(out)}")
    return out


def _node_id(text, what: str) -> int:
    try:
        n = int(str(text).strip())
    except ValueError:
        raise ValueError(f"{what}: node id {text!r} is not an integer") from None
    if not 0 <= n <= 255:
        raise ValueError(f"{what}: node id {n} is not a LinkTrack id (0-255)")
    return n


def parse_tag_map(values) -> dict:
    """``NODE=DRONE`` strings -> {node id: drone}."""
    out = {}
    for v in values or ():
        node, sep, drone = v.partition("=")
        if not sep or not drone:
            raise ValueError(f"--tag-map {v!r}: expected NODE=DRONE (a LinkTrack node id and a drone name)")
        n = _node_id(node, f"--tag-map {v}")
        if n in out and out[n] != drone:
            raise ValueError(f"--tag-map: node {n} mapped to both {out[n]!r} and {drone!r}")
        out[n] = _check_name(drone, f"--tag-map {v}: drone")
    return out


def read_tags_file(path) -> dict:
    """A tags file (drone -> {node id: "[x, y, z]" or [x, y, z]}, lever arm in the body FLU
    frame, m) -> {node id: (drone, arm (3,))}."""
    import yaml

    path = os.fspath(path)
    with open(path) as f:  # FileNotFoundError names the file
        try:
            doc = yaml.safe_load(f)
        except yaml.YAMLError as e:
            raise ValueError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from None
    if not isinstance(doc, dict) or not doc:
        raise ValueError(f"{path}: expected a mapping drone -> {{node id: \"[x, y, z]\"}}")
    out = {}
    for drone, entries in doc.items():
        drone = _check_name(str(drone), f"{path}: drone")
        if not isinstance(entries, dict) or not entries:
            raise ValueError(f"{path}: drone {drone!r}: expected a mapping node id -> \"[x, y, z]\"")
        for node, arm in entries.items():
            n = _node_id(node, f"{path}: drone {drone!r}")
            vec = yaml.safe_load(arm) if isinstance(arm, str) else arm
            if not (isinstance(vec, list) and len(vec) == 3 and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in vec)):
                raise ValueError(f"{path}: drone {drone!r}, node {n}: lever arm {arm!r} is not a list of 3 numbers")
            if n in out:
                raise ValueError(f"{path}: node {n} appears twice ({out[n][0]} and {drone})")
            out[n] = (drone, np.asarray(vec, np.float64))
    return out


# ---- inputs --------------------------------------------------------------------------------

def read_capture(path, clock: str = "system") -> tuple[dict, dict]:
    """A LinkTrack byte capture -> (events {t (s, the capture's clock), from_node, to_node,
    distance (m)}, the parser's counts). Every node record of every valid NodeFrame2/3 is one
    event; damaged bytes are skipped by the resynchronising parser (counted)."""
    if clock not in ("system", "local"):
        raise ValueError(f"--uwb-clock must be 'system' or 'local', not {clock!r}")
    from circumnav_onboard.uwb_serial import LinkTrackParser, iter_frames

    parser = LinkTrackParser()
    t, a, b, d, kinds = [], [], [], [], {}
    with open(path, "rb") as f:
        for fr in iter_frames(f, parser):
            ts = (fr.system_time_ms if clock == "system" else fr.local_time_ms) / 1000.0
            kinds[fr.kind] = kinds.get(fr.kind, 0) + 1
            for node in fr.nodes:
                t.append(ts), a.append(fr.id), b.append(node.id), d.append(node.distance_m)
    st = parser.stats
    stats = {"bytes": st.bytes_fed, "bytes_skipped": st.bytes_skipped, "frames": dict(st.frames_ok),
             "rejected_candidates": st.rejected_total}
    if not t:
        raise ValueError(f"{path}: no LinkTrack NodeFrame2/NodeFrame3 ranges in the capture "
                         f"({st.bytes_fed} bytes, {st.rejected_total} damaged frame candidates)")
    ev = {"t": np.asarray(t, np.float64), "from_node": np.asarray(a, np.int64), "to_node": np.asarray(b, np.int64),
          "distance": np.asarray(d, np.float64)}
    return ev, stats


def ulog_pose(path, offset_s: float = 0.0, origin=(0.0, 0.0, 0.0)) -> tuple[miluv.Mocap, dict]:
    """One drone's pose from its ULog on the common clock (t_log + offset_s): ENU position
    (+ origin) at the local-position samples, the FLU -> ENU attitude interpolated onto them,
    quaternion [x y z w]; and the counts of what was left out."""
    tr = U.load_ulog(path)
    t = tr.t + float(offset_s)
    ok = np.all(np.isfinite(tr.pos_enu), axis=1)
    invalid = int(np.sum(~ok))
    for flag in (tr.xy_valid, tr.z_valid):
        if flag is not None:
            invalid += int(np.sum(ok & ~flag))
            ok &= flag
    q = tr.q_enu[:, [1, 2, 3, 0]]
    qn = np.linalg.norm(q, axis=1)
    good = np.isfinite(qn) & (qn > 0.5)
    if good.sum() < 2:
        raise ValueError(f"{path}: fewer than 2 usable vehicle_attitude samples")
    att = miluv.Mocap(t=tr.t_att[good] + float(offset_s), position=np.zeros((int(good.sum()), 3)),
                      quaternion=q[good] / qn[good, None])
    inside = ok & (t >= att.t[0]) & (t <= att.t[-1])
    if inside.sum() < 2:
        raise ValueError(f"{path}: fewer than 2 valid vehicle_local_position samples inside the attitude samples")
    _, quat = miluv.interpolate_pose(att, t[inside])
    pose = miluv.Mocap(t=t[inside], position=tr.pos_enu[inside] + np.asarray(origin, np.float64), quaternion=quat)
    return pose, {"samples": int(len(t)), "kept": int(inside.sum()), "invalid": invalid,
                  "outside_attitude": int(np.sum(ok & ~inside)), "ulog_dropped": dict(tr.dropped)}


def _tag_distance(poses: dict, tags: dict, t, from_tag, to_tag) -> np.ndarray:
    """|tag_a(t) - tag_b(t)| for events at times t (inside every pose span)."""
    pos = {}
    for which, ids in (("a", from_tag), ("b", to_tag)):
        out = np.empty((len(t), 3))
        for tid in np.unique(ids):
            drone, arm = tags[int(tid)]
            m = ids == tid
            r, q = miluv.interpolate_pose(poses[drone], t[m])
            out[m] = r + miluv.quaternion_to_rotation(q) @ arm
        pos[which] = out
    return np.linalg.norm(pos["a"] - pos["b"], axis=-1)


def _span(poses: dict) -> tuple[float, float]:
    return max(p.t[0] for p in poses.values()), min(p.t[-1] for p in poses.values())


def align_uwb(poses: dict, tags: dict, t_uwb, from_tag, to_tag, distance) -> dict:
    """The offset (s, t_common = t_uwb + offset) that minimises the median |distance -
    estimated tag distance| over the ranges inside the poses' common span. Candidates: every
    offset that overlaps the capture with that span, on a grid of max(0.1 s, span / 5000) over
    up to 2000 evenly spaced ranges, then +- one step at 5 ms over all ranges; offsets that
    keep fewer than half the ranges the best-covered offset keeps are not considered."""
    lo, hi = _span(poses)
    t_uwb = np.asarray(t_uwb, np.float64)

    def costs(offsets, idx):
        res = []
        for off in offsets:
            tt = t_uwb[idx] + off
            m = (tt >= lo) & (tt <= hi)
            if m.sum() < 3:
                res.append((math.inf, 0))
                continue
            e = distance[idx][m] - _tag_distance(poses, tags, tt[m], from_tag[idx][m], to_tag[idx][m])
            res.append((float(np.median(np.abs(e))), int(m.sum())))
        return res

    def best(offsets, idx):
        c = costs(offsets, idx)
        most = max(n for _, n in c)
        cand = [(cost, off, n) for (cost, n), off in zip(c, offsets) if n >= 0.5 * most and n > 0]
        if not cand:
            raise ValueError("no LinkTrack range overlaps the ULog poses at any offset: check the inputs")
        return min(cand)

    a, b = lo - t_uwb.max(), hi - t_uwb.min()
    step = max(0.1, (b - a) / _COARSE_MAX)
    coarse = np.arange(a, b + step, step)
    idx = np.unique(np.linspace(0, len(t_uwb) - 1, min(len(t_uwb), _COARSE_EVENTS)).round().astype(np.int64))
    _, off0, _ = best(coarse, idx)
    fine = off0 + np.arange(-step, step + 0.0025, 0.005)
    cost, off, n = best(fine, np.arange(len(t_uwb)))
    return {"offset_s": float(off), "median_abs_residual_m": cost, "ranges_in_span": n,
            "searched_s": [float(a), float(b)], "coarse_step_s": float(step)}


# ---- the import ----------------------------------------------------------------------------

def _mapping(tag_map: dict | None, tags_file) -> dict:
    """{node: (drone, arm)} from --tags and --tag-map (combined; a conflict is an error)."""
    nodes = read_tags_file(tags_file) if tags_file else {}
    for n, drone in (tag_map or {}).items():
        if n in nodes and nodes[n][0] != drone:
            raise ValueError(f"node {n}: --tag-map says {drone!r}, {tags_file} says {nodes[n][0]!r}")
        nodes.setdefault(n, (drone, np.zeros(3)))
    if not nodes:
        raise ValueError("map the LinkTrack node ids to drones: --tag-map NODE=DRONE (repeatable) or --tags FILE")
    return nodes


def _check_out(out: Path, experiment: str, tags_text: str) -> None:
    exp_dir = out / experiment
    if exp_dir.exists() and (not exp_dir.is_dir() or any(exp_dir.iterdir())):
        raise ValueError(f"{exp_dir} exists: remove it or choose another --experiment")
    if (out / "tags.yaml").exists() and (out / "tags.yaml").read_text() != tags_text:
        raise ValueError(f"{out / 'tags.yaml'} exists with other tags: choose another --out (tags.yaml is shared by "
                         "the experiments of one folder)")


def import_flight(ulogs: dict, uwb, out, experiment: str = "flight", *, tag_map: dict | None = None,
                  tags_file=None, ignore_nodes=(), uwb_offset: float | str = 0.0, clock: str = "system",
                  ulog_offsets: dict | None = None, origins: dict | None = None) -> dict:
    """Convert one ULog per drone ({drone: path}) and one LinkTrack capture into the MILUV
    layout under ``out`` / ``experiment`` (module docstring); returns the summary (also
    written to import.json). The written folder is read back with
    :func:`~circumnav_jax.datasets.miluv.load_experiment` before returning."""
    from circumnav_jax.datasets import flight_import_write as W

    _check_name(experiment, "--experiment")
    ulogs = {_check_name(d, "drone"): os.fspath(p) for d, p in ulogs.items()}
    for what, m in (("--ulog-offset", ulog_offsets), ("--origin", origins)):
        for d in (m or {}):
            if d not in ulogs:
                raise ValueError(f"{what} {d}: no --ulog for drone {d!r} (drones: {', '.join(ulogs)})")
    nodes = _mapping(tag_map, tags_file)
    ignore = {int(n) for n in ignore_nodes}
    no_ulog = sorted({d for d, _ in nodes.values()} - set(ulogs))
    if no_ulog:
        have = ", ".join(f"{n}={d}" for n, (d, _) in sorted(nodes.items()) if d in no_ulog)
        raise ValueError(f"drone(s) {', '.join(no_ulog)} ({have}) have no ULog: add --ulog NAME=PATH")
    no_tag = [d for d in ulogs if d not in {dd for dd, _ in nodes.values()}]
    if no_tag:
        raise ValueError(f"drone(s) {', '.join(no_tag)} have no LinkTrack node: add --tag-map NODE={no_tag[0]}")
    for p in list(ulogs.values()) + [os.fspath(uwb)]:
        if not os.path.isfile(p):
            raise FileNotFoundError(f"{p}: no such file")
    U._import_pyulog()  # the extra [ulog]: missing, it fails here, before anything is read
    tags = {TAG_ID_BASE + n: (d, arm) for n, (d, arm) in nodes.items()}
    out = Path(out)
    tags_text = W.tags_yaml(tags, list(ulogs))
    _check_out(out, experiment, tags_text)

    ev, cap_stats = read_capture(uwb, clock)
    unmapped = sorted(set(np.unique(np.concatenate([ev["from_node"], ev["to_node"]])).tolist()) - set(nodes) - ignore)
    if unmapped:
        n0 = unmapped[0]
        count = int(np.sum((ev["from_node"] == n0) | (ev["to_node"] == n0)))
        raise ValueError(f"{uwb}: LinkTrack node id(s) {', '.join(map(str, unmapped))} in the capture are not mapped "
                         f"to a drone (node {n0}: {count} ranges): add --tag-map {n0}=DRONE or --ignore-node {n0}")
    drop = {}
    keep = ~(np.isin(ev["from_node"], list(ignore)) | np.isin(ev["to_node"], list(ignore)))
    drop["ignored_node"] = int(np.sum(~keep))
    good_d = np.isfinite(ev["distance"]) & (ev["distance"] > 0)
    drop["nonpositive_distance"] = int(np.sum(keep & ~good_d))
    keep &= good_d
    same = np.array([nodes[int(a)][0] == nodes[int(b)][0] if k else False
                     for a, b, k in zip(ev["from_node"], ev["to_node"], keep)], bool)
    drop["same_drone"] = int(same.sum())
    keep &= ~same
    ev = {k: v[keep] for k, v in ev.items()}
    ev["from_tag"], ev["to_tag"] = ev["from_node"] + TAG_ID_BASE, ev["to_node"] + TAG_ID_BASE
    if not len(ev["t"]):
        raise ValueError(f"{uwb}: no drone-to-drone range left ({drop})")

    poses, pose_stats = {}, {}
    for d, p in ulogs.items():
        poses[d], pose_stats[d] = ulog_pose(p, (ulog_offsets or {}).get(d, 0.0), (origins or {}).get(d, (0, 0, 0)))
    lo, hi = _span(poses)
    if not lo < hi:
        raise ValueError("the ULogs do not overlap in time (" + ", ".join(
            f"{d} {p.t[0]:.1f}..{p.t[-1]:.1f} s" for d, p in poses.items()) + "): check --ulog-offset")
    alignment = None
    if uwb_offset == "auto":
        alignment = align_uwb(poses, tags, ev["t"], ev["from_tag"], ev["to_tag"], ev["distance"])
        offset = alignment["offset_s"]
    else:
        offset = float(uwb_offset)
        if not math.isfinite(offset):
            raise ValueError(f"--uwb-offset must be a finite number of seconds or 'auto', not {uwb_offset!r}")
    t = ev["t"] + offset
    inside = (t >= lo) & (t <= hi)
    drop["outside_poses"] = int(np.sum(~inside))
    if not inside.any():
        raise ValueError(f"{uwb}: no range falls where every drone has a pose: ranges {t.min():.2f}..{t.max():.2f} s, "
                         f"poses {lo:.2f}..{hi:.2f} s (log clock, --uwb-offset {offset:g}): set --uwb-offset "
                         "SECONDS or auto")
    ev = {k: v[inside] for k, v in ev.items()}
    t = t[inside]
    key = np.stack([t, ev["from_tag"], ev["to_tag"]], axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    first = np.sort(first)
    drop["duplicate"] = int(len(t) - len(first))
    ev, t = {k: v[first] for k, v in ev.items()}, t[first]
    gt = _tag_distance(poses, tags, t, ev["from_tag"], ev["to_tag"])

    t0 = min(p.t[0] for p in poses.values())
    resid = ev["distance"] - gt
    summary = {
        "data_dir": str(out.resolve()), "experiment": experiment, "drones": list(ulogs),
        "ulogs": {d: os.path.abspath(p) for d, p in ulogs.items()}, "uwb": os.path.abspath(os.fspath(uwb)),
        "tags": {str(tid): {"drone": d, "node": tid - TAG_ID_BASE, "lever_arm_m": [float(x) for x in arm]}
                 for tid, (d, arm) in sorted(tags.items())},
        "clock": {"uwb_clock": clock, "uwb_offset_s": offset, "uwb_offset_source": "auto" if alignment else "given",
                  "alignment": alignment, "ulog_offsets_s": {d: float((ulog_offsets or {}).get(d, 0.0)) for d in ulogs},
                  "origins_enu_m": {d: [float(x) for x in (origins or {}).get(d, (0, 0, 0))] for d in ulogs},
                  "t0_s": float(t0), "pose_span_s": [float(lo - t0), float(hi - t0)]},
        "capture": cap_stats, "poses": pose_stats,
        "ranges": {"read": int(sum(drop.values()) + len(t)), "kept": int(len(t)), "dropped": drop,
                   "median_abs_range_minus_estimate_m": float(np.median(np.abs(resid))),
                   "mean_range_minus_estimate_m": float(np.mean(resid))},
    }
    W.write_layout(out, experiment, tags_text, poses, t0, t, ev, gt, summary)
    exp = miluv.load_experiment(out.resolve(), experiment)  # the study's own reader: it must accept what we wrote
    summary["pairs"] = {miluv.pair_name(*k): int(len(v.t)) for k, v in sorted(exp.pairs.items())}
    (out / experiment / "import.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary
