"""Regenerate ``linktrack_stream.bin`` and its manifest ``linktrack_stream.json``.

A deterministic LinkTrack byte stream as module 0 of a 4-module network would send it:
200 frames, NodeFrame2 and NodeFrame3 alternating at 50 Hz (system time +10 ms a frame),
each with ranges to modules 1..3 on a circumnavigation (radius 2 m about a walking target,
0.1 m Gaussian noise, 2 % NLOS outliers, 8 % of node blocks dropped), then damaged:

* ``flipped``: one byte after the length field XOR-ed with a non-zero value (checksum fails);
* ``truncated``: the frame cut short (so that the bytes stay unambiguous: :func:`_cut`),
  directly followed by an intact frame;
* garbage runs of 1..40 random bytes (0x55 included) between some frames.

The manifest lists the byte span (offset, length) of every intact frame and the indices of
the damaged ones, so the test needs neither this script nor the random generator.

Usage (from the repository root): ``python tests/data/make_linktrack_stream.py``
"""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1] / "onboard"))

from circumnav_onboard import uwb_serial as us  # noqa: E402

SEED = 20240601
N_FRAMES = 200


def _frame(k: int, rng: np.random.Generator):
    t_ms = 1_000_000 + 10 * k
    t = t_ms / 1000.0
    phases = 2 * np.pi * t / 30.0 + np.arange(4) * np.pi / 2
    target = np.array([0.3 * t % 5.0, 0.0, 0.0])
    pos = target + np.stack([2 * np.cos(phases), 2 * np.sin(phases), 1.0 + 0.05 * np.arange(4)], axis=1)
    nodes = []
    for j in (1, 2, 3):
        if rng.random() < 0.08:
            continue
        d = np.linalg.norm(pos[0] - pos[j]) + 0.1 * rng.standard_normal()
        if rng.random() < 0.02:
            d += rng.uniform(0.3, 1.5)
        fp = -int(rng.integers(150, 200)) / 2.0
        rx = fp + int(rng.integers(0, 12)) / 2.0
        nodes.append(us.NodeRecord(int(us.Role.NODE), j, round(d * 1000) / 1000, fp, rx,
                                   t_ms - int(rng.integers(0, 5)) if k % 2 == 0 else None))
    volt = int(rng.integers(4900, 5100)) / 1000
    if k % 2 == 0:
        p = np.round(pos[0] * 1000) / 1000
        return us.NodeFrame2(int(us.Role.NODE), 0, t_ms + 7, t_ms, volt, tuple(nodes),
                             pos_3d_m=tuple(float(x) for x in p), vel_3d_mps=(0.4189, -0.0012, 0.0),
                             eop_3d_m=(0.05, 0.05, 0.12), imu_gyro_3d=(0.0, 0.0, 0.21875),
                             imu_acc_3d=(0.0, 0.0, 9.8125), angle_3d_deg=(0.5, -0.25, 91.0),
                             quaternion=(0.6875, 0.0, 0.0, 0.7265625))
    return us.NodeFrame3(int(us.Role.NODE), 0, t_ms + 7, t_ms, volt, tuple(nodes))


def _cut(raw: bytes, following: bytes, rng: np.random.Generator) -> int:
    """Where to cut ``raw`` so that its head followed by ``following`` is not by chance a
    valid frame of the declared length (1 cut in 256 would be: the stream would be ambiguous)."""
    while True:
        k = int(rng.integers(5, len(raw) - 1))
        if us.decode_frame((raw[:k] + following)[:len(raw)]) is None:
            return k


def make_stream(seed: int = SEED):
    """(stream bytes, manifest dict)."""
    rng = np.random.default_rng(seed)
    frames = [us.encode_frame(_frame(k, rng)) for k in range(N_FRAMES)]
    damage = {}
    for k in rng.choice(np.arange(1, N_FRAMES - 1), size=24, replace=False):
        damage[int(k)] = "flipped" if len(damage) % 2 == 0 else "truncated"
    for k, kind in list(damage.items()):  # a truncated frame must be followed by an intact one
        if kind == "truncated" and k + 1 in damage:
            damage[k] = "flipped"
    out = bytearray()
    intact, flipped, truncated = [], [], []
    for k, raw in enumerate(frames):
        if k > 0 and rng.random() < 0.2 and damage.get(k - 1) != "truncated":
            out += rng.integers(0, 256, size=int(rng.integers(1, 41)), dtype=np.uint8).tobytes()
        kind = damage.get(k)
        if kind == "flipped":
            b = bytearray(raw)
            b[int(rng.integers(4, len(b)))] ^= int(rng.integers(1, 256))
            out += b
            flipped.append(k)
        elif kind == "truncated":
            out += raw[:_cut(raw, frames[k + 1], rng)]
            truncated.append(k)
        else:
            intact.append({"index": k, "offset": len(out), "length": len(raw),
                           "type": "NodeFrame2" if raw[1] == us.NODE_FRAME2_MARK else "NodeFrame3"})
            out += raw
    manifest = {"seed": seed, "n_frames": N_FRAMES, "size": len(out), "intact": intact,
                "flipped": flipped, "truncated": truncated}
    return bytes(out), manifest


def main() -> None:
    data, manifest = make_stream()
    (HERE / "linktrack_stream.bin").write_bytes(data)
    (HERE / "linktrack_stream.json").write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"{len(data)} bytes, {len(manifest['intact'])} intact, {len(manifest['flipped'])} flipped, "
          f"{len(manifest['truncated'])} truncated")


if __name__ == "__main__":
    main()
