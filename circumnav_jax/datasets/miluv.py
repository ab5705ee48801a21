"""Loader for the real MILUV sample (UWB two-way ranges between quadrotors, motion capture).

The files are read as they are shipped (``circumnav_jax/data/miluv``, a copy of ``../shared/data/miluv``; see its PROVENANCE.md):

* ``<experiment>/<drone>/uwb_range.csv``: one ranging event a row. Used columns:
  ``timestamp`` (s), ``range`` (calibrated, m), ``range_raw`` (m), ``from_id``, ``to_id``
  (tag ids; 10/11 on ifo001, 20/21 on ifo002, 30/31 on ifo003, 0-5 fixed anchors),
  ``gt_range`` (m, from motion capture and the lever arms), ``bias``, ``std``. A
  drone-to-drone event is logged in the files of both drones; the copies are merged.
* ``<experiment>/<drone>/mocap.csv``: ``timestamp``, ``pose.position.{x,y,z}``,
  ``pose.orientation.{x,y,z,w}``: the body pose in the motion-capture (world) frame at
  about 100 Hz, quaternion in [x y z w] order, rotating body vectors into the world frame.
* ``<experiment>/timeshift.yaml``: ``timeshift_s``, ``timeshift_ns``. Every timestamp of
  the experiment (UWB and mocap alike) is seconds on one clock, counted from this instant:
  the MILUV devkit subtracts the earliest ROS stamp of the recording
  (``preprocess/cleanup_csv.py: shift_timestamps``), so absolute time = timeshift + t.
* ``tags.yaml`` (next to the experiment folders): per drone, tag id -> lever arm
  "[x, y, z]" (m) in the body frame.

Tag position in the world frame: r + C(q) @ arm, with C(q) the rotation matrix of the
[x y z w] quaternion (:func:`quaternion_to_rotation`); with poses interpolated from
mocap.csv at the event time this reproduces ``gt_range`` to about 1e-7 m.

Everything here is plain NumPy / csv / PyYAML (no JAX): it is I/O, not math. Every
problem with a file raises :class:`MiluvDataError` (a ValueError) naming the file and
what is wrong with it.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np

__all__ = [
    "DEFAULT_DATA_DIR", "DEFAULT_EXPERIMENT", "DATA_DIR_ENV", "ANCHOR_IDS", "MOCAP_COLUMNS", "UWB_COLUMNS",
    "MiluvDataError", "Mocap", "PairRanges", "Experiment",
    "repository_root", "resolve_data_dir", "pair_name",
    "read_tags", "read_timeshift", "read_mocap", "read_uwb_ranges", "load_experiment",
    "quaternion_to_rotation", "interpolate_pose", "tag_positions",
]

DEFAULT_DATA_DIR = str(Path(__file__).resolve().parent.parent / "data" / "miluv")
"""The data folder: the copy of the sample shipped inside the package (circumnav_jax/data/miluv,
identical to ../shared/data/miluv, PROVENANCE.md beside it), so an installed package finds it
(override: argument or $CIRCUMNAV_MILUV_DIR)."""
DEFAULT_EXPERIMENT = "cirObstacles_3_random_0"
DATA_DIR_ENV = "CIRCUMNAV_MILUV_DIR"
ANCHOR_IDS = frozenset(range(6))
"""Fixed UWB anchors (PROVENANCE.md: ids 0-5); their ranges are not drone-to-drone and are skipped."""
MOCAP_COLUMNS = ("timestamp", "pose.position.x", "pose.position.y", "pose.position.z",
                 "pose.orientation.x", "pose.orientation.y", "pose.orientation.z", "pose.orientation.w")
UWB_COLUMNS = ("timestamp", "range", "range_raw", "from_id", "to_id", "gt_range", "bias", "std")
_QUAT_NORM_TOL = 1e-3


class MiluvDataError(ValueError):
    """A missing or malformed MILUV file; the message names the file and the problem."""


class Mocap(NamedTuple):
    """Motion capture of one drone: t (N,) s, position (N, 3) m, quaternion (N, 4) [x y z w]."""

    t: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray


class PairRanges(NamedTuple):
    """Drone-to-drone range events of the pair (drone_i, drone_j), sorted by time.

    t: timestamp (K,) s; range: calibrated measured range (K,) m; range_raw (K,);
    gt_range: motion-capture range between the two tags (K,); bias, std: the dataset's
    columns (K,); from_id, to_id: initiator and responder tag ids (K,); tag_i, tag_j: the
    tag on drone_i and on drone_j (K,).
    """

    drone_i: str
    drone_j: str
    t: np.ndarray
    range: np.ndarray
    range_raw: np.ndarray
    gt_range: np.ndarray
    bias: np.ndarray
    std: np.ndarray
    from_id: np.ndarray
    to_id: np.ndarray
    tag_i: np.ndarray
    tag_j: np.ndarray


class Experiment(NamedTuple):
    """One MILUV experiment.

    name, data_dir: experiment folder name and the data folder it was read from.
    drones: drone names in order (from tags.yaml).
    tags: tag id -> (drone, lever arm (3,) in the body frame).
    mocap: drone -> Mocap.
    pairs: (drone_i, drone_j) with i < j -> PairRanges.
    time_offset_s: absolute time of t = 0 (timeshift.yaml), s.
    anchor_rows: drone -> number of drone-to-anchor rows skipped in its uwb_range.csv.
    """

    name: str
    data_dir: str
    drones: tuple
    tags: dict
    mocap: dict
    pairs: dict
    time_offset_s: float
    anchor_rows: dict


def repository_root() -> Path:
    """The repository root: the folder holding the ``circumnav_jax`` package."""
    return Path(__file__).resolve().parent.parent.parent


def resolve_data_dir(data_dir: str | os.PathLike | None = None) -> Path:
    """The data folder: ``data_dir`` if given, else $CIRCUMNAV_MILUV_DIR, else DEFAULT_DATA_DIR.

    A relative path is taken relative to the working directory, as on any command line (the
    default is absolute: the package's own copy).
    """
    if data_dir is None:
        data_dir = os.environ.get(DATA_DIR_ENV) or DEFAULT_DATA_DIR
    return Path(data_dir).expanduser().resolve()


def pair_name(drone_i: str, drone_j: str) -> str:
    """"ifo001-ifo002": the key of a pair in results and reports."""
    return f"{drone_i}-{drone_j}"


# ---- small parsers -----------------------------------------------------------------------

def _require_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise MiluvDataError(f"{path}: {what} not found" + ("" if path.parent.is_dir() else
                                                              f" (folder {path.parent} does not exist)"))


def _yaml(path: Path, what: str):
    import yaml

    _require_file(path, what)
    try:
        with open(path) as f:
            return yaml.safe_load(f)
    except yaml.YAMLError as e:
        raise MiluvDataError(f"{path}: not valid YAML ({e})") from None


def _number(path: Path, row: int, col: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise MiluvDataError(f"{path}: row {row}, column {col!r}: {value!r} is not a number") from None
    if not math.isfinite(v):
        raise MiluvDataError(f"{path}: row {row}, column {col!r}: {value!r} is not finite")
    return v


def _integer(path: Path, row: int, col: str, value) -> int:
    v = _number(path, row, col, value)
    if v != int(v):
        raise MiluvDataError(f"{path}: row {row}, column {col!r}: {value!r} is not an integer id")
    return int(v)


def _csv_rows(path: Path, required: tuple, what: str):
    """Header-checked rows of a CSV file as (data row number, dict) pairs (row 1 = first data row)."""
    _require_file(path, what)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        header = reader.fieldnames
        if not header:
            raise MiluvDataError(f"{path}: empty file (no header line)")
        missing = [c for c in required if c not in header]
        if missing:
            raise MiluvDataError(f"{path}: missing column(s) {', '.join(missing)} "
                                 f"(found: {', '.join(header[:12])}{', ...' if len(header) > 12 else ''})")
        rows = list(enumerate(reader, start=1))
    if not rows:
        raise MiluvDataError(f"{path}: no data rows")
    for n, r in rows:
        if None in r or any(r[c] is None for c in required):
            raise MiluvDataError(f"{path}: row {n}: wrong number of fields")
    return rows


# ---- the files -------------------------------------------------------------------------------

def read_tags(path: str | os.PathLike) -> dict:
    """tags.yaml -> {tag id: (drone, lever arm (3,) in the body frame)}."""
    path = Path(path)
    doc = _yaml(path, "UWB tag lever-arm file")
    if not isinstance(doc, dict) or not doc:
        raise MiluvDataError(f"{path}: expected a mapping drone -> {{tag id: \"[x, y, z]\"}}")
    import yaml

    tags = {}
    for drone, entries in doc.items():
        if not isinstance(entries, dict) or not entries:
            raise MiluvDataError(f"{path}: drone {drone!r}: expected a mapping tag id -> \"[x, y, z]\"")
        for tag, arm in entries.items():
            try:
                tid = int(str(tag))
            except ValueError:
                raise MiluvDataError(f"{path}: drone {drone!r}: tag id {tag!r} is not an integer") from None
            vec = yaml.safe_load(arm) if isinstance(arm, str) else arm
            ok = isinstance(vec, list) and len(vec) == 3 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vec)
            if not ok:
                raise MiluvDataError(f"{path}: drone {drone!r}, tag {tid}: lever arm {arm!r} "
                                     "is not a list of 3 numbers")
            if tid in tags:
                raise MiluvDataError(f"{path}: tag id {tid} appears twice ({tags[tid][0]} and {drone})")
            if tid in ANCHOR_IDS:
                raise MiluvDataError(f"{path}: tag id {tid} collides with an anchor id (0-5)")
            tags[tid] = (str(drone), np.asarray(vec, np.float64))
    return tags


def read_timeshift(path: str | os.PathLike) -> float:
    """timeshift.yaml -> absolute time of t = 0 in seconds (timeshift_s + 1e-9 timeshift_ns)."""
    path = Path(path)
    doc = _yaml(path, "time-shift file")
    if not isinstance(doc, dict):
        raise MiluvDataError(f"{path}: expected a mapping with timeshift_s and timeshift_ns")
    out = []
    for k in ("timeshift_s", "timeshift_ns"):
        v = doc.get(k)
        if isinstance(v, bool) or not isinstance(v, int):
            raise MiluvDataError(f"{path}: {k} must be an integer, got {v!r}")
        out.append(v)
    return out[0] + 1e-9 * out[1]


def read_mocap(path: str | os.PathLike) -> Mocap:
    """mocap.csv -> Mocap (timestamps strictly increasing, unit quaternions checked)."""
    path = Path(path)
    rows = _csv_rows(path, MOCAP_COLUMNS, "motion-capture file")
    a = np.array([[_number(path, n, c, r[c]) for c in MOCAP_COLUMNS] for n, r in rows], np.float64)
    bad = np.nonzero(np.diff(a[:, 0]) <= 0)[0]
    if bad.size:
        raise MiluvDataError(f"{path}: timestamps not strictly increasing at row {bad[0] + 2}")
    norm = np.linalg.norm(a[:, 4:8], axis=1)
    bad = np.nonzero(np.abs(norm - 1.0) > _QUAT_NORM_TOL)[0]
    if bad.size:
        raise MiluvDataError(f"{path}: row {bad[0] + 1}: orientation quaternion has norm {norm[bad[0]]:.6f}, not 1")
    return Mocap(t=a[:, 0], position=a[:, 1:4], quaternion=a[:, 4:8] / norm[:, None])


def read_uwb_ranges(path: str | os.PathLike, tags: dict) -> tuple[list, int]:
    """uwb_range.csv -> (drone-to-drone events as dicts, number of anchor rows skipped).

    Each event: t, range, range_raw, gt_range, bias, std, from_id, to_id (floats / ints).
    An id that is neither in ``tags`` nor an anchor raises MiluvDataError.
    """
    path = Path(path)
    rows = _csv_rows(path, UWB_COLUMNS, "UWB range file")
    known = ", ".join(str(t) for t in sorted(tags))
    events, anchors = [], 0
    for n, r in rows:
        ids = {}
        for c in ("from_id", "to_id"):
            i = _integer(path, n, c, r[c])
            if i not in tags and i not in ANCHOR_IDS:
                raise MiluvDataError(f"{path}: row {n}, column {c!r}: unknown UWB id {i} "
                                     f"(tags.yaml knows {known}; anchors are 0-5)")
            ids[c] = i
        vals = {c: _number(path, n, c, r[c]) for c in ("timestamp", "range", "range_raw", "gt_range", "bias", "std")}
        if ids["from_id"] in ANCHOR_IDS or ids["to_id"] in ANCHOR_IDS:
            anchors += 1
            continue
        if tags[ids["from_id"]][0] == tags[ids["to_id"]][0]:
            raise MiluvDataError(f"{path}: row {n}: tags {ids['from_id']} and {ids['to_id']} are on the same drone")
        events.append(dict(t=vals["timestamp"], range=vals["range"], range_raw=vals["range_raw"],
                           gt_range=vals["gt_range"], bias=vals["bias"], std=vals["std"], **ids))
    return events, anchors


def load_experiment(data_dir: str | os.PathLike | None = None, experiment: str = DEFAULT_EXPERIMENT) -> Experiment:
    """Read tags.yaml, timeshift.yaml and every drone's mocap.csv and uwb_range.csv.

    Args:
      data_dir: the MILUV folder (default: $CIRCUMNAV_MILUV_DIR or the packaged copy,
        a relative path is the working directory's).
      experiment: the experiment sub-folder.
    Returns:
      Experiment with the drone-to-drone events merged over both drones' files (an event is
      logged by both; copies that disagree raise MiluvDataError) and split per pair.
    """
    root = resolve_data_dir(data_dir)
    if not root.is_dir():
        raise MiluvDataError(f"{root}: MILUV data folder not found (set ${DATA_DIR_ENV} or pass data_dir)")
    tags = read_tags(root / "tags.yaml")
    exp_dir = root / experiment
    offset = read_timeshift(exp_dir / "timeshift.yaml")
    drones = tuple(dict.fromkeys(d for d, _ in tags.values()))
    mocap, anchors, merged, source = {}, {}, {}, {}
    for d in drones:
        mocap[d] = read_mocap(exp_dir / d / "mocap.csv")
        path = exp_dir / d / "uwb_range.csv"
        events, anchors[d] = read_uwb_ranges(path, tags)
        for e in events:
            key = (e["t"], e["from_id"], e["to_id"])
            if key in merged:
                o = merged[key]
                if abs(o["range"] - e["range"]) > 1e-9 or abs(o["gt_range"] - e["gt_range"]) > 1e-6:
                    raise MiluvDataError(f"{path}: event at t = {e['t']} ({e['from_id']} -> {e['to_id']}) disagrees "
                                         f"with the copy in {source[key]}: range {e['range']} vs {o['range']}")
            else:
                merged[key], source[key] = e, path
    pairs = {}
    for a in range(len(drones)):
        for b in range(a + 1, len(drones)):
            di, dj = drones[a], drones[b]
            ev = sorted((e for e in merged.values()
                         if {tags[e["from_id"]][0], tags[e["to_id"]][0]} == {di, dj}), key=lambda e: e["t"])
            if not ev:
                continue
            col = lambda k, dt=np.float64: np.array([e[k] for e in ev], dt)  # noqa: E731
            fid, tid = col("from_id", np.int64), col("to_id", np.int64)
            on_i = np.array([tags[f][0] == di for f in fid])
            pairs[(di, dj)] = PairRanges(
                drone_i=di, drone_j=dj, t=col("t"), range=col("range"), range_raw=col("range_raw"),
                gt_range=col("gt_range"), bias=col("bias"), std=col("std"), from_id=fid, to_id=tid,
                tag_i=np.where(on_i, fid, tid), tag_j=np.where(on_i, tid, fid))
    if not pairs:
        raise MiluvDataError(f"{exp_dir}: no drone-to-drone ranges in any uwb_range.csv")
    return Experiment(name=experiment, data_dir=str(root), drones=drones, tags=tags, mocap=mocap, pairs=pairs,
                      time_offset_s=offset, anchor_rows=anchors)


# ---- geometry (NumPy) -------------------------------------------------------------------------

def quaternion_to_rotation(q) -> np.ndarray:
    """Rotation matrix C (..., 3, 3) of unit quaternions (..., 4) in [x y z w] order.

    C maps body-frame vectors to the world frame (tag = r + C @ arm).
    """
    q = np.asarray(q, np.float64)
    x, y, z, w = (q[..., i] for i in range(4))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def interpolate_pose(mocap: Mocap, t) -> tuple[np.ndarray, np.ndarray]:
    """Pose at times t (...): position linearly, quaternion by normalised linear
    interpolation (hemisphere-aligned; at 100 Hz indistinguishable from slerp).

    Raises MiluvDataError for a time outside the motion-capture record.
    """
    t = np.asarray(t, np.float64)
    if t.size and (t.min() < mocap.t[0] or t.max() > mocap.t[-1]):
        raise MiluvDataError(f"time {t.min():.3f}..{t.max():.3f} s outside the motion capture "
                             f"({mocap.t[0]:.3f}..{mocap.t[-1]:.3f} s)")
    i = np.clip(np.searchsorted(mocap.t, t, side="right") - 1, 0, len(mocap.t) - 2)
    s = ((t - mocap.t[i]) / (mocap.t[i + 1] - mocap.t[i]))[..., None]
    pos = (1 - s) * mocap.position[i] + s * mocap.position[i + 1]
    q0, q1 = mocap.quaternion[i], mocap.quaternion[i + 1]
    q1 = np.where(np.sum(q0 * q1, -1, keepdims=True) < 0, -q1, q1)
    q = (1 - s) * q0 + s * q1
    return pos, q / np.linalg.norm(q, axis=-1, keepdims=True)


def tag_positions(exp: Experiment, tag_ids, t) -> np.ndarray:
    """World positions (..., 3) of tags ``tag_ids`` (...) at times t (...): r + C(q) @ arm."""
    tag_ids = np.asarray(tag_ids)
    t = np.broadcast_to(np.asarray(t, np.float64), tag_ids.shape)
    out = np.empty(tag_ids.shape + (3,))
    for tid in np.unique(tag_ids):
        if int(tid) not in exp.tags:
            raise MiluvDataError(f"unknown UWB tag id {int(tid)} (tags.yaml knows {sorted(exp.tags)})")
        drone, arm = exp.tags[int(tid)]
        m = tag_ids == tid
        r, q = interpolate_pose(exp.mocap[drone], t[m])
        out[m] = r + quaternion_to_rotation(q) @ arm
    return out
