"""circumnav_onboard.replay and `circumnav replay` on logs with nothing to replay (header only,
only events, a torn record only): never "identical", status "no_calls" with a reason, exit
status 1; and the status of a log that does replay (with stand-in artifacts, so no export is
needed here: the SITL test replays real ones, tests/sitl/test_sitl.py)."""

import json
import os
import sys

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from circumnav_onboard import flightlog as F  # noqa: E402
from circumnav_onboard import replay as R  # noqa: E402

HEADER = {"agent": 0, "artifacts": "/nonexistent/artifacts", "manifest_sha256": "ab" * 32}


def _log(path, records=(), header=HEADER):
    with F.FlightLogWriter(str(path), header) as w:
        for kind, arrays, meta in records:
            w.write(kind, arrays, meta)
    return str(path)


def _call(kind, k, f64, out_f64=None):
    f64 = np.asarray(f64, np.float64)
    i32, b = np.array([k], np.int32), np.array([True])
    out = 2.0 * f64 if out_f64 is None else np.asarray(out_f64, np.float64)
    return kind, {"in.f64": f64, "in.i32": i32, "in.bool": b, "out.f64": out, "out.i32": i32, "out.bool": b}, {"k": k}


class _Fn:
    @staticmethod
    def _compiled(f, i, b):
        return 2.0 * f, i, b


class _Fake:
    """Stand-in artifacts: every function doubles its float64 vector."""

    directory = "fake"
    manifest_sha256 = "ab" * 32
    functions = dict.fromkeys(R.FUNCS, _Fn)


def test_header_only_log_is_not_identical(tmp_path):
    """No records at all: identical False, status no_calls, the reason says header only; the
    artifacts the header names are not needed (here they do not exist)."""
    r = R.replay(_log(tmp_path / "empty.cnlog"))
    assert r["identical"] is False and r["status"] == "no_calls"
    assert "header only" in r["reason"] and r["records"] == 0
    assert r["calls"] == {"init": 0, "predict": 0, "update": 0} and r["mismatches"] == 0


def test_log_with_only_events_is_not_identical(tmp_path):
    recs = [("event", {}, {"event": "start"}), ("event", {"x": np.zeros(2)}, {"event": "stop"}),
            ("status", {}, {})]
    r = R.replay(_log(tmp_path / "events.cnlog", recs))
    assert r["identical"] is False and r["status"] == "no_calls" and r["records"] == 3
    assert "2 event records, 1 status record" in r["reason"]


def test_log_whose_only_call_is_torn_is_not_identical(tmp_path):
    """A crash during the first call's write: the torn record is dropped, nothing to replay,
    and the reason names the torn record."""
    path = _log(tmp_path / "torn.cnlog", [_call("init", 0, [1.0, 2.0])])
    size = os.path.getsize(path)
    with open(path, "r+b") as fh:
        fh.truncate(size - 3)
    r = R.replay(path)
    assert r["identical"] is False and r["status"] == "no_calls" and r["log_truncated"]
    assert "torn" in r["reason"]


def test_replayed_calls_identical_and_mismatch(tmp_path, monkeypatch):
    monkeypatch.setattr(R, "load_artifacts", lambda directory, warm_up=0: _Fake())
    recs = [("event", {}, {"event": "start"}), _call("init", 0, [1.0, -0.0]), _call("predict", 1, [3.0, np.nan]),
            _call("update", 1, [0.5, 4.0])]
    r = R.replay(_log(tmp_path / "ok.cnlog", recs))
    assert r["identical"] is True and r["status"] == "identical" and "reason" not in r
    assert r["calls"] == {"init": 1, "predict": 1, "update": 1}
    recs[-1] = _call("update", 1, [0.5, 4.0], out_f64=[1.0, np.nextafter(8.0, 9.0)])  # one ulp off
    r = R.replay(_log(tmp_path / "bad.cnlog", recs))
    assert r["identical"] is False and r["status"] == "mismatch" and r["mismatches"] == 1


@pytest.mark.parametrize("as_json", [False, True])
def test_cli_reports_nothing_replayed_with_exit_status_1(tmp_path, capsys, as_json):
    from circumnav_jax.cli import main as cli

    path = _log(tmp_path / "empty.cnlog")
    code = cli.main(["replay", path] + (["--json"] if as_json else []))
    out = capsys.readouterr().out
    assert code == 1
    if as_json:
        doc = json.loads(out)
        assert doc["identical"] is False and doc["status"] == "no_calls" and doc["reason"]
    else:
        assert "NOTHING REPLAYED" in out and "identical" not in out and "header only" in out


def test_cli_identical_log_exit_status_0(tmp_path, capsys, monkeypatch):
    from circumnav_jax.cli import main as cli

    monkeypatch.setattr(R, "load_artifacts", lambda directory, warm_up=0: _Fake())
    path = _log(tmp_path / "ok.cnlog", [_call("init", 0, [1.0]), _call("update", 1, [2.0])])
    assert cli.main(["replay", path]) == 0
    assert "2 calls replayed" in capsys.readouterr().out
