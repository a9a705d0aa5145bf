"""COMMAND_INT -> COMMAND_LONG parameters (sim_sitl.command_int)."""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl.command_int import INT32_MAX, params_of

M = mavlink2


def _cmd(frame, x, y, z=5.0):
    return M.MAVLink_command_int_message(1, 1, frame, M.MAV_CMD_DO_REPOSITION, 0, 0, -1.0, 1.0, 0.0, math.nan,
                                         x, y, z)


def test_global_frames_carry_degrees_e7():
    p = params_of(_cmd(M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 473977420, 85455940))
    assert p[:3] == (-1.0, 1.0, 0.0) and math.isnan(p[3])
    assert p[4:] == (47.397742, 8.545594, 5.0)


def test_local_frames_carry_metres_e4_and_mission_frame_the_value():
    assert params_of(_cmd(M.MAV_FRAME_LOCAL_NED, 12345, -20000))[4:6] == (1.2345, -2.0)
    assert params_of(_cmd(M.MAV_FRAME_MISSION, 20190226, 7))[4:6] == (20190226.0, 7.0)


def test_int32_max_is_unused():
    p = params_of(_cmd(M.MAV_FRAME_GLOBAL_INT, INT32_MAX, INT32_MAX))
    assert math.isnan(p[4]) and math.isnan(p[5])
