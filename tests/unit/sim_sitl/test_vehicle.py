"""The flight stack's setpoint path and vertical channel (sim_sitl.vehicle), no server."""

from __future__ import annotations

import pytest

from sim_sitl.setpoints import Pose, Setpoint
from sim_sitl.vehicle import AIR, FIXED_PARAMS, MIN_AGL_M, Vehicle
from uavbridge.mavlink import protocol as P


def _flying(personality: str = P.PX4) -> Vehicle:
    v = Vehicle(1, personality, (0.0, 0.0))
    v.armed, v.phase, v.down_m, v.mode = True, AIR, -10.0, P.OFFBOARD_MODE[personality]
    return v


@pytest.mark.parametrize("personality", [P.PX4, P.ARDUPILOT])
def test_position_setpoint_flies_a_clipped_velocity_and_vz(personality):
    v = _flying(personality)
    v.setpoint = Setpoint((0.0, 0.0), False, None, None, 0, pos_ned_m=(1000.0, 0.0), down_m=-10.5)
    vel, wr, vz = v.flown(Pose(0.0, 0.0, -10.0, 0.0))
    max_xy = v.params["MPC_XY_VEL_MAX"] if personality == P.PX4 else v.params["WPNAV_SPEED"] / 100.0
    assert vel.tolist() == pytest.approx([max_xy, 0.0]) and wr is None and vz == pytest.approx(-0.5)
    v.mode = P.HOLD_MODE[personality]
    assert v.flown(Pose(0.0, 0.0, -10.0, 0.0))[0].tolist() == [0.0, 0.0]  # not flown outside OFFBOARD/GUIDED


def test_vertical_channel_follows_vz_and_stops_above_ground():
    v = _flying()
    v.vertical_step(0.1, 3.0, 1.5, 0.1, -2.0)
    assert v.down_m == pytest.approx(-10.2)
    assert v.vz_flown_m_s == pytest.approx(-2.0)  # what telemetry reports as vz (down +)
    v.vertical_step(0.1, 3.0, 1.5, 0.2, None)
    assert v.down_m == pytest.approx(-10.2)  # None: altitude held
    assert v.vz_flown_m_s == 0.0
    for _ in range(200):
        v.vertical_step(0.1, 3.0, 1.5, 0.3, 1.5)
    assert v.down_m == -MIN_AGL_M and v.phase == AIR and v.armed
    assert v.vz_flown_m_s == 0.0  # stopped above the ground: no vertical speed left


def test_fence_parameters_are_read_only():
    for personality in (P.PX4, P.ARDUPILOT):
        v = Vehicle(1, personality, (0.0, 0.0))
        for name in FIXED_PARAMS:
            if name in v.params:
                old = v.params[name]
                assert not v.set_param(name, old + 1.0) and v.params[name] == old
                assert v.set_param(name, old)
    v = Vehicle(1, P.PX4, (0.0, 0.0))
    assert v.set_param("MPC_XY_P", 0.5) and v.limits().kp_xy == 0.5
