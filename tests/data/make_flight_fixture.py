"""A small synthetic flight for ``circumnav import-flight``: one PX4 ULog per drone and one
LinkTrack capture whose ranges are the known tag distances plus noise. Written into a
temporary folder by the tests (nothing is stored in tests/data).

The truth (ENU, common clock tau = drone A's log time, s):

* A: a circle of radius 2 m about (0, 0), one turn in 20 s, 1.5 m up;
* B: a circle of radius 1.5 m about (3, 1), clockwise, one turn in 13 s, 1.2 m up;
* C: a drift along x with a sway in y (period 17 s), 1.0 m up;
* yaw_enu = 0.3 tau + phase, roll = pitch = 0 (so the FLU -> ENU rotation is Rz(yaw), an
  oracle independent of the importer's quaternion conversion).

ULogs (:mod:`make_ulog_fixture`'s writer): ``vehicle_local_position`` at 25 Hz from 0.2 s after
the log start, ``vehicle_attitude`` at 50 Hz from 0.21 s; the logs start at tau = LOG_START[d]
(B 0.7 s after A, C 0.3 s before), so ``--ulog-offset B=0.7 --ulog-offset C=-0.3`` aligns
them. LinkTrack: module 0 (on A) sends a NodeFrame3 every 0.1 s from tau = 0.5 s with its ranges
to nodes 1 (B) and 2 (C); module 1 (on B) a NodeFrame2 50 ms later with ranges to 0 and 2;
``system_time_ms`` = (tau + UWB_CLOCK_AHEAD) * 1000, so ``--uwb-offset -500`` aligns the capture.
Ranges: tag distance + N(0, SIGMA^2), quantised to the protocol's mm; 37 garbage bytes first.
"""

from __future__ import annotations

import importlib.util
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
_ONBOARD = str(HERE.parents[1] / "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # circumnav_onboard from this checkout when not installed

from circumnav_onboard import uwb_serial as us  # noqa: E402

_spec = importlib.util.spec_from_file_location("make_ulog_fixture", HERE / "make_ulog_fixture.py")
ux = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ux)

DRONES = ("A", "B", "C")
NODES = {"A": 0, "B": 1, "C": 2}
LOG_START = {"A": 0.0, "B": 0.7, "C": -0.3}  # tau at each log's start
ARMS = {"A": (0.1, -0.05, 0.02), "B": (-0.08, 0.06, 0.0), "C": (0.0, 0.0, 0.0)}  # body FLU, m
UWB_CLOCK_AHEAD = 500.0  # LinkTrack system time = tau + this
SIGMA = 0.02
SEED = 7


def truth(drone: str, tau):
    """ENU position (N, 3) and yaw (N,) of ``drone`` at common-clock times tau."""
    t = np.asarray(tau, np.float64)
    if drone == "A":
        a = 2 * np.pi * t / 20.0
        p = np.stack([2.0 * np.cos(a), 2.0 * np.sin(a), np.full_like(t, 1.5)], -1)
    elif drone == "B":
        a = -2 * np.pi * t / 13.0 + 1.0
        p = np.stack([3.0 + 1.5 * np.cos(a), 1.0 + 1.5 * np.sin(a), np.full_like(t, 1.2)], -1)
    else:
        p = np.stack([-2.0 + 0.05 * t, -2.0 + np.sin(2 * np.pi * t / 17.0), np.full_like(t, 1.0)], -1)
    yaw = 0.3 * t + {"A": 0.0, "B": 2.0, "C": -1.0}[drone]
    return p, yaw


def tag_position(drone: str, tau):
    p, yaw = truth(drone, tau)
    x, y, z = ARMS[drone]
    c, s = np.cos(yaw), np.sin(yaw)
    return p + np.stack([c * x - s * y, s * x + c * y, np.full_like(c, z)], -1)


def write_ulog(path, drone: str, duration: float, start_us: int = 4_000_000) -> None:
    """The drone's ULog: NED position, FRD -> NED attitude (yaw only), float32 as PX4 logs them."""
    w = ux.ULogWriter(start_us)
    w.info("sys_name", "PX4")
    w.format("vehicle_local_position", ux.LPOS_FIELDS)
    w.format("vehicle_attitude", ux.ATT_FIELDS)
    lid = w.add_logged("vehicle_local_position", 0)
    aid = w.add_logged("vehicle_attitude", 0)
    events = []
    t_lp = 0.2 + 0.04 * np.arange(int((duration - 0.2) / 0.04) + 1)
    p, yaw = truth(drone, t_lp + LOG_START[drone])
    for k, t in enumerate(t_lp):
        ts = start_us + int(round(t * 1e6))
        events.append((ts, 0, lid, ux.pack(ux.LPOS_FIELDS, {
            "timestamp": ts, "timestamp_sample": ts, "x": float(p[k, 1]), "y": float(p[k, 0]), "z": float(-p[k, 2]),
            "heading": float(np.pi / 2 - yaw[k]), "xy_valid": True, "z_valid": True, "v_xy_valid": True,
            "v_z_valid": True})))
    t_att = 0.21 + 0.02 * np.arange(int((duration - 0.21) / 0.02) + 1)
    _, yaw = truth(drone, t_att + LOG_START[drone])
    psi = np.pi / 2 - yaw  # NED yaw; FRD -> NED with roll = pitch = 0: a rotation about down
    for k, t in enumerate(t_att):
        ts = start_us + int(round(t * 1e6))
        q = [float(np.cos(psi[k] / 2)), 0.0, 0.0, float(np.sin(psi[k] / 2))]
        events.append((ts, 1, aid, ux.pack(ux.ATT_FIELDS, {"timestamp": ts, "timestamp_sample": ts, "q": q})))
    for _, _, msg_id, payload in sorted(events, key=lambda e: (e[0], e[1])):
        w.data(msg_id, payload)
    pathlib.Path(path).write_bytes(bytes(w.buf))


def capture_frames(duration: float, extra_node: int | None = None, seed: int = SEED):
    """The LinkTrack frames and the truth of every range: list of (frame, [(tau, drone_a, drone_b)])."""
    rng = np.random.default_rng(seed)
    by_node = {n: d for d, n in NODES.items()}
    out = []
    taus = 0.5 + 0.1 * np.arange(int((duration - 1.0) / 0.1))
    for k in range(len(taus)):
        for module in (0, 1):
            ms = int(round((0.5 + UWB_CLOCK_AHEAD) * 1000)) + 100 * k + 50 * module
            tau = ms / 1000.0 - UWB_CLOCK_AHEAD
            me = by_node[module]
            nodes, truths = [], []
            for n in (0, 1, 2):
                if n == module:
                    continue
                other = by_node[n]
                d = float(np.linalg.norm(tag_position(me, [tau])[0] - tag_position(other, [tau])[0]))
                d += SIGMA * rng.standard_normal()
                nodes.append(us.NodeRecord(int(us.Role.NODE), n, round(d * 1000) / 1000, -80.0, -78.0,
                                           ms if module == 1 else None))
                truths.append((tau, me, other))
            if extra_node is not None and module == 0:
                nodes.append(us.NodeRecord(int(us.Role.NODE), extra_node, 3.0, -80.0, -78.0, None))
            if module == 0:
                fr = us.NodeFrame3(int(us.Role.NODE), module, ms + 3, ms, 5.0, tuple(nodes))
            else:
                fr = us.NodeFrame2(int(us.Role.NODE), module, ms + 3, ms, 5.0, tuple(nodes))
            out.append((fr, truths))
    return out


def write_capture(path, duration: float, extra_node: int | None = None, seed: int = SEED) -> int:
    """The capture file; returns the number of ranges in it."""
    frames = capture_frames(duration, extra_node, seed)
    data = bytes(np.random.default_rng(seed + 1).integers(0, 256, 37, dtype=np.uint8)) + b"".join(
        us.encode_frame(f) for f, _ in frames)
    pathlib.Path(path).write_bytes(data)
    return sum(len(f.nodes) for f, _ in frames)


def write_tags(path) -> None:
    """A tags file for A and B (node ids, lever arms); C is mapped with --tag-map 2=C (zero arm)."""
    lines = []
    for d in ("A", "B"):
        lines.append(f"{d}:")
        lines.append(f'  "{NODES[d]}": "[{", ".join(repr(x) for x in ARMS[d])}]"')
    pathlib.Path(path).write_text("\n".join(lines) + "\n")


def write_flight(folder, duration: float = 40.0, extra_node: int | None = None) -> dict:
    """ULogs A.ulg, B.ulg, C.ulg, capture.bin and tags.yaml in ``folder``; their paths and the
    import-flight arguments that align and map them."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {d: folder / f"{d}.ulg" for d in DRONES}
    for d, p in paths.items():
        write_ulog(p, d, duration, start_us=4_000_000 + 1_000_000 * DRONES.index(d))
    n = write_capture(folder / "capture.bin", duration, extra_node)
    write_tags(folder / "tags.yaml")
    args = [*sum((["--ulog", str(p)] for p in paths.values()), []), "--uwb", str(folder / "capture.bin"),
            "--tags", str(folder / "tags.yaml"), "--tag-map", "2=C", "--ulog-offset", "B=0.7",
            "--ulog-offset", "C=-0.3"]
    return {"ulogs": paths, "capture": folder / "capture.bin", "tags": folder / "tags.yaml", "ranges": n,
            "args": args}
