"""Replay of a flight log (``circumnav replay LOG``): the same step functions on the recorded inputs.

The runtime logs every call of the exported functions as its packed input and output
vectors (records ``init``, ``predict``, ``update`` of :mod:`.flightlog`; the exact bits).
:func:`replay` loads the artifacts the log names (its header holds their directory and the
manifest's sha256: a different manifest is refused unless one is given explicitly), calls
each function on each recorded input and compares the outputs bit for bit (NaN payloads
and signed zeros included). Its ``status``: ``"identical"`` (every call reproduced),
``"mismatch"`` or ``"no_calls"``: a log with no function record (header only, or only
events) has nothing to compare and is *not* reported identical (``identical`` is False, a
``reason`` says what the log holds; its artifacts are then not loaded).

:func:`compare_variant` runs *other* artifacts (e.g. exported with
``--rel-filter classical_kf``; same swarm size and layout) on the same recorded sensor
inputs and neighbour messages, with their own state chain, and reports how far their
commands and target estimates are from the flown ones. (The neighbours' messages are the
recorded ones: a variant flown by everyone would have changed them too.)

Never imports ``circumnav_jax``.
"""

from __future__ import annotations

import math

import numpy as np

from .artifacts import DTYPES, load_artifacts
from .flightlog import read_flight_log

__all__ = ["replay", "compare_variant"]

FUNCS = ("init", "predict", "update")


def _vecs(rec, direction):
    return [np.asarray(rec.arrays[f"{direction}.{short}"]).astype(dt, copy=False)
            for short, dt in zip(("f64", "i32", "bool"), DTYPES)]


def _same_bits(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


def _load(log, artifacts_dir, check_manifest=True):
    directory = artifacts_dir or log.header.get("artifacts")
    if not directory:
        raise ValueError("the log's header names no artifacts directory: pass --artifacts DIR")
    art = load_artifacts(directory, warm_up=0)
    want = log.header.get("manifest_sha256")
    if check_manifest and want and art.manifest_sha256 != want:
        raise ValueError(f"artifacts in {directory!r} (manifest sha256 {art.manifest_sha256[:12]}...) are not the "
                         f"ones this log was flown with ({want[:12]}...)")
    return art


def _no_calls_reason(log) -> str:
    kinds: dict = {}
    for rec in log.records:
        kinds[rec.kind] = kinds.get(rec.kind, 0) + 1
    held = ", ".join(f"{n} {k} record" + "s" * (n != 1) for k, n in sorted(kinds.items())) or "header only"
    damage = [f"{n} {what}" for n, what in ((log.corrupt_records, "corrupt records"),
                                             (log.skipped_bytes, "skipped bytes")) if n]
    if log.truncated:
        damage.append("a torn last record")
    return (f"no {'/'.join(FUNCS)} record to replay ({held}"
            + (f"; {', '.join(damage)}" if damage else "") + ")")


def replay(log_path: str, artifacts_dir: str | None = None) -> dict:
    """Re-run every logged call; ``{"records": .., "calls": {fn: n}, "mismatches": .., "identical": bool,
    "status": "identical" | "mismatch" | "no_calls", ...}`` (``"reason"`` with ``"no_calls"``)."""
    log = read_flight_log(log_path)
    calls = {f: 0 for f in FUNCS}
    common = {"log_skipped_bytes": log.skipped_bytes, "log_corrupt_records": log.corrupt_records,
              "log_truncated": log.truncated, "header": log.header}
    if not any(rec.kind in FUNCS for rec in log.records):
        return {"log": log_path, "artifacts": artifacts_dir or log.header.get("artifacts"),
                "records": len(log.records), "calls": calls, "mismatches": 0, "first_mismatches": [],
                "identical": False, "status": "no_calls", "reason": _no_calls_reason(log), "max_abs_diff": 0.0,
                **common}
    art = _load(log, artifacts_dir)
    mismatches = []
    max_abs = 0.0
    for idx, rec in enumerate(log.records):
        if rec.kind not in FUNCS:
            continue
        f = art.functions[rec.kind]
        out = [np.asarray(v) for v in f._compiled(*_vecs(rec, "in"))]
        want = _vecs(rec, "out")
        calls[rec.kind] += 1
        for t, a, b in zip(DTYPES, out, want):
            if not _same_bits(a, b):
                d = np.abs(a.astype(np.float64) - b.astype(np.float64)) if a.shape == b.shape else np.array([np.inf])
                fin = np.isfinite(d)
                max_abs = max(max_abs, float(np.max(d[fin])) if fin.any() else math.inf)
                mismatches.append({"record": idx, "kind": rec.kind, "k": rec.meta.get("k"), "dtype": t})
    return {"log": log_path, "artifacts": art.directory, "records": len(log.records), "calls": calls,
            "mismatches": len(mismatches), "first_mismatches": mismatches[:10], "identical": not mismatches,
            "status": "mismatch" if mismatches else "identical", "max_abs_diff": max_abs, **common}


def compare_variant(log_path: str, variant_dir: str, artifacts_dir: str | None = None) -> dict:
    """The variant's functions on the log's inputs with their own state (module docstring)."""
    log = read_flight_log(log_path)
    base = _load(log, artifacts_dir)
    var = load_artifacts(variant_dir, warm_up=0)
    for key in ("n_agents", "uwb_samples", "state_sizes", "message_packing"):
        if base.manifest[key] != var.manifest[key]:
            raise ValueError(f"variant {variant_dir!r} differs in {key}: cannot replay it on this log")
    sf, si = base.manifest["state_sizes"]["float64"], base.manifest["state_sizes"]["int32"]
    b_out = {n: o for n, t, o, s in base.update.outputs["fields"] if t == "float64"}
    ix = [b_out[n] for n in ("u.x", "u.y")]
    est = [b_out[n] for n in ("state.dkf.0", "state.dkf.1")]
    state = None
    du, dest, n = [], [], 0
    for rec in log.records:
        if rec.kind not in FUNCS:
            continue
        vin = _vecs(rec, "in")
        if rec.kind != "init":
            if state is None:
                continue
            vin[0] = vin[0].copy()
            vin[1] = vin[1].copy()
            vin[0][:sf], vin[1][:si] = state
        out = [np.asarray(v) for v in var.functions[rec.kind]._compiled(*vin)]
        state = (out[0][:sf].copy(), out[1][:si].copy())
        if rec.kind == "update":
            flown = _vecs(rec, "out")[0]
            du.append(out[0][ix] - flown[ix])
            dest.append(out[0][est] - flown[est])
            n += 1
    du, dest = np.array(du).reshape(-1, 2), np.array(dest).reshape(-1, 2)
    rms = lambda a: float(np.sqrt(np.nanmean(np.sum(a * a, -1)))) if len(a) else float("nan")  # noqa: E731
    return {"log": log_path, "variant": variant_dir, "steps": n,
            "variant_filters": [var.manifest.get("rel_filter"), var.manifest.get("target_filter")],
            "flown_filters": [base.manifest.get("rel_filter"), base.manifest.get("target_filter")],
            "u_rms_diff": rms(du), "target_estimate_rms_diff_m": rms(dest)}
