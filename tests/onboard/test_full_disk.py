"""A full disk under the flight log: the writer flags the error instead of raising, skips and
retries, marks the gap; the runtime keeps stepping and sending setpoints and says so once.

Deterministic: the writer's descriptor is swapped to /dev/full (every write fails with ENOSPC)
and back; the runtime runs its ticks in-process on a fake clock against a UDP socket standing
in for the autopilot.
"""

import errno
import os
import socket
import sys

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from circumnav_onboard import flightlog as F  # noqa: E402
from circumnav_onboard.runtime_stats import LogHealth  # noqa: E402

pytestmark = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")


def _swap(fd: int, path: str) -> int:
    """Point descriptor fd at ``path`` (O_WRONLY); returns a duplicate of what it was."""
    keep = os.dup(fd)
    new = os.open(path, os.O_WRONLY | os.O_APPEND)
    os.dup2(new, fd)
    os.close(new)
    return keep


def _rec(w, k):
    return w.write("update", {"x": np.full(8, float(k))}, {"k": k})


def test_raise_mode_still_raises(tmp_path):
    w = F.FlightLogWriter(tmp_path / "a.cnlog", {})
    keep = _swap(w._fd, "/dev/full")
    try:
        with pytest.raises(OSError) as e:
            _rec(w, 0)
        assert e.value.errno == errno.ENOSPC
    finally:
        os.dup2(keep, w._fd)
        os.close(keep)
        w.close()


def test_flag_mode_counts_skips_retries_and_marks_the_gap(tmp_path):
    path = tmp_path / "b.cnlog"
    w = F.FlightLogWriter(path, {"agent": 0}, on_error="flag", retry_every=4)
    for k in range(3):
        assert _rec(w, k) > 0
    keep = _swap(w._fd, "/dev/full")
    sizes = [_rec(w, k) for k in range(3, 13)]  # the disk is full: nothing raises
    assert sizes == [0] * 10 and w.failing and w.incomplete and w.records_skipped == 10
    assert w.write_errors == 3  # the first failure, then a retry every 4th record (k = 7, 11)
    assert "No space left" in w.first_error
    w.sync()  # fsync on the full device: flagged, not raised
    os.dup2(keep, w._fd)  # space again
    os.close(keep)
    assert [_rec(w, k) for k in (13, 14)] == [0, 0] and w.failing  # until the next retry: still skipped
    assert _rec(w, 15) > 0 and not w.failing  # the retry goes through: the gap record, then this one
    for k in range(16, 20):
        assert _rec(w, k) > 0
    assert w.incomplete and w.records_skipped == 12
    h = w.health()
    w.close()
    log = F.read_flight_log(path)
    assert log.corrupt_records == 0 and not log.truncated  # /dev/full took no byte: no torn record
    kinds = [r.kind for r in log.records]
    assert kinds == ["update"] * 3 + ["log_gap"] + ["update"] * 5
    g = log.records[3].meta
    assert g["records_skipped"] == 12 and g["first_error"] == h["first_error"] and g["write_errors"] >= 3
    assert [int(r.meta["k"]) for r in log.records if r.kind == "update"] == [0, 1, 2, 15, 16, 17, 18, 19]
    assert [r.seq for r in log.records] == [0, 1, 2, 15, 16, 17, 18, 19, 20]  # the lost records show in the numbers
    assert h["records_written"] == 9 and h["write_errors"] >= 3


def test_flag_mode_close_on_a_full_device_does_not_raise(tmp_path):
    w = F.FlightLogWriter(tmp_path / "c.cnlog", {}, on_error="flag")
    keep = _swap(w._fd, "/dev/full")
    _rec(w, 0)
    w.close()  # fsync of /dev/full: whatever it says, close completes
    os.close(keep)
    assert w.closed and w.write_errors >= 1


def test_log_health_says_it_once_and_counts(tmp_path, capsys):
    w = F.FlightLogWriter(tmp_path / "d.cnlog", {}, on_error="flag", retry_every=3)
    events = []
    lh = LogHealth(w)

    def ev(now, name, reason):
        events.append((now, name, reason))

    _rec(w, 0)
    lh.check(1.0, 0, 10, ev)
    assert events == [] and lh.fields()["log_write_errors"] == 0 and lh.fields()["log_disabled_at_step"] is None
    keep = _swap(w._fd, "/dev/full")
    for k in range(1, 8):
        _rec(w, k)
        lh.check(1.0 + 0.1 * k, k, 10 + k, ev)
    err = capsys.readouterr().err
    assert err.count("write failed at tick 1") == 1 and "flies on" in err and "No space left" in err
    assert [e[1] for e in events] == ["log_write_failed"]
    f = lh.fields()
    assert f["log_disabled_at_step"] == 1 and f["log_write_errors"] == w.write_errors >= 2
    assert f["log"]["setpoints_at_failure"] == 11 and f["log"]["disabled_at_t"] == pytest.approx(1.1)
    os.dup2(keep, w._fd)
    os.close(keep)
    for k in range(8, 12):
        _rec(w, k)
        lh.check(1.0 + 0.1 * k, k, 10 + k, ev)
    assert [e[1] for e in events] == ["log_write_failed", "log_resumed"] and lh.fields()["log"]["resumed_at_step"] > 8
    assert capsys.readouterr().err == ""  # said once
    w.close()


@pytest.fixture(scope="module")
def art(tmp_path_factory):
    from circumnav_jax.agent.export import export_agent
    from circumnav_jax.sim.closed_loop import default_closed_loop_params
    from circumnav_jax.sim.scenario import default_params
    from circumnav_onboard.artifacts import load_artifacts

    d = str(tmp_path_factory.mktemp("art2"))
    export_agent(d, 2, default_params(), default_closed_loop_params(2))
    return load_artifacts(d, warm_up=2)


class FakeClock:
    """Moves 1 ms a call (the loop reads it often), jumps to a tick when told."""

    def __init__(self, t):
        self.t = t

    def __call__(self):
        self.t += 0.001
        return self.t


def test_runtime_flies_on_a_full_disk_and_says_so(art, tmp_path, capsys):
    from circumnav_onboard.px4 import mavlink
    from circumnav_onboard.runtime import Runtime, RuntimeConfig

    log = tmp_path / "agent0.cnlog"
    cfg = RuntimeConfig.from_dict({
        "agent_id": 0, "artifacts": art.directory, "initial_positions": [[0.0, 0.0], [3.0, 0.0]],
        "mavlink": "udpin:127.0.0.1:0", "link": {"own_id": 0, "bind": "127.0.0.1:0", "hmac_key": None},
        "log": str(log), "collect_s": 0.0, "realtime_priority": None})
    t0 = 1000.0
    clock = FakeClock(t0)
    rt = Runtime(cfg, art=art, clock=clock)
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    ap.settimeout(2.0)
    keep = None
    try:
        hb = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        ap.sendto(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(hb), rt.px4.address)  # the autopilot
        setpoints = []

        def tick(k):
            clock.t = t0 + 0.1 * k
            rt._drain(clock(), k)
            rt._tick(k, t0 + 0.1 * k, 0.3)
            rt.ticks += 1
            setpoints.append(rt.px4.setpoints_sent)

        for k in range(5):
            tick(k)
        keep = _swap(rt.log._fd, "/dev/full")  # the disk fills
        for k in range(5, 15):
            tick(k)
        got = 0
        ap.settimeout(0.2)
        parser = mavlink.MAVLink(None)
        while True:
            try:
                data, _ = ap.recvfrom(4096)
            except socket.timeout:
                break
            got += sum(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in parser.parse_buffer(data) or [])
        st = rt.stats()
    finally:
        rt.stop()  # writes its last records into the full disk: flagged, not raised
        if keep is not None:
            os.close(keep)
        ap.close()
    assert np.all(np.diff(setpoints) >= 1) and setpoints[-1] >= 15  # a setpoint every tick, before and after
    assert got >= 15
    assert st["log_write_errors"] >= 1 and st["log_disabled_at_step"] == 5 and st["log"]["incomplete"]
    assert [e["event"] for e in st["events"]].count("log_write_failed") == 1 and st["ticks"] == 15
    err = capsys.readouterr().err
    assert err.count("write failed at tick 5") == 1
    lg = F.read_flight_log(log)
    ks = sorted({int(r.meta["k"]) for r in lg.records if r.kind in ("predict", "update")})
    assert ks == [0, 1, 2, 3, 4]  # the log holds the ticks before the disk filled, intact
