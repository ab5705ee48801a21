"""The runtime's configuration: :class:`RuntimeConfig` (the JSON config file, validated by
:meth:`RuntimeConfig.from_dict`), its :class:`FailsafeConfig` thresholds and the test-fault
hooks (:data:`FAULT_HOOKS`). The failsafes themselves are described in :mod:`.runtime`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["FailsafeConfig", "RuntimeConfig", "FAULT_HOOKS"]


@dataclass
class FailsafeConfig:
    stale_periods: float = 3.0
    uwb_timeout_s: float = 2.0
    target_timeout_s: float = 3.0
    persist_s: float = 5.0
    search_yaw_rate: float = 0.5
    detection_max_age_s: float = 0.15


@dataclass
class RuntimeConfig:
    agent_id: int
    artifacts: str
    initial_positions: list  # (N, 2) surveyed ENU launch positions of every agent (m)
    mavlink: str = "udpin:127.0.0.1:14540"
    link: dict = field(default_factory=dict)  # circumnav_onboard.link.link_from_config keys
    feed_bind: str = "127.0.0.1:0"
    # this agent's LinkTrack on a serial port: {"port": "/dev/ttyUSB0", "baudrate": 921600,
    # "module_id": 1, "agents": {"2": 1, "3": 2}} (LinkTrack id -> agent id); None: ranges
    # come on the sensor feed only (the SITL)
    uwb_serial: dict | None = None
    # the detector's messages (circumnav_onboard.detection, binary or JSON over UDP), turned
    # into q_i0 by the exported ``detect`` function with the current yaw: {"bind":
    # "127.0.0.1:14700", "camera_id": 0, "max_age_s": 0.2, "min_confidence": 0.5}; None:
    # q_i0 comes on the sensor feed (the SITL)
    detections: dict | None = None
    t0: float | None = None
    duration_s: float | None = None
    # before t0: parameters, setpoint stream, OFFBOARD, arming and the takeoff (PX4: 1 s spool-up,
    # a 3 s ramp, then the climb) must fit in here; the formation's commands wait for all of it
    preflight_s: float = 10.0
    collect_s: float = 0.03
    altitude_m: float = 2.0
    log: str | None = None
    stats: str | None = None
    failsafe: FailsafeConfig = field(default_factory=FailsafeConfig)
    test_faults: dict = field(default_factory=dict)  # test hooks, documented in FAULT_HOOKS
    # the heading to take before t0 (ENU rad, e.g. toward the target as the launch layout was
    # surveyed); None: PX4 holds whatever heading the vehicle has (a yaw-ignored setpoint)
    launch_yaw: float | None = None
    vehicle_sysid: int | None = None  # the autopilot's MAVLink system id (None: agent_id + 1)
    px4_params: bool = True  # set and confirm circumnav_onboard.px4_params.REQUIRED_PARAMS before OFFBOARD
    # more PX4 parameters to set and confirm the same way, {name: value} (an int is INT32, a
    # float REAL32): the vehicle's own tuning, e.g. {"MPC_XY_VEL_P_ACC": 4.0} in the PX4 SITL
    px4_params_extra: dict = field(default_factory=dict)
    realtime_priority: int | None = 10  # SCHED_FIFO priority of the loop (None: the default scheduler)
    allow_placeholder_key: bool = False

    @classmethod
    def from_dict(cls, d: dict) -> "RuntimeConfig":
        d = {k: v for k, v in d.items() if not k.startswith("_")}
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"runtime config: unknown keys {unknown} (known: {sorted(known)})")
        for req in ("agent_id", "artifacts", "initial_positions"):
            if req not in d:
                raise ValueError(f"runtime config: {req!r} is required")
        fs = d.pop("failsafe", {}) or {}
        bad = sorted(set(fs) - set(FailsafeConfig.__dataclass_fields__))
        if bad:
            raise ValueError(f"runtime config: unknown failsafe keys {bad}")
        badf = sorted(set(d.get("test_faults", {})) - set(FAULT_HOOKS))
        if badf:
            raise ValueError(f"runtime config: unknown test_faults {badf} (known: {sorted(FAULT_HOOKS)})")
        extra = d.get("px4_params_extra", {}) or {}
        bad = sorted(k for k, v in extra.items() if not isinstance(k, str) or len(k) > 16
                     or isinstance(v, bool) or not isinstance(v, (int, float)))
        if bad:
            raise ValueError(f"runtime config: px4_params_extra needs names of <= 16 characters and numbers, bad: {bad}")
        return cls(failsafe=FailsafeConfig(**fs), **d)


FAULT_HOOKS = {
    "nan_step_input": "[t_from, t_to] seconds after t0: the yaw fed to the step functions is NaN (a corrupted "
                      "value past the input checks: the step's output is non-finite)",
    "drop_telemetry": "[t_from, t_to]: every MAVLink message from the vehicle is discarded (telemetry lost)",
    "mute_setpoints": "[t_from, t_to]: no setpoints are sent (the vehicle's offboard-loss failsafe fires)",
}
