"""circumnav_jax.sitl.scoring.failed_vehicle_summary: what the failed vehicle's autopilot did,
from the world's 10 Hz track. Each case could fail: a fall, a crash, a drift are not "controlled"."""

import numpy as np

from circumnav_jax.sitl.scoring import failed_vehicle_summary


def _track(up, mode, armed, dt=0.1):
    up = np.asarray(up, float)
    return {"t": list(np.arange(up.size) * dt), "up": list(up), "v_up": list(np.gradient(up, dt)),
            "mode": list(mode), "armed": list(armed)}


def test_failsafe_landing_is_controlled():
    up = np.r_[np.full(20, 2.0), np.linspace(2.0, 0.0, 30), np.zeros(40)]  # 0.67 m/s down
    mode = ["OFFBOARD"] * 25 + ["LAND"] * 55 + ["OFFBOARD"] * 10  # PX4: OFFBOARD again once disarmed
    armed = [True] * 70 + [False] * 20
    s = failed_vehicle_summary(_track(up, mode, armed), fail_at_s=2.0)
    assert s["failsafe_mode"] == "LAND" and s["mode"] == "OFFBOARD" and s["controlled"], s
    assert s["came_down"] and s["disarmed"] and 0.5 < s["max_descent_m_s"] < 0.8, s


def test_a_fall_is_not_controlled():
    up = np.r_[np.full(20, 2.0), np.linspace(2.0, 0.0, 6), np.zeros(20)]  # 3.3 m/s down
    s = failed_vehicle_summary(_track(up, ["LAND"] * up.size, [True] * up.size), fail_at_s=2.0)
    assert not s["controlled"] and s["max_descent_m_s"] > 2.0, s


def test_hold_is_controlled_and_a_sinking_position_mode_is_not():
    up = np.full(60, 2.0)
    held = failed_vehicle_summary(_track(up, ["OFFBOARD"] * 25 + ["HOLD"] * 35, [True] * 60), fail_at_s=2.0)
    assert held["controlled"] and held["failsafe_mode"] == "HOLD", held
    sink = np.r_[np.full(25, 2.0), np.linspace(2.0, 0.3, 35)]  # POSCTL without RC: loses altitude
    pos = failed_vehicle_summary(_track(sink, ["OFFBOARD"] * 25 + ["POSCTL"] * 35, [True] * 60), fail_at_s=2.0)
    assert not pos["controlled"] and pos["failsafe_mode"] == "POSCTL", pos


def test_a_crashed_test_vehicle_has_no_mode():
    s = failed_vehicle_summary(_track(np.full(30, 2.0), [None] * 30, [False] * 30), fail_at_s=1.0)
    assert s["mode"] is None and not s["controlled"]
    assert failed_vehicle_summary(_track([2.0] * 5, ["OFFBOARD"] * 5, [True] * 5), fail_at_s=9.0)["controlled"] is False
