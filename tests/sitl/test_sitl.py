"""A short software-in-the-loop run (circumnav_jax.sitl.orchestration): three onboard runtimes (separate
processes) fly three PX4-like test vehicles; faults injected on the way; the flight logs
replayed bit for bit.

One real-time run of 16 s (about 45 s of wall time with the export, the runtimes' compile
and the start-up), shared by every test here. Faults (t since the formation start):
  agent 0: a NaN yaw fed to its step functions for 0.5 s at 2 s (non-finite step output), MAVLink telemetry
           discarded from 9 s to 12 s (stale telemetry; with persist_s = 2 s a persistent fault
           and a Hold request);
  agent 1: no setpoints from 3 s to 4.5 s (the vehicle's offboard-loss failsafe -> Land; the
           runtime then stops streaming, so the vehicle does not re-engage);
  agent 2: its process frozen (SIGSTOP) from 5 s to 7 s (a frozen neighbour), then it fails
           for good at 13 s (SIGKILL; the world stops its vehicle);
  at 6 s two forged neighbour packets (unsigned; signed with a wrong key) hit agent 0.
The formation bounds themselves are checked on the 60 s run (README), not here: with these
faults the swarm cannot hold the formation.
"""

import os
import sys

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from circumnav_jax.sitl.orchestration import run_sitl  # noqa: E402
from circumnav_onboard.flightlog import read_flight_log  # noqa: E402
from circumnav_onboard.replay import compare_variant, replay  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("sitl"))
    r = run_sitl(3, 16.0, fail_slot=2, fail_at_s=13.0, out_dir=out, settle_s=4.0,
                 test_faults={0: {"nan_step_input": [2.0, 2.5], "drop_telemetry": [9.0, 12.0]},
                              1: {"mute_setpoints": [3.0, 4.5]}},
                 freeze={2: [5.0, 7.0]}, failsafe={"persist_s": 2.0}, forge_at_s=6.0)
    return r, out


def events(r, agent, name):
    return [e for e in r["failsafe_events"] if e["agent"] == agent and e["event"] == name]


def test_runs_and_reports(run):
    r, out = run
    for k in ("radius_rms", "spacing_err_deg", "step_latency_p99_ms", "jitter_p99_ms", "failsafe_events"):
        assert k in r
    assert np.isfinite(r["radius_rms"]) and r["step_latency_p99_ms"] > 0 and r["jitter_p99_ms"] >= 0
    assert r["handshake"]["0"] in ("active", "handed_over") and r["agents"]["0"]["ticks"] >= 150
    for f in ("sitl.json", "sitl.png", "report.md", "truth.npz", "world.json"):
        assert os.path.exists(os.path.join(out, f)), f
    # the world saw the three vehicles switch to OFFBOARD and arm before the start
    ev = [e["text"] for e in r["world"]["vehicle_events"] if e["t_rel"] < 0]
    assert sum("-> OFFBOARD" in t for t in ev) == 3 and sum("armed in OFFBOARD" in t for t in ev) == 3


def test_non_finite_output_never_sent(run):
    r, _ = run
    e = events(r, 0, "non_finite")
    assert e and 1.9 < e[0]["t_rel"] < 2.7
    assert r["agents"]["0"]["counts"]["non_finite"] >= 3
    assert r["agents"]["0"]["setpoints_sent"] > 0
    assert r["agents"]["0"]["counts"]["tick_errors"] == 0


def test_killed_telemetry_holds_then_requests_hold(run):
    r, _ = run
    stale = events(r, 0, "telemetry_stale")
    assert stale and 9.0 < stale[0]["t_rel"] < 9.6  # older than 3 periods
    pf = events(r, 0, "persistent_fault")
    assert pf and 10.9 < pf[0]["t_rel"] < 11.8 and "Hold" in pf[0]["reason"]


def test_offboard_loss_in_the_vehicle(run):
    """Muted setpoints: the vehicle's failsafe (COM_OBL_RC_ACT = 4, set by the runtime) lands it
    COM_OF_LOSS_T = 1 s after the last setpoint; the runtime sees it, stops streaming for good,
    so the vehicle never re-enters OFFBOARD by itself (as PX4 would if setpoints came back)."""
    r, _ = run
    lost = [e for e in r["world"]["vehicle_events"] if e["agent"] == 1 and "offboard loss" in e["text"]
            and "Land" in e["text"] and 3.5 < e["t_rel"] < 4.5]
    assert lost, r["world"]["vehicle_events"]
    e = events(r, 1, "offboard_lost")
    assert e and e[0]["t_rel"] > lost[0]["t_rel"] - 0.05
    stopped = events(r, 1, "setpoints_stopped")
    assert stopped and stopped[0]["t_rel"] >= e[0]["t_rel"]
    assert not any(ev["agent"] == 1 and "resumed" in ev["text"] for ev in r["world"]["vehicle_events"])


def test_frozen_neighbour_dropped_and_back(run):
    r, _ = run
    for a in (0, 1):
        lost = [e for e in events(r, a, "neighbour_lost") if "agent 2" in e["reason"]]
        back = [e for e in events(r, a, "neighbour_back") if "agent 2" in e["reason"]]
        assert lost and 5.9 < lost[0]["t_rel"] < 6.5
        assert back and 6.9 < back[0]["t_rel"] < 7.6


def test_forged_packets_rejected(run):
    r, _ = run
    d = r["agents"]["0"]["link_dropped"]
    assert d.get("auth_mode", 0) >= 1 and d.get("hmac", 0) >= 1


def test_clean_stop_on_sigterm(run):
    r, _ = run
    for a in (0, 1):
        assert r["agents"][str(a)]["stop_reason"] == "SIGTERM"
        assert events(r, a, "stop")


def test_replay_reproduces_the_logs_bit_for_bit(run):
    r, out = run
    for a in (0, 1, 2):  # agent 2 was killed mid-flight: its log ends in a possibly torn record
        log = os.path.join(out, f"agent{a}.cnlog")
        res = replay(log)
        assert res["identical"], res["first_mismatches"]
        assert res["calls"]["predict"] >= 100 and res["calls"]["update"] >= 100 and res["calls"]["init"] == 1
    lg = read_flight_log(os.path.join(out, "agent0.cnlog"))
    assert any(rec.kind == "event" and rec.meta["event"] == "non_finite" for rec in lg.records)


def test_replay_detects_an_altered_output(run, tmp_path):
    _, out = run
    from circumnav_onboard.flightlog import FlightLogWriter

    lg = read_flight_log(os.path.join(out, "agent1.cnlog"))
    path = str(tmp_path / "altered.cnlog")
    target = [i for i, rec in enumerate(lg.records) if rec.kind == "update"][50]
    with FlightLogWriter(path, lg.header) as w:
        for i, rec in enumerate(lg.records):
            arrays = dict(rec.arrays)
            if i == target:
                arrays["out.f64"] = arrays["out.f64"].copy()
                arrays["out.f64"][0] = np.nextafter(arrays["out.f64"][0], np.inf)  # one ulp
            w.write(rec.kind, arrays, rec.meta)
    res = replay(path)
    assert not res["identical"] and res["mismatches"] == 1


def test_replay_with_another_filter(run, tmp_path):
    _, out = run
    from circumnav_jax.agent.export import export_agent
    from circumnav_jax.sim.closed_loop import default_closed_loop_params
    from circumnav_jax.sim.scenario import default_params

    var = str(tmp_path / "kf")
    export_agent(var, 3, default_params(), default_closed_loop_params(3), rel_filter="classical_kf")
    v = compare_variant(os.path.join(out, "agent0.cnlog"), var)
    assert v["steps"] >= 100 and v["variant_filters"][0] == "classical_kf"
    assert np.isfinite(v["u_rms_diff"]) and v["u_rms_diff"] > 0
