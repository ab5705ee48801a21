"""The commands on recorded data: ``circumnav import-flight`` (its errors: one line on stderr,
exit status 2) and ``circumnav log export`` / ``log info`` (a flight log written here, like the
runtime's, read back from Parquet and CSV and compared with the reader's records)."""

from __future__ import annotations

import importlib.util
import json
import pathlib
import sys

import numpy as np
import pytest

from circumnav_jax.cli.main import main

DATA = pathlib.Path(__file__).resolve().parent.parent / "data"
_spec = importlib.util.spec_from_file_location("make_flight_fixture", DATA / "make_flight_fixture.py")
mf = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mf)  # also puts this checkout's onboard/ on sys.path when needed

from circumnav_onboard import flightlog as F  # noqa: E402

OFFSET = ["--uwb-offset", str(-mf.UWB_CLOCK_AHEAD)]


def _one_line(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err and lines[0].startswith("circumnav")
    return lines[0]


# ---- import-flight: errors ------------------------------------------------------------------

@pytest.fixture(scope="module")
def short_flight(tmp_path_factory):
    """6 s of flight; the capture also holds ranges of module 0 to a node 7 on no drone."""
    return mf.write_flight(tmp_path_factory.mktemp("short") / "in", duration=6.0, extra_node=7)


def test_unmapped_node_is_one_line_naming_it_and_ignore_node_drops_it(short_flight, tmp_path, capsys):
    argv = ["import-flight", *short_flight["args"], *OFFSET, "--out", str(tmp_path / "d")]
    assert main(argv) == 2
    line = _one_line(capsys.readouterr().err)
    assert "node id(s) 7" in line and "--tag-map 7=DRONE" in line and "--ignore-node 7" in line
    assert not (tmp_path / "d").exists()  # nothing written
    assert main(argv + ["--ignore-node", "7", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    frames_of_module_0 = s["capture"]["frames"]["NodeFrame3"]
    assert s["ranges"]["dropped"]["ignored_node"] == frames_of_module_0 > 0
    assert s["ranges"]["read"] == short_flight["ranges"]
    assert main(argv + ["--ignore-node", "7"]) == 2  # the experiment folder exists now
    assert "exists" in _one_line(capsys.readouterr().err)


@pytest.mark.parametrize("change, needle", [
    (lambda a: a + ["--tag-map", "7=D"], "D (7=D) have no ULog"),
    (lambda a: _without(a, "--tag-map", "2=C"), "C have no LinkTrack node"),
    (lambda a: a + ["--uwb-offset", "soon"], "--uwb-offset"),
    (lambda a: a + ["--ulog-offset", "Z=1"], "no --ulog for drone 'Z'"),
    (lambda a: a + ["--origin", "A=1,2"], "NAME=E,N,U"),
    (lambda a: a + ["--uwb-offset", "0"], "no range falls where every drone has a pose"),
    (lambda a: a + ["--experiment", "a-b"], "no '-'"),
    (lambda a: _without(a, "--tags", a[a.index("--tags") + 1]) + ["--tag-map", "0=A", "--tag-map", "0=B"],
     "node 0 mapped to both"),
])
def test_bad_configuration_is_exit_2_and_one_line(short_flight, tmp_path, capsys, change, needle):
    argv = change(list(short_flight["args"]) + ["--ignore-node", "7", *OFFSET])
    assert main(["import-flight", *argv, "--out", str(tmp_path / "d")]) == 2
    assert needle in _one_line(capsys.readouterr().err)


def _without(a, opt, value):
    i = next(k for k in range(len(a) - 1) if a[k] == opt and a[k + 1] == value)
    return a[:i] + a[i + 2:]


def test_import_flight_without_pyulog_names_the_extra(short_flight, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pyulog", None)  # import pyulog -> ModuleNotFoundError
    argv = ["import-flight", *short_flight["args"], "--ignore-node", "7", *OFFSET, "--out", str(tmp_path / "d")]
    assert main(argv) == 1
    assert 'pip install "circumnav-jax[ulog]"' in _one_line(capsys.readouterr().err)
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("which", ["ulog", "uwb", "tags"])
def test_missing_input_file_is_exit_2_naming_it(short_flight, tmp_path, capsys, which):
    argv = list(short_flight["args"]) + ["--ignore-node", "7", *OFFSET]
    missing = str(tmp_path / f"missing.{which}")
    if which == "ulog":
        argv[argv.index(str(short_flight["ulogs"]["B"]))] = f"B={missing}"
    else:
        argv[argv.index(str(short_flight["capture"] if which == "uwb" else short_flight["tags"]))] = missing
    assert main(["import-flight", *argv, "--out", str(tmp_path / "d"), "--json"]) == 2
    captured = capsys.readouterr()
    assert missing in _one_line(captured.err)
    assert json.loads(captured.out)["kind"] == "file"


# ---- log export / log info --------------------------------------------------------------------

def _records():
    """Records like the runtime's (init / predict / update calls as packed vectors, events, the
    final stats) plus the awkward cases: NaN with a payload, -0.0, float32, a 2-D array, a 0-d
    array, vectors of different lengths per kind."""
    rng = np.random.default_rng(3)
    nan_payload = np.frombuffer(np.uint64(0x7FF8_0000_0000_1234).tobytes(), np.float64)[0]
    recs = [("init", {"in.f64": rng.standard_normal(5), "in.i32": np.array([0, 3], np.int32),
                      "in.bool": np.array([True, False]), "out.f64": rng.standard_normal(7)}, {"t": 10.0, "agent": 1})]
    for k in range(1, 6):
        f = rng.standard_normal(6)
        f[1], f[2] = nan_payload, -0.0
        recs.append(("predict", {"in.f64": f, "in.i32": np.array([k, -k], np.int32), "in.bool": np.array([k % 2 == 0]),
                                 "out.f64": rng.standard_normal(4), "P": rng.standard_normal((2, 3)).astype(np.float32),
                                 "score": np.float64(k / 3)}, {"k": k, "t": 10.0 + 0.1 * k}))
        recs.append(("update", {"in.f64": rng.standard_normal(9), "out.f64": rng.standard_normal(3),
                                "out.bool": np.array([True, k > 2, False])}, {"k": k, "t": 10.05 + 0.1 * k}))
    recs.append(("event", {}, {"t": 10.3, "agent": 1, "event": "uwb_timeout", "reason": "no range for 2 s"}))
    recs.append(("stats", {}, {"ticks": 5, "step_latency_ms": {"p50": 1.25, "p99": 2.5}, "late": [1, 2]}))
    return recs


@pytest.fixture()
def flight_log(tmp_path):
    path = tmp_path / "agent1.cnlog"
    with F.FlightLogWriter(str(path), {"agent": 1, "dt": 0.1, "format": "circumnav-flightlog/1"}) as w:
        for kind, arrays, meta in _records():
            w.write(kind, arrays, meta)
    return path


def _expected_cells(rec):
    """{column: value} of one record as the table must hold it (the schema of flightlog_export)."""
    cells = {"kind": rec.kind, "seq": rec.seq, "offset": rec.offset, "t_write": rec.t_write,
             "time": rec.meta.get("t", np.nan), "k": rec.meta.get("k"), "agent": 1}
    for key, v in rec.meta.items():
        if key in ("t", "k", "agent"):
            continue
        if isinstance(v, dict):
            cells.update({f"meta.{key}.{kk}": vv for kk, vv in v.items()})
        else:
            cells[f"meta.{key}"] = json.dumps(v) if isinstance(v, list) else v
    for name, a in rec.arrays.items():
        if a.ndim == 0:
            cells[name] = a[()]
        for idx in np.ndindex(*a.shape) if a.ndim else ():
            cells[name + "." + ".".join(map(str, idx))] = a[idx]
    return cells


def _same(got, want) -> bool:
    if isinstance(want, (float, np.floating)):
        w = np.asarray(want)
        return np.asarray(got, w.dtype).tobytes() == w.tobytes()  # bit for bit: NaN payload, -0.0
    return got == want


def test_log_export_parquet_holds_every_record_exactly(flight_log, tmp_path, capsys):
    import pandas as pd
    import pyarrow.parquet as pq  # the extra [logs] (and the test extra); its absence is tested below

    out = tmp_path / "t.parquet"
    assert main(["log", "export", str(flight_log), "--out", str(out), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    log = F.read_flight_log(str(flight_log))
    table = pq.read_table(out)
    cols = table.to_pydict()
    assert s["rows"] == table.num_rows == len(log.records) == len(_records())
    assert s["columns"] == table.num_columns and s["kinds"] == {"init": 1, "predict": 5, "update": 5, "event": 1,
                                                                  "stats": 1}
    assert table.column_names[:7] == ["kind", "seq", "offset", "t_write", "time", "k", "agent"]
    assert str(table.schema.field("P.1.2").type) == "float" and str(table.schema.field("in.i32.1").type) == "int32"
    assert str(table.schema.field("out.bool.1").type) == "bool"
    for i, rec in enumerate(log.records):
        want = _expected_cells(rec)
        for name, v in want.items():
            assert _same(cols[name][i], v), (i, rec.kind, name, cols[name][i], v)
        for name in set(cols) - set(want) - {"time"}:
            assert cols[name][i] is None, (i, rec.kind, name)  # absent: null, not 0 or NaN
    meta = {k.decode(): json.loads(v) for k, v in table.schema.metadata.items()}
    assert meta["circumnav.flightlog.header"] == log.header
    assert meta["circumnav.flightlog.read"]["corrupt_records"] == 0
    df = pd.read_parquet(out)
    assert df.shape == (len(log.records), table.num_columns)
    pred = df[df["kind"] == "predict"]
    np.testing.assert_array_equal(pred["in.f64.0"].to_numpy(),
                                  [r.arrays["in.f64"][0] for r in log.records if r.kind == "predict"])


def test_log_export_csv_reads_back_the_same_float64_values(flight_log, capsys):
    import pandas as pd

    assert main(["log", "export", str(flight_log), "--format", "csv"]) == 0
    out = flight_log.with_suffix(".csv")  # the default path
    assert str(out) in capsys.readouterr().out
    df = pd.read_csv(out, dtype=str)  # parsed below by numpy (correctly rounded); pandas < 3.1 may round the last digit
    log = F.read_flight_log(str(flight_log))
    for i, rec in enumerate(log.records):
        for name, v in _expected_cells(rec).items():
            got = df[name].iloc[i]
            if v is None:
                assert pd.isna(got), (i, name)
            elif isinstance(v, (bool, np.bool_)):
                assert str(got) == str(bool(v)), (i, name)
            elif isinstance(v, (int, float, np.number)) and not isinstance(v, str):
                assert np.float64(got) == np.float64(v) or (np.isnan(got) and np.isnan(v)), (i, name, got, v)
            else:
                assert got == v, (i, name)
    side = json.loads(pathlib.Path(str(out) + ".json").read_text())
    assert side["circumnav.flightlog.header"] == log.header


def test_log_export_without_pyarrow_names_the_extra(flight_log, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow -> ModuleNotFoundError
    assert main(["log", "export", str(flight_log)]) == 1
    assert 'pip install "circumnav-jax[logs]"' in _one_line(capsys.readouterr().err)
    assert main(["log", "export", str(flight_log), "--format", "csv"]) == 0  # CSV needs no extra


def test_log_info_counts_records_per_kind(flight_log, capsys):
    assert main(["log", "info", str(flight_log), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert {k: v["records"] for k, v in s["kinds"].items()} == {"init": 1, "predict": 5, "update": 5, "event": 1,
                                                                 "stats": 1}
    assert s["kinds"]["predict"]["arrays"]["P"] == ["<f4", [2, 3]] and s["kinds"]["predict"]["t"][0] == 10.1
    assert s["header"]["agent"] == 1 and s["read"]["records"] == 13
    assert main(["log", "info", str(flight_log)]) == 0
    assert "predict: 5 records" in capsys.readouterr().out


def test_log_errors_are_one_line(tmp_path, capsys):
    assert main(["log", "export", str(tmp_path / "no.cnlog")]) == 2
    assert "no.cnlog" in _one_line(capsys.readouterr().err)
    bad = tmp_path / "bad.cnlog"
    bad.write_bytes(b"not a flight log at all")
    assert main(["log", "info", str(bad)]) == 2
    assert "not a circumnav flight log" in _one_line(capsys.readouterr().err)
    assert main(["log", "export", str(bad), "--format", "xlsx"]) == 2
    assert "invalid choice" in _one_line(capsys.readouterr().err)
    assert main(["log"]) == 2
    _one_line(capsys.readouterr().err)
