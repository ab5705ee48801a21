"""Torn flight logs: write a real flight log with the onboard writer, damage copies of it at
random offsets, and check that the reader returns every complete, undamaged record exactly and
nothing else.

The log (:func:`write_log`) is written by :class:`circumnav_onboard.flightlog.FlightLogWriter`
in two writer sessions (the second reopens the file and appends, as after a restart), with
records like the runtime's: ``init``, ``predict`` and ``update`` (float64, float32, int32,
int64 and bool arrays of the step functions' inputs and outputs, with NaN payloads, -0.0,
infinities and subnormals; meta with the step and the time), ``event`` (meta only) and
``stats`` (nested meta). After each ``write`` returns, the file size gives the byte offset at
which that record ends.

Damage modes (each copy gets one; offsets uniform over the file, or over the records after
the file header where the mode damages bytes in place: the header is written once, before any
record, when the file is created):

* ``truncate``: cut at an offset (a crash mid-write, a lost tail);
* ``zero_tail``: the bytes from an offset to the end zeroed, the size kept (a filesystem that
  extended the file before its data reached the disk); a record whose bytes past the offset
  were zero already is intact, and expected;
* ``flip``: 1 to 8 bytes XORed with a random non-zero byte (media corruption);
* ``overwrite``: a run of 1 byte to two records' length replaced by random bytes;
* ``append_garbage``: random bytes appended, with record magics in them, or a record's torn
  first bytes;
* ``insert``: random bytes (with record magics) or a record's torn first bytes inserted at an
  offset (a torn record followed by a later session's records).

A record is expected when none of its bytes is changed by the damage (and, for the cuts, it
ends at or before the offset); an expected record's offset moves by the inserted length when
it lies after an insertion. The reader (:func:`circumnav_onboard.flightlog.read_flight_log`)
must return each expected record exactly (kind, arrays: names, dtypes, shapes and bytes; meta;
record number; write time; offset) and nothing else.

:func:`run_torn_logs` returns a JSON-serialisable dict; :func:`figure` draws it.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

__all__ = ["MODES", "run_torn_logs", "write_log", "figure"]

MODES = ("truncate", "zero_tail", "flip", "overwrite", "append_garbage", "insert")
_HEADER = {"agent": 1, "artifacts": "/opt/circumnav/artifacts", "manifest_sha256": "0" * 64, "param_hash": "ab12",
           "n_agents": 3, "dt": 0.1, "format": "circumnav-flightlog/1"}


# -- the log -------------------------------------------------------------------------------

def _special(rng, n, dtype) -> np.ndarray:
    """Random values with the bit patterns a flight log must keep: NaN payloads, -0.0,
    infinities, subnormals."""
    a = rng.standard_normal(n).astype(dtype)
    if n >= 6:
        info = np.finfo(dtype)
        a[rng.integers(n)] = -0.0
        a[rng.integers(n)] = np.inf
        a[rng.integers(n)] = info.smallest_subnormal * 3
        bits = a.view(np.uint64 if dtype == np.float64 else np.uint32)
        i = rng.integers(n)
        bits[i] = (0x7FF8000000000000 | 0xBEEF) if dtype == np.float64 else (0x7FC00000 | 0x1234)
    return a


def _records(rng, n: int, k0: int):
    """``n`` runtime-like (kind, arrays, meta) from control step ``k0``."""
    t = 1718000000.0 + 0.1 * k0
    out = [("init", {"x0": _special(rng, 24, np.float64), "P0": rng.standard_normal((6, 6))},
            {"t": t, "agent": 1})]
    k = k0
    while len(out) < n:
        t = 1718000000.0 + 0.1 * k
        out.append(("predict", {"in_f": _special(rng, 48, np.float64), "in_i": rng.integers(-5, 5, 6, np.int32),
                                "out_f": _special(rng, 40, np.float64)}, {"k": k, "t": t}))
        out.append(("update", {"in_f": _special(rng, 64, np.float64), "d": _special(rng, 8, np.float32),
                               "msg_i": rng.integers(0, 2**40, 4, np.int64), "alive": rng.random(3) < 0.8,
                               "out_f": _special(rng, 56, np.float64), "gain": np.float64(rng.standard_normal())},
                    {"k": k, "t": t, "late_ms": float(rng.exponential(2.0)) if k % 7 else float("nan")}))
        if k % 10 == 3:
            out.append(("event", {}, {"t": t, "event": "uwb_timeout", "detail": {"peer": int(rng.integers(3)),
                                                                                  "age_s": 0.3}}))
        k += 1
    out = out[:n - 1]
    out.append(("stats", {}, {"steps": k - k0, "loop": {"p50_ms": 1.2, "p99_ms": 3.4, "overruns": 0},
                              "events": ["uwb_timeout"] * 2}))
    return out


def write_log(path, seed: int = 0, records: int = 240) -> list[dict]:
    """Write a flight log of about ``records`` records in two writer sessions; returns each
    record as written: kind, arrays, meta, ``seq``, ``start`` and ``end`` (byte offsets, the
    file size before and after its ``write`` returned) and ``t_lo``, ``t_hi`` (time.time()
    around the write)."""
    from circumnav_onboard.flightlog import FlightLogWriter

    path = Path(path)
    path.unlink(missing_ok=True)
    rng = np.random.default_rng([seed, 1])
    n1 = records * 3 // 5
    written = []
    for n, k0 in ((n1, 0), (records - n1, 10_000)):
        with FlightLogWriter(path, _HEADER) as w:
            start = os.path.getsize(path)
            for seq, (kind, arrays, meta) in enumerate(_records(rng, n, k0)):
                t_lo = time.time()
                nbytes = w.write(kind, arrays, meta)
                t_hi = time.time()
                end = os.path.getsize(path)
                if nbytes != end - start:
                    raise RuntimeError(f"record {seq}: write returned {nbytes} bytes, the file grew {end - start}")
                written.append({"kind": kind, "arrays": arrays, "meta": meta, "seq": seq, "start": start, "end": end,
                                "t_lo": t_lo, "t_hi": t_hi})
                start = end
    return written


def _meta_json(m) -> str:
    return json.dumps(m, sort_keys=True, allow_nan=True)


def _exact(rec, w: dict, t_write: float, offset: int) -> bool:
    """Whether a record the reader returned is the written record ``w`` exactly."""
    if (rec.kind != w["kind"] or rec.seq != w["seq"] or rec.offset != offset
            or list(rec.arrays) != list(w["arrays"]) or _meta_json(rec.meta) != _meta_json(w["meta"])):
        return False
    if not (rec.t_write == t_write or (np.isnan(rec.t_write) and np.isnan(t_write))):
        return False
    for name, a in w["arrays"].items():
        a, b = np.asarray(a), rec.arrays[name]
        if b.dtype != a.dtype.newbyteorder("<") or b.shape != a.shape or b.tobytes() != a.tobytes():
            return False
    return True


# -- damage --------------------------------------------------------------------------------

def _garbage(rng, n: int, magic: bytes) -> bytes:
    g = bytearray(rng.integers(0, 256, n, np.uint8).tobytes())
    for _ in range(int(rng.integers(0, 4))):  # fake record starts
        if n >= len(magic):
            i = int(rng.integers(0, n - len(magic) + 1))
            g[i:i + len(magic)] = magic
    return bytes(g)


def _damage(rng, mode: str, data: bytes, written: list[dict], hdr_end: int):
    """(damaged bytes, expected {original start: new offset}, description) for one mode."""
    from circumnav_onboard.flightlog_format import RECORD_MAGIC

    size = len(data)
    starts = np.array([w["start"] for w in written])
    ends = np.array([w["end"] for w in written])
    mean_rec = int(np.mean(ends - starts))

    def untouched(changed: np.ndarray) -> dict:
        hit = np.zeros(len(written), bool)
        if changed.size:
            i = np.searchsorted(ends, changed, side="right")  # the record holding each changed byte
            hit[i[i < len(written)]] = True
        return {int(s): int(s) for s, h in zip(starts, hit) if not h}

    def torn_prefix() -> bytes:
        w = written[int(rng.integers(len(written)))]
        return data[w["start"]:w["start"] + int(rng.integers(1, w["end"] - w["start"]))]

    if mode == "truncate":
        c = int(rng.integers(0, size))
        return data[:c], {int(s): int(s) for s, e in zip(starts, ends) if e <= c}, {"offset": c, "bytes": size - c}
    if mode == "zero_tail":  # a byte that was zero already is not changed: its record is intact
        c = int(rng.integers(hdr_end, size))
        changed = c + np.flatnonzero(np.frombuffer(data, np.uint8)[c:])
        return data[:c] + bytes(size - c), untouched(changed), {"offset": c, "bytes": size - c}
    if mode == "flip":
        pos = np.unique(rng.integers(hdr_end, size, int(rng.integers(1, 9))))
        buf = np.frombuffer(data, np.uint8).copy()
        buf[pos] ^= rng.integers(1, 256, pos.size).astype(np.uint8)
        return buf.tobytes(), untouched(pos), {"offset": int(pos[0]), "bytes": int(pos.size)}
    if mode == "overwrite":
        n = int(rng.integers(1, 2 * mean_rec))
        a = int(rng.integers(hdr_end, size - 1))
        b = min(size, a + n)
        buf = np.frombuffer(data, np.uint8).copy()
        new = rng.integers(0, 256, b - a).astype(np.uint8)
        changed = a + np.flatnonzero(buf[a:b] != new)
        buf[a:b] = new
        return buf.tobytes(), untouched(changed), {"offset": a, "bytes": b - a}
    if mode == "append_garbage":
        g = torn_prefix() if rng.random() < 0.5 else _garbage(rng, int(rng.integers(1, 4096)), RECORD_MAGIC)
        return data + g, {int(s): int(s) for s in starts}, {"offset": size, "bytes": len(g)}
    if mode == "insert":
        at_boundary = rng.random() < 0.5
        c = int(rng.choice(np.append(starts, size))) if at_boundary else int(rng.integers(hdr_end, size + 1))
        g = torn_prefix() if rng.random() < 0.5 else _garbage(rng, int(rng.integers(1, 4096)), RECORD_MAGIC)
        exp = {int(s): (int(s) if e <= c else int(s) + len(g)) for s, e in zip(starts, ends) if e <= c or s >= c}
        return data[:c] + g + data[c:], exp, {"offset": c, "bytes": len(g)}
    raise ValueError(f"unknown damage mode {mode!r}; the modes are {', '.join(MODES)}")


# -- the campaign --------------------------------------------------------------------------

def run_torn_logs(out_dir, *, seed: int = 0, quick: bool = False, tears: int | None = None) -> dict:
    """Tear copies of one flight log (``tears``: default 50 with ``quick``, else 500; the modes
    in turn, offsets from ``numpy.random.default_rng(seed)``) and read each back.

    Returns ``torn_logs`` (damaged copies read), ``complete_records_lost`` (records complete
    and undamaged in a copy that the reader did not return exactly: must be 0),
    ``partial_records_returned`` (records the reader returned that are not a written record
    exactly at its offset: must be 0), ``records_recovered`` (expected records returned
    exactly, over all copies), ``records_expected``, ``records_damaged`` (records the damage
    touched, which a reader must drop), ``reader_errors`` (copies the reader refused although
    they held expected records), ``truncated_flag_wrong`` (cuts past the file header whose
    ``truncated`` flag from the reader disagrees with whether the cut fell inside a record),
    ``modes`` (per mode: torn, expected, recovered, lost,
    partial), ``log`` (the intact log: path, bytes, records, whether the reader returns it
    exactly), ``tears`` (per copy: mode, offset, damaged bytes, expected, recovered, lost,
    partial, the reader's truncated flag), ``seconds``, ``seed``, ``quick``.
    """
    from circumnav_onboard.flightlog import FlightLogError, read_flight_log

    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n_tears = int(tears if tears is not None else (50 if quick else 500))
    log = out_dir / "flight.flog"
    written = write_log(log, seed)
    data = log.read_bytes()
    hdr_end = written[0]["start"]
    # the intact log: every record exactly, its write time inside the write's window
    intact = read_flight_log(log)
    t_write = {}
    intact_ok = len(intact.records) == len(written) and intact.skipped_bytes == 0
    for rec, w in zip(intact.records, written):
        t_write[w["start"]] = rec.t_write
        intact_ok &= w["t_lo"] <= rec.t_write <= w["t_hi"] and _exact(rec, w, rec.t_write, w["start"])
    if not intact_ok:
        raise RuntimeError(f"{log}: the reader does not return the intact log exactly")
    by_start = {w["start"]: w for w in written}

    rng = np.random.default_rng(seed)
    torn = out_dir / "torn.flog"
    modes = {m: {"torn": 0, "expected": 0, "recovered": 0, "lost": 0, "partial": 0} for m in MODES}
    rows, reader_errors, damaged = [], 0, 0
    for i in range(n_tears):
        mode = MODES[i % len(MODES)]
        buf, expected, desc = _damage(rng, mode, data, written, hdr_end)
        torn.write_bytes(buf)
        try:
            got = read_flight_log(torn)
            recs, truncated = got.records, got.truncated
        except FlightLogError:
            recs, truncated = [], None
            reader_errors += bool(expected)
        new_to_start = {v: k for k, v in expected.items()}
        ok = set()
        partial = 0
        for r in recs:
            s = new_to_start.get(r.offset)
            if s is not None and s not in ok and _exact(r, by_start[s], t_write[s], r.offset):
                ok.add(s)
            else:
                partial += 1
        lost = len(expected) - len(ok)
        damaged += len(written) - len(expected)
        st = modes[mode]
        st["torn"] += 1
        st["expected"] += len(expected)
        st["recovered"] += len(ok)
        st["lost"] += lost
        st["partial"] += partial
        rows.append({"mode": mode, **desc, "expected": len(expected), "recovered": len(ok), "lost": lost,
                     "partial": partial, "returned": len(recs), "truncated_flag": truncated})
    torn.unlink(missing_ok=True)
    # a cut inside a record (past the file header) must be reported as a truncated log, a cut
    # at a record boundary must not
    bounds = {hdr_end, *(w["end"] for w in written)}
    flag_wrong = sum(1 for r in rows if r["mode"] == "truncate" and r["offset"] >= hdr_end
                     and r["truncated_flag"] != (r["offset"] not in bounds))
    tot = {k: sum(m[k] for m in modes.values()) for k in ("expected", "recovered", "lost", "partial")}
    return {"torn_logs": n_tears, "complete_records_lost": tot["lost"], "partial_records_returned": tot["partial"],
            "records_recovered": tot["recovered"], "records_expected": tot["expected"],
            "records_damaged": damaged, "reader_errors": reader_errors, "truncated_flag_wrong": flag_wrong,
            "modes": modes,
            "log": {"path": str(log), "bytes": len(data), "records": len(written), "sessions": 2,
                    "header_bytes": hdr_end, "record_ends": [w["end"] for w in written], "intact_exact": intact_ok},
            "tears": rows, "seconds": round(time.perf_counter() - t0, 3), "seed": int(seed), "quick": bool(quick)}


def figure(result: dict):
    """Left: the cuts (truncate, zero_tail): records recovered against the tear offset, on the
    line of records complete before it. Right: per mode, records expected, recovered, lost and
    partial records returned."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11, 4), layout="constrained")
    ax, bx = fig.subplots(1, 2, width_ratios=(3, 2))
    ends = np.asarray(result["log"]["record_ends"], float)
    size = result["log"]["bytes"]
    x = np.concatenate([[0.0], ends, [size]])
    ax.step(x / 1024, np.concatenate([[0], np.arange(1, ends.size + 1), [ends.size]]), where="post", color="0.6",
            lw=1.5, label="records complete before the offset")
    for mode, mk in (("truncate", "o"), ("zero_tail", "^")):
        rows = [r for r in result["tears"] if r["mode"] == mode]
        if rows:
            ax.plot([r["offset"] / 1024 for r in rows], [r["recovered"] for r in rows], mk, ms=4, mfc="none",
                    label=f"{mode}: recovered")
    bad = [r for r in result["tears"] if r["lost"] or r["partial"]]
    if bad:
        ax.plot([r["offset"] / 1024 for r in bad], [r["recovered"] for r in bad], "x", color="red", ms=8,
                label="records lost or partial returned")
    ax.set(xlabel="tear offset (KiB)", ylabel="records", title=f"{result['torn_logs']} torn copies of a "
           f"{size / 1024:.0f} KiB log of {ends.size} records: {result['complete_records_lost']} complete records "
           f"lost, {result['partial_records_returned']} partial returned")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8)
    names = list(result["modes"])
    w = 0.2
    for j, (key, color) in enumerate((("expected", "0.6"), ("recovered", "C0"), ("lost", "C3"), ("partial", "C1"))):
        v = [result["modes"][m][key] for m in names]
        bx.bar(np.arange(len(names)) + (j - 1.5) * w, v, w, color=color, label=key)
    bx.set_xticks(np.arange(len(names)), names, rotation=30, fontsize=8)
    bx.set(ylabel="records (all copies of the mode)", title="per damage mode")
    bx.title.set_fontsize(9)
    bx.legend(fontsize=8)
    return fig
