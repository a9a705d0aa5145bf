"""COMMAND_INT -> the seven COMMAND_LONG parameters, so both reach the same handler.

x / y (int32) are param5 / param6 (MAVLink COMMAND_INT): in a global frame degrees × 10⁷
(DO_REPOSITION, NAV_TAKEOFF's latitude/longitude...), in a local frame metres × 10⁴, in
MAV_FRAME_MISSION (commands without a position) the value as is; INT32_MAX means unused
(NaN). z (float) is param7. Pure."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

INT32_MAX = 2**31 - 1
GLOBAL_FRAMES = (mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink2.MAV_FRAME_GLOBAL_INT,
                 mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT,
                 mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT)
LOCAL_FRAMES = (mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_OFFSET_NED, mavlink2.MAV_FRAME_BODY_NED,
                mavlink2.MAV_FRAME_BODY_OFFSET_NED, mavlink2.MAV_FRAME_LOCAL_ENU, mavlink2.MAV_FRAME_BODY_FRD,
                mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_LOCAL_FLU)


def _scaled(v: int, frame: int) -> float:
    if v == INT32_MAX:
        return float("nan")
    if frame in GLOBAL_FRAMES:
        return v / 1e7
    if frame in LOCAL_FRAMES:
        return v / 1e4
    return float(v)


def params_of(m) -> tuple[float, ...]:
    """(param1..param7) of COMMAND_INT ``m``, as COMMAND_LONG would carry them."""
    frame = int(m.frame)
    return (m.param1, m.param2, m.param3, m.param4, _scaled(int(m.x), frame), _scaled(int(m.y), frame), m.z)
