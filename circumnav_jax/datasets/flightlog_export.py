"""The onboard runtime's flight log (:mod:`circumnav_onboard.flightlog`) as one flat table, for
pandas, xarray and plotting tools (``circumnav log export``, ``circumnav log info``).

One row per record, in file order; the columns (schema ``circumnav-flightlog-table/1``):

* ``kind`` (string): the record kind (``init``, ``predict``, ``update``, ``event``, ``stats``, ...);
* ``seq`` (int64): the record number within its writer session; ``offset`` (int64): its byte
  offset in the log (unique: a log appended by several sessions repeats ``seq``);
* ``t_write`` (float64): the writer's ``time.time()`` at the write;
* ``time`` (float64): the record's ``meta["t"]`` (the runtime's clock at the step), NaN where
  the record has none; ``k`` (int64, null where none): ``meta["k"]``, the control step;
  ``agent`` (int64): ``meta["agent"]``, else the log header's ``agent`` (null if neither);
  each lifted only when it is a number (otherwise it stays a ``meta.`` column);
* ``meta.<key>``: every other meta field, nested mappings flattened with dots
  (``meta.step_latency_ms.p99``); a column of booleans is bool, of integers int64, of numbers
  float64, of strings string; any other mix (lists, numbers and strings) is the JSON text of
  each value; null where a record lacks the field;
* the arrays, flattened with dotted names: a 0-d array ``name`` is the column ``name``, element
  (i, j, ...) of a larger one ``name.i.j...`` (C order; the runtime's packed vectors:
  ``in.f64.0``, ``in.f64.1``, ..., ``out.bool.3``), in the array's dtype; null where a record
  has no such element (another kind, a shorter vector). A column whose records disagree on the
  dtype gets numpy's common type (``np.result_type``); float16 becomes float32; a complex array
  becomes ``<name>.real`` and ``<name>.imag`` columns.

Exactness: Parquet stores every value in its dtype, bit for bit (float64 NaN payloads and -0.0
included) and nulls as nulls. CSV writes floats with ``repr`` (the shortest text that reads back
to the same float64; a float32 is widened first, exactly), null as an empty field, NaN as
``nan``: pandas reads back the same float64 values, but NaN and null both become NaN there.

Parquet (pyarrow, the optional extra ``logs``) keeps the log header and the reader's counts
(skipped bytes, corrupt records, truncation) in the file's key-value metadata
(``circumnav.flightlog.header``, ``circumnav.flightlog.read``, JSON); CSV writes them beside the
table, as ``<out>.json``.
"""

from __future__ import annotations

import csv
import json
import math
import numbers
import os
from pathlib import Path

import numpy as np

__all__ = ["SCHEMA", "FIXED_COLUMNS", "read_log", "log_columns", "export_log", "log_info"]

SCHEMA = "circumnav-flightlog-table/1"
FIXED_COLUMNS = ("kind", "seq", "offset", "t_write", "time", "k", "agent")
_LIFTED = {"t": "time", "k": "k", "agent": "agent"}


def read_log(path):
    """The whole flight log (:func:`circumnav_onboard.flightlog.read_flight_log`): missing file
    FileNotFoundError, not a flight log FlightLogError (a ValueError), both naming the path."""
    from circumnav_onboard.flightlog_reader import read_flight_log

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such flight log")
    return read_flight_log(path)


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_num(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def _flatten(prefix: str, m: dict, out: dict) -> None:
    for key, v in m.items():
        name = f"{prefix}.{key}"
        if isinstance(v, dict) and v:
            _flatten(name, v, out)
        else:
            out[name] = v


def _meta_column(values: dict, n: int):
    """(numpy values, present mask) of one meta column {row: value} (types in the module docstring)."""
    vals = [v for v in values.values() if v is not None]
    present = np.zeros(n, bool)
    rows = [r for r, v in values.items() if v is not None]
    present[rows] = True
    if vals and all(isinstance(v, bool) for v in vals):
        kind, dtype = "bool", bool
    elif vals and all(_is_int(v) and -2 ** 63 <= v < 2 ** 63 for v in vals):
        kind, dtype = "int", np.int64
    elif vals and all(_is_num(v) for v in vals):
        kind, dtype = "float", np.float64
    elif vals and all(isinstance(v, str) for v in vals):
        kind, dtype = "str", object
    else:
        kind, dtype = "json", object
    out = np.zeros(n, dtype) if dtype is not object else np.full(n, None, object)
    for r in rows:
        v = values[r]
        out[r] = json.dumps(v, allow_nan=True, default=str) if kind == "json" else v
    return out, present


def _element_names(name: str, shape: tuple) -> list:
    if not shape:
        return [name]
    return [name + "." + ".".join(map(str, idx)) for idx in np.ndindex(*shape)]


def log_columns(log) -> dict:
    """{column name: (values (R,) numpy, present (R,) bool)} of a read log, in column order
    (module docstring). Raises ValueError when an array's column name collides with another column."""
    recs = log.records
    n = len(recs)
    header_agent = log.header.get("agent")
    cols = {
        "kind": (np.array([r.kind for r in recs], object), np.ones(n, bool)),
        "seq": (np.array([r.seq for r in recs], np.int64), np.ones(n, bool)),
        "offset": (np.array([r.offset for r in recs], np.int64), np.ones(n, bool)),
        "t_write": (np.array([r.t_write for r in recs], np.float64), np.ones(n, bool)),
    }
    time, k, agent = np.full(n, np.nan), np.zeros(n, np.int64), np.zeros(n, np.int64)
    has_k, has_agent = np.zeros(n, bool), np.zeros(n, bool)
    meta: dict = {}
    for i, r in enumerate(recs):
        m = dict(r.meta)
        if _is_num(m.get("t")):
            time[i] = float(m.pop("t"))
        if _is_int(m.get("k")):
            k[i], has_k[i] = int(m.pop("k")), True
        a = m.pop("agent") if _is_int(m.get("agent")) else header_agent
        if _is_int(a):
            agent[i], has_agent[i] = int(a), True
        flat: dict = {}
        _flatten("meta", m, flat)
        for name, v in flat.items():
            meta.setdefault(name, {})[i] = v
    cols["time"] = (time, np.ones(n, bool))
    cols["k"] = (k, has_k)
    cols["agent"] = (agent, has_agent)
    for name, values in meta.items():
        cols[name] = _meta_column(values, n)

    groups: dict = {}  # array name -> {(shape, dtype str): (rows, arrays)}
    for i, r in enumerate(recs):
        for name, a in r.arrays.items():
            g = groups.setdefault(name, {}).setdefault((a.shape, a.dtype.str), ([], []))
            g[0].append(i)
            g[1].append(a)
    pieces: dict = {}  # column -> [(rows, values)]
    for name, by_sig in groups.items():
        for (shape, _), (rows, arrays) in by_sig.items():
            stack = np.stack(arrays).reshape(len(rows), -1)
            if stack.dtype.kind == "c":
                parts = ((".real", stack.real), (".imag", stack.imag))
            else:
                parts = (("", stack.astype(np.float32) if stack.dtype == np.float16 else stack),)
            for suffix, part in parts:
                for j, col in enumerate(_element_names(name, shape)):
                    pieces.setdefault(col + suffix, []).append((np.asarray(rows), part[:, j]))
    for col, ps in pieces.items():
        if col in cols:
            raise ValueError(f"{log.path}: array column {col!r} collides with another column of the table")
        dtype = np.result_type(*[v.dtype for _, v in ps])
        values, present = np.zeros(n, dtype), np.zeros(n, bool)
        for rows, v in ps:
            values[rows] = v.astype(dtype, copy=False)
            present[rows] = True
        cols[col] = (values, present)
    return cols


def _read_counts(log) -> dict:
    return {"records": len(log.records), "skipped_bytes": log.skipped_bytes,
            "corrupt_records": log.corrupt_records, "truncated": bool(log.truncated), "version": log.version}


def _default_out(path: str, fmt: str) -> str:
    return str(Path(path).with_suffix("." + fmt))


def _write_parquet(cols: dict, out: str, meta: dict) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrays, names = [], []
    for name, (values, present) in cols.items():
        if values.dtype == object:
            arrays.append(pa.array([v if p else None for v, p in zip(values, present)], type=pa.string()))
        else:
            arrays.append(pa.array(values, mask=~present))
        names.append(name)
    table = pa.Table.from_arrays(arrays, names=names)
    table = table.replace_schema_metadata({k: json.dumps(v, default=str) for k, v in meta.items()})
    pq.write_table(table, out)


def _cell(v, present: bool, kind: str) -> str:
    if not present:
        return ""
    if kind == "f":
        return repr(float(v))
    if kind == "b":
        return "True" if v else "False"
    return str(v)


def _write_csv(cols: dict, out: str, meta: dict) -> None:
    names = list(cols)
    kinds = [cols[c][0].dtype.kind for c in names]
    n = len(next(iter(cols.values()))[0]) if cols else 0
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        data = [cols[c] for c in names]
        for i in range(n):
            w.writerow([_cell(v[i], p[i], kd) for (v, p), kd in zip(data, kinds)])
    with open(out + ".json", "w") as f:
        json.dump(meta, f, indent=1, default=str)
        f.write("\n")


def export_log(path, out=None, fmt: str = "parquet") -> dict:
    """Write the table of flight log ``path`` to ``out`` (default: the log's path with the
    format's suffix) as Parquet (pyarrow) or CSV; returns a summary (rows, columns, kinds,
    the reader's counts, the output path)."""
    if fmt not in ("parquet", "csv"):
        raise ValueError(f"--format must be parquet or csv, not {fmt!r}")
    if fmt == "parquet":
        import pyarrow  # noqa: F401 - a missing extra fails before any work (circumnav: the extra [logs])
    log = read_log(path)
    out = os.fspath(out) if out is not None else _default_out(log.path, fmt)
    if os.path.abspath(out) == os.path.abspath(log.path):
        raise ValueError(f"--out {out} is the log itself: choose another path")
    cols = log_columns(log)
    counts = _read_counts(log)
    meta = {"circumnav.schema": SCHEMA, "circumnav.flightlog.header": log.header,
            "circumnav.flightlog.read": counts, "circumnav.flightlog.path": os.path.abspath(log.path)}
    (_write_parquet if fmt == "parquet" else _write_csv)(cols, out, meta)
    kinds: dict = {}
    for r in log.records:
        kinds[r.kind] = kinds.get(r.kind, 0) + 1
    return {"log": log.path, "out": out, "format": fmt, "schema": SCHEMA, "rows": len(log.records),
            "columns": len(cols), "kinds": kinds, "read": counts}


def log_info(path) -> dict:
    """Header, records per kind (with each kind's arrays and shapes), the time span of
    ``meta["t"]`` and the reader's counts of a flight log."""
    log = read_log(path)
    kinds: dict = {}
    for r in log.records:
        d = kinds.setdefault(r.kind, {"records": 0, "arrays": {}, "t": [math.inf, -math.inf]})
        d["records"] += 1
        for name, a in r.arrays.items():
            d["arrays"].setdefault(name, [a.dtype.str, list(a.shape)])
        t = r.meta.get("t")
        if _is_num(t) and math.isfinite(t):
            d["t"] = [min(d["t"][0], float(t)), max(d["t"][1], float(t))]
    for d in kinds.values():
        if not math.isfinite(d["t"][0]):
            d["t"] = None
    return {"log": log.path, "header": log.header, "kinds": kinds, "read": _read_counts(log)}
