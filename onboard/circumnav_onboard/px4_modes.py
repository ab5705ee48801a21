"""PX4's custom modes (main and AUTO sub modes, their HEARTBEAT encoding and names) and the
other PX4 protocol constants the link uses (force-arm magic, the setpoint-stream gap).

Pure Python (no pymavlink); the tables are described in :mod:`.px4`.
"""

from __future__ import annotations

__all__ = [
    "encode_custom_mode", "decode_custom_mode", "mode_name",
    "PX4_MAIN_MODE_MANUAL", "PX4_MAIN_MODE_ALTCTL", "PX4_MAIN_MODE_POSCTL", "PX4_MAIN_MODE_AUTO",
    "PX4_MAIN_MODE_ACRO", "PX4_MAIN_MODE_OFFBOARD", "PX4_MAIN_MODE_STABILIZED",
    "PX4_AUTO_SUB_READY", "PX4_AUTO_SUB_TAKEOFF", "PX4_AUTO_SUB_LOITER", "PX4_AUTO_SUB_MISSION",
    "PX4_AUTO_SUB_RTL", "PX4_AUTO_SUB_LAND", "ARM_FORCE_MAGIC", "STREAM_GAP_S",
]

# -- PX4 custom modes (src/modules/commander/px4_custom_mode.h) ---------------------------
PX4_MAIN_MODE_MANUAL = 1
PX4_MAIN_MODE_ALTCTL = 2
PX4_MAIN_MODE_POSCTL = 3
PX4_MAIN_MODE_AUTO = 4
PX4_MAIN_MODE_ACRO = 5
PX4_MAIN_MODE_OFFBOARD = 6
PX4_MAIN_MODE_STABILIZED = 7

PX4_AUTO_SUB_READY = 1
PX4_AUTO_SUB_TAKEOFF = 2
PX4_AUTO_SUB_LOITER = 3  # "Hold"
PX4_AUTO_SUB_MISSION = 4
PX4_AUTO_SUB_RTL = 5
PX4_AUTO_SUB_LAND = 6

_MAIN_NAMES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
_AUTO_NAMES = {1: "READY", 2: "TAKEOFF", 3: "HOLD", 4: "MISSION", 5: "RTL", 6: "LAND"}

ARM_FORCE_MAGIC = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param2: force (skip checks)
STREAM_GAP_S = 0.5  # a setpoint gap longer than this restarts the stream (PX4 needs >= 2 Hz)


# -- custom mode ------------------------------------------------------------------------------
def encode_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: (main << 16) | (sub << 24)."""
    return ((int(main) & 0xFF) << 16) | ((int(sub) & 0xFF) << 24)


def decode_custom_mode(cm: int) -> tuple[int, int]:
    """(main, sub) from PX4's HEARTBEAT custom_mode."""
    cm = int(cm) & 0xFFFFFFFF
    return (cm >> 16) & 0xFF, (cm >> 24) & 0xFF


def mode_name(main: int | None, sub: int | None = 0) -> str:
    """A readable name: "OFFBOARD", "HOLD" (AUTO/LOITER), "LAND", "POSCTL", ...; "UNKNOWN"."""
    if main == PX4_MAIN_MODE_AUTO:
        return _AUTO_NAMES.get(sub, f"AUTO_{sub}")
    return _MAIN_NAMES.get(main, "UNKNOWN" if main is None else f"MODE_{main}")
