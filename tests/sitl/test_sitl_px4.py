"""The onboard runtime against the real PX4 flight stack (PX4 SITL with SIH, ../shared/px4-sitl),
and the same short scenario against the test vehicle, compared event by event.

Scenario (both autopilots): 2 agents, 16 s of formation flight, agent 1's runtime killed
(SIGKILL) at 4 s (PX4's land detector needs several seconds on the ground before it disarms); the vehicle flies on under its autopilot's offboard-loss failsafe (the
runtime set COM_OBL_RC_ACT = 4: Land). The test vehicle is given a global position
(``global_position``), as SIH has a simulated GPS, so that Hold is available to both.

With CI=true a missing PX4 is a failure, not a skip: CI always has ../shared.
"""

import os
import sys

_ONBOARD = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "onboard")
if _ONBOARD not in sys.path:
    sys.path.insert(0, _ONBOARD)  # the main test environment does not install circumnav-onboard

import pytest  # noqa: E402

from circumnav_jax.sitl.orchestration import run_sitl  # noqa: E402
from circumnav_jax.sitl.px4_sitl import Px4NotFound, find_px4  # noqa: E402

SCENARIO = dict(n_agents=2, duration_s=16.0, fail_slot=1, fail_at_s=4.0, settle_s=3.0)


_SHARED = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))),
                       "shared", "px4-sitl")  # ../shared/px4-sitl beside this checkout


def _px4_or_skip():
    try:
        if not os.environ.get("CIRCUMNAV_PX4") and os.path.isdir(_SHARED):
            return find_px4(_SHARED)
        return find_px4()
    except Px4NotFound as e:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true but no PX4 SITL: {e}")
        pytest.skip(str(e))


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    px4 = _px4_or_skip()
    out_px4 = str(tmp_path_factory.mktemp("sitl_px4"))
    out_test = str(tmp_path_factory.mktemp("sitl_test"))
    r_px4 = run_sitl(**SCENARIO, out_dir=out_px4, autopilot="px4", px4_path=px4)
    r_test = run_sitl(**SCENARIO, out_dir=out_test, autopilot="test", failure="runtime",
                      vehicle={"global_position": True})
    return r_px4, r_test


def _sequence(r, agent):
    """The vehicle's modes as the world saw them (collapsed), and the runtime's handshake milestones."""
    modes = []
    for e in r["world"]["events"]:
        if e["agent"] == agent and e["text"].startswith("mode ") and not e["text"].startswith("mode None"):
            m = e["text"]
            if not modes or modes[-1] != m:
                modes.append(m)
    return modes


def test_px4_flies_and_its_failsafe_lands_the_failed_vehicle(both):
    r, _ = both
    assert r["autopilot"] == "px4" and len(r["px4_instances"]) == 2
    # both runtimes set PX4's parameters, armed, took off and flew: the handshake became active
    assert all(s is not None and s > 0 for s in r["handshake_seconds"].values()), r["handshake_seconds"]
    assert r["handshake"]["0"] in ("active", "handed_over")  # handed over: Hold at the end
    # the failed vehicle: PX4's failsafe took it down in LAND, never falling, and disarmed it
    fv = r["failed_vehicle"]
    assert r["failed_agent_mode"] == "LAND", fv
    assert r["failed_agent_controlled"] is True, fv
    assert fv["max_descent_m_s"] < 2.0 and fv["alt_at_failure_m"] > 1.0, fv
    # the survivor flew in OFFBOARD, armed
    seq = _sequence(r, 0)
    assert "mode OFFBOARD armed True" in seq, seq


def test_same_scenario_same_events_on_px4_and_the_test_vehicle(both):
    """The events that matter (the modes entered, armed, the failsafe action, the disarm) come
    in the same order from real PX4 and from the test vehicle. After its failsafe landing and
    disarm PX4 shows OFFBOARD again (its failsafe cleared, the intended mode restored), the
    test vehicle stays in LAND: the sequences are compared up to the disarm."""
    r_px4, r_test = both

    def until_disarm(seq):
        for i, m in enumerate(seq):
            if m.endswith("armed False") and i > 0 and seq[i - 1].endswith("armed True"):
                return seq[:i] + ["disarmed"]
        return seq

    for agent in (0, 1):
        a, b = until_disarm(_sequence(r_px4, agent)), until_disarm(_sequence(r_test, agent))
        assert a == b, (agent, a, b)
    # the failed agent's sequence is the failsafe story: OFFBOARD armed -> LAND armed -> disarmed
    seq = until_disarm(_sequence(r_px4, 1))
    i = seq.index("mode OFFBOARD armed True")
    assert seq[i + 1:] == ["mode LAND armed True", "disarmed"], seq
    assert r_test["failed_agent_mode"] == "LAND" and r_test["failed_agent_controlled"] is True
