"""The SET_POSITION_TARGET_LOCAL_NED type masks (bit set = field ignored) that
:meth:`.px4_link.Px4Link.send_setpoint` uses, per axis, and :func:`type_mask_for`.

Why these per-axis masks are safe on PX4: see :mod:`.px4`.
"""

from __future__ import annotations

from .mavlink_io import mavlink

__all__ = [
    "TYPE_MASK_VEL_ACC_XY_POS_Z", "TYPE_MASK_VEL_ACC_XY_VEL_Z", "TYPE_MASK_VEL_XY_POS_Z_NO_ACC",
    "TYPE_MASK_VEL_XY_VEL_Z_NO_ACC", "TYPE_MASK_YAW_IGNORE", "type_mask_for",
]

# -- type masks (bit set = field ignored) ---------------------------------------------------
_X, _Y, _Z = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE,
              mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_VZ = mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
_AX, _AY, _AZ = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE, mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE,
                 mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
TYPE_MASK_YAW_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
_YAW_RATE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

#: vx, vy + afx, afy feed-forward, z position, yaw angle (2339); add TYPE_MASK_YAW_IGNORE
#: when no yaw is commanded.
TYPE_MASK_VEL_ACC_XY_POS_Z = _X | _Y | _VZ | _AZ | _YAW_RATE
#: vx, vy + afx, afy feed-forward, vz, yaw angle (2311).
TYPE_MASK_VEL_ACC_XY_VEL_Z = _X | _Y | _Z | _AZ | _YAW_RATE
#: as above without the acceleration feed-forward.
TYPE_MASK_VEL_XY_POS_Z_NO_ACC = TYPE_MASK_VEL_ACC_XY_POS_Z | _AX | _AY
TYPE_MASK_VEL_XY_VEL_Z_NO_ACC = TYPE_MASK_VEL_ACC_XY_VEL_Z | _AX | _AY


def type_mask_for(*, z_position: bool, acceleration: bool, yaw: bool, xy_position: bool = False) -> int:
    """The type_mask :meth:`Px4Link.send_setpoint` uses for this combination (``xy_position``:
    the x, y positions used too, e.g. holding the launch point before the formation starts)."""
    if z_position:
        m = TYPE_MASK_VEL_ACC_XY_POS_Z if acceleration else TYPE_MASK_VEL_XY_POS_Z_NO_ACC
    else:
        m = TYPE_MASK_VEL_ACC_XY_VEL_Z if acceleration else TYPE_MASK_VEL_XY_VEL_Z_NO_ACC
    if xy_position:
        m &= ~(_X | _Y)
    return m if yaw else m | TYPE_MASK_YAW_IGNORE
