"""The flight stack's setpoint path and vertical channel (sim_sitl.vehicle), no server."""

from __future__ import annotations

import pytest

from sim_sitl.setpoints import Pose, Setpoint
from sim_sitl.vehicle import ACCEPTED, AIR, DENIED, FIXED_PARAMS, MIN_AGL_M, Vehicle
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


def test_reposition_target_survives_a_refused_mode_change_and_guided_holds_a_position():
    """PX4: DO_REPOSITION's target is flown in Hold and kept by a refused mode request (RTL
    is not flown here); an accepted mode change drops it. ArduPilot: a position-only GUIDED
    target outlives GUID_TIMEOUT; a velocity target does not."""
    v = _flying()
    v.mode = "hold"
    target = Setpoint((0.0, 0.0), False, None, None, 0, pos_ned_m=(50.0, 0.0), down_m=-10.0)
    assert v.reposition(target, 0.0) == ACCEPTED
    assert v.flown(Pose(0.0, 0.0, -10.0, 0.0))[0][0] > 0.0
    assert v.set_mode_by_name("rtl", 0.0) == DENIED
    assert v.auto_target is target and v.flown(Pose(0.0, 0.0, -10.0, 0.0))[0][0] > 0.0
    assert v.set_mode_by_name("posctl", 0.0) == ACCEPTED and v.auto_target is None
    a = _flying(P.ARDUPILOT)
    a.on_setpoint(target, 0.0, None)
    a.check_failsafe(10.0)
    assert not a.failsafe and a.flown(Pose(0.0, 0.0, -10.0, 0.0))[0][0] > 0.0
    a.on_setpoint(Setpoint((3.0, 0.0), False, None, None, 0), 10.0, None)
    a.check_failsafe(20.0)
    assert a.failsafe
