"""The onboard runtime's per-agent logic (circumnav_onboard.runtime.AgentCore) with its
failsafes, driven deterministically in-process: three agents exchanging their messages
directly, hovering at fixed positions about a still target, time given by the test."""

import math
import os
import sys

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from circumnav_jax.agent.export import export_agent  # noqa: E402
from circumnav_jax.sim.closed_loop import default_closed_loop_params  # noqa: E402
from circumnav_jax.sim.scenario import default_params  # noqa: E402
from circumnav_onboard.artifacts import load_artifacts  # noqa: E402
from circumnav_onboard.runtime import FORMATION, HOLD, SEARCH, AgentCore, FailsafeConfig, RuntimeConfig  # noqa: E402

N = 3
DT = 0.1
TARGET = np.array([10.0, 0.0])


@pytest.fixture(scope="module")
def art(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("art"))
    export_agent(d, N, default_params(), default_closed_loop_params(N))
    return load_artifacts(d, warm_up=2)


class Swarm:
    """Three AgentCores; agent i hovers at pos[i]; ranges and detections are exact."""

    def __init__(self, art, fs=None):
        ang = np.array([0.5, 2.6, 4.7])
        self.pos = TARGET + 3.0 * np.stack([np.cos(ang), np.sin(ang)], -1)
        self.psi = np.arctan2(TARGET[1] - self.pos[:, 1], TARGET[0] - self.pos[:, 0])
        self.cores = [AgentCore(art, i, self.pos, fs or FailsafeConfig()) for i in range(N)]
        self.t = 0.0
        self.k = 0
        for i, c in enumerate(self.cores):
            c.add_detection(True, self.pos[i] - TARGET, [0.01, 0.0, 0.01], 0.0)
            c.initialise(0.0, np.r_[self.pos[i], 2.0], float(self.psi[i]))

    def tick(self, ranges=(True, True, True), see=(True, True, True), fresh=(True, True, True), psi_nan=()):
        self.t += DT
        k, t = self.k, self.t
        for i, c in enumerate(self.cores):
            if ranges[i]:
                for j in c.nbr:
                    for _ in range(20):
                        c.add_range(j, float(np.linalg.norm(self.pos[i] - self.pos[j])), t)
            if see[i]:
                c.add_detection(True, self.pos[i] - TARGET, [0.01, 0.0, 0.01], t)
        wires = []
        for i, c in enumerate(self.cores):
            psi = float("nan") if i in psi_nan else float(self.psi[i])
            wires.append(c.phase_a(k, t, np.r_[self.pos[i], 2.0], psi, fresh[i]))
        for i, c in enumerate(self.cores):
            for j, w in enumerate(wires):
                if j != i:
                    c.add_message(j, w, k)
        cmds = [c.phase_b(k, t, fresh[i], fresh[i] and i not in psi_nan) for i, c in enumerate(self.cores)]
        self.k += 1
        return cmds


def names(core):
    return [e["event"] for e in core.events]


def test_normal_operation_flies_the_formation(art):
    s = Swarm(art)
    for _ in range(30):
        cmds = s.tick()
    assert all(c.mode == FORMATION for c in cmds)
    assert all(np.all(np.isfinite(c.u)) and np.linalg.norm(c.u) > 0 for c in cmds)
    for c in s.cores:
        assert c.events == [] and c.counts["received"] == 2 * 30 and c.counts["non_finite"] == 0
        assert c.counts["uwb_samples"] == 40 * 30


def test_uwb_lost_predicts_then_holds(art):
    s = Swarm(art, FailsafeConfig(uwb_timeout_s=1.0))
    s.tick()
    modes = []
    for _ in range(15):  # agent 0 gets no ranges for 1.5 s
        cmds = s.tick(ranges=(False, True, True))
        modes.append(cmds[0].mode)
    assert modes[:9] == [FORMATION] * 9  # within the timeout: filters predict, formation continues
    assert modes[-1] == HOLD and "uwb_lost" in names(s.cores[0])
    assert np.all(np.isnan(s.cores[0]._pending[2]))  # d = NaN: no range this period
    cmds = s.tick()
    assert cmds[0].mode == FORMATION and "uwb_lost_cleared" in names(s.cores[0])


def test_no_target_from_anyone_searches(art):
    fs = FailsafeConfig(target_timeout_s=1.0, search_yaw_rate=0.5)
    s = Swarm(art, fs)
    for _ in range(5):  # only agent 2 sees the target: the others are informed through its messages
        cmds = s.tick(see=(False, False, True))
    assert [c.mode for c in cmds] == [FORMATION] * 3
    for _ in range(12):  # nobody sees it
        cmds = s.tick(see=(False, False, False))
    assert [c.mode for c in cmds] == [SEARCH] * 3
    for i, c in enumerate(cmds):
        assert np.all(c.u == 0)
        assert math.isclose(c.psi_sp, s.psi[i] + 0.5 * DT)  # turning to search
        assert "no_target" in names(s.cores[i])


def test_non_finite_output_never_flown(art):
    s = Swarm(art)
    for _ in range(3):
        s.tick()
    before = s.cores[1].state_f.copy()
    cmds = s.tick(psi_nan=(1,))  # a corrupted attitude: the yaw command is NaN
    c = cmds[1]
    assert c.mode == HOLD and c.reason == "non_finite" and np.all(c.u == 0) and math.isfinite(c.psi_sp)
    assert s.cores[1].counts["non_finite"] == 1 and "non_finite" in names(s.cores[1])
    changed = np.flatnonzero(s.cores[1].state_f != before)  # step discarded: only the flown u zeroed
    assert set(changed) <= set(s.cores[1]._u_idx)
    cmds = s.tick()
    assert cmds[1].mode == FORMATION and "non_finite_cleared" in names(s.cores[1])


def test_stale_telemetry_holds_and_persists(art):
    s = Swarm(art, FailsafeConfig(persist_s=0.45))
    s.tick()
    for n in range(8):
        cmds = s.tick(fresh=(True, False, True))
        assert cmds[1].mode == HOLD and cmds[1].reason == "telemetry_stale"
        assert s.cores[1].persistent_fault(s.t) == (n >= 5)
    assert "telemetry_stale" in names(s.cores[1])
    assert cmds[0].mode == FORMATION


def test_frozen_neighbour_leaves_the_live_count(art):
    s = Swarm(art)
    for _ in range(5):
        s.tick()
    cores = s.cores
    n_live = []
    for _ in range(15):  # agent 2 falls silent: its messages stop reaching 0 and 1
        s.t += DT
        k, t = s.k, s.t
        wires = [c.phase_a(k, t, np.r_[s.pos[i], 2.0], float(s.psi[i]), True) for i, c in enumerate(cores[:2])]
        for i in range(2):
            cores[i].add_message(1 - i, wires[1 - i], k)
            for j in cores[i].nbr:
                for _ in range(20):
                    cores[i].add_range(j, float(np.linalg.norm(s.pos[i] - s.pos[j])), t)
            cores[i].add_detection(True, s.pos[i] - TARGET, [0.01, 0.0, 0.01], t)
        for i in range(2):
            cores[i].phase_b(k, t, True, True)
        n_live.append(int(cores[0].art.update.out["n_live"]))
        s.k += 1
    assert n_live[0] == 3 and n_live[-1] == 2  # the 1 s timeout re-derives N (and G) as in the simulator


def test_late_message_counts_as_lost(art):
    s = Swarm(art)
    s.tick()
    c = s.cores[0]
    wire = {"step": 0.0, "msg_f64": np.zeros(c.Ff), "finite": np.ones(c.Ff), "msg_i32": np.zeros(c.Fi)}
    c.add_message(1, wire, current_tick=1)
    assert c.counts["messages_late"] == 1 and 0 not in c.messages


def test_bad_configs_rejected(art, tmp_path):
    with pytest.raises(ValueError, match="unknown keys"):
        RuntimeConfig.from_dict({"agent_id": 0, "artifacts": "x", "initial_positions": [], "bogus": 1})
    with pytest.raises(ValueError, match="required"):
        RuntimeConfig.from_dict({"agent_id": 0})
    with pytest.raises(ValueError, match="test_faults"):
        RuntimeConfig.from_dict({"agent_id": 0, "artifacts": "x", "initial_positions": [], "test_faults": {"x": 1}})
    with pytest.raises(ValueError, match="initial_positions"):
        AgentCore(art, 0, [[0, 0]])
    with pytest.raises(ValueError, match="agent_id"):
        AgentCore(art, 3, np.zeros((3, 2)))


def test_runtime_turns_pixel_detections_into_q(art, tmp_path):
    """With the config key ``detections`` the runtime receives the detector's messages itself and
    converts fresh ones with the exported ``detect`` function at the current yaw; an unsure one
    and a stale one (5 s old) are rejected. The drain is given its time (``now`` = the fresh
    detection's stamp + 0.01 s), so freshness does not depend on how long delivery takes."""
    import socket
    import time

    from circumnav_jax.estimation import detection_input as di
    from circumnav_onboard import detection as D
    from circumnav_onboard.runtime import Runtime

    cfg = RuntimeConfig.from_dict({
        "agent_id": 0, "artifacts": art.directory, "initial_positions": np.zeros((3, 2)).tolist(),
        "mavlink": "udpin:127.0.0.1:0", "link": {"own_id": 0, "bind": "127.0.0.1:0", "hmac_key": None},
        "detections": {"bind": "127.0.0.1:0", "camera_id": 0, "max_age_s": 0.5, "min_confidence": 0.5},
        "realtime_priority": None})
    rt = Runtime(cfg, art=art)
    try:
        rt.px4.telemetry.psi_enu = 0.7
        now = time.time()
        fresh = D.Detection(430.0, 260.0, 4.0, 0.9, now)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(D.encode_binary(fresh._replace(confidence=0.2)), rt.detections.address)  # too unsure
            s.sendto(D.encode_binary(fresh._replace(timestamp_s=now - 5.0)), rt.detections.address)  # stale
            s.sendto(D.encode_binary(fresh), rt.detections.address)
        deadline = time.monotonic() + 60.0  # only a hang reaches it: loopback delivers at once
        while rt.core.det is None and time.monotonic() < deadline:
            rt._drain(now + 0.01, 0)
            time.sleep(0.001)
        t, visible, q, R = rt.core.det
        assert visible and t == now and rt.core.counts["detections_rejected"] == 2
        np.testing.assert_allclose(q, di.detection_to_q_i0(fresh, 0.7, now), rtol=1e-12)
        assert R[0] > 0 and R[1] == 0 and R[2] == R[0]
    finally:
        rt.stop()


def test_example_config_parses_and_its_placeholder_key_is_refused():
    import json

    from circumnav_onboard import link as L

    path = os.path.join(_ONBOARD, "runtime_example.json")
    cfg = RuntimeConfig.from_dict(json.load(open(path)))
    assert cfg.agent_id == 0 and cfg.uwb_serial["module_id"] == 1 and cfg.detections["camera_id"] == 0
    assert cfg.failsafe.persist_s == 5.0
    with pytest.raises(ValueError, match="placeholder"):
        L.link_from_config(cfg.link)
