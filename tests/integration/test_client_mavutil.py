"""pymavlink's mavutil, used the way users use it (mavlink_connection, recv_match,
set_mode, command_long_send), flies a SITL vehicle of each personality from a thread."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from pymavlink import mavutil

from uavbridge.mavlink.protocol import TYPEMASK_VELOCITY_YAW_RATE

pytestmark = [pytest.mark.expensive, pytest.mark.timeout(120)]


def _ack(master, command: int, timeout_s: float = 5.0) -> int:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = master.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if m is not None and m.command == command:
            return m.result
    raise AssertionError(f"no COMMAND_ACK for {command}")


def _wait(master, pred, msg_type: str, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = master.recv_match(type=msg_type, blocking=True, timeout=0.5)
        if m is not None and pred(m):
            return m
    raise AssertionError(f"timed out waiting for {msg_type}")


def _fly(port: int, autopilot: str, speed: float) -> dict:
    master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    out: dict = {}
    try:
        hb = master.wait_heartbeat(timeout=10)
        assert hb is not None
        out["autopilot"] = hb.autopilot
        ts, tc = master.target_system, master.target_component
        offboard = "OFFBOARD" if autopilot == "px4" else "GUIDED"
        assert offboard in master.mode_mapping()

        master.mav.command_long_send(ts, tc, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert _ack(master, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        master.motors_armed_wait()
        if autopilot == "ardupilot":
            master.set_mode(offboard)
            assert _ack(master, mavutil.mavlink.MAV_CMD_DO_SET_MODE) == mavutil.mavlink.MAV_RESULT_ACCEPTED
            alt_param = 5.0  # ArduCopter: relative
        else:
            gp = _wait(master, lambda m: True, "GLOBAL_POSITION_INT", 5)
            alt_param = (gp.alt - gp.relative_alt) / 1000.0 + 5.0  # PX4: AMSL
        master.mav.command_long_send(ts, tc, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, math.nan, math.nan,
                                     math.nan, alt_param)
        assert _ack(master, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        _wait(master, lambda m: m.z < -4.7, "LOCAL_POSITION_NED", 15)

        def stream(vn: float, ve: float, yaw_rate: float, seconds: float):
            end = time.monotonic() + seconds
            last = None
            while time.monotonic() < end:
                master.mav.set_position_target_local_ned_send(
                    0, ts, tc, mavutil.mavlink.MAV_FRAME_LOCAL_NED, TYPEMASK_VELOCITY_YAW_RATE,
                    0, 0, 0, vn, ve, 0, 0, 0, 0, 0, yaw_rate)
                m = master.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.05)
                last = m or last
            return last

        stream(0.0, 0.0, 0.0, 0.3)  # PX4 needs a live stream before OFFBOARD
        master.set_mode(offboard)
        assert _ack(master, mavutil.mavlink.MAV_CMD_DO_SET_MODE) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        master.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
        out["mode"] = master.flightmode
        start = stream(0.0, 0.0, 0.0, 0.2)
        m = stream(6.0, 0.0, 0.0, 2.5 / speed + 0.5)  # leg: 6 m/s (heading servo on its own yaw rate = 0)
        out["speed_leg"] = math.hypot(m.vx, m.vy)
        out["moved_m"] = math.hypot(m.x - start.x, m.y - start.y)

        master.mav.command_long_send(ts, tc, mavutil.mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, math.nan, math.nan,
                                     math.nan, math.nan)
        assert _ack(master, mavutil.mavlink.MAV_CMD_NAV_LAND) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        master.motors_disarmed_wait()
        out["landed_z"] = _wait(master, lambda m: True, "LOCAL_POSITION_NED", 5).z
    finally:
        master.close()
    return out


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_mavutil_flight(sitl_factory, autopilot):
    from sitl_helpers import open_scenario

    speed = 2.0
    # heading north at start, so a north leg needs no turn
    srv = await sitl_factory(1, autopilot=autopilot, speed=speed, scenario=open_scenario(start_heading_rad=0.0))
    out = await asyncio.wait_for(asyncio.to_thread(_fly, srv.api_port(1), autopilot, speed), 100)
    expected_ap = mavutil.mavlink.MAV_AUTOPILOT_PX4 if autopilot == "px4" else mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert out["autopilot"] == expected_ap
    assert out["mode"] == ("OFFBOARD" if autopilot == "px4" else "GUIDED")
    assert out["speed_leg"] == pytest.approx(6.0, abs=0.3)
    assert out["moved_m"] > 5.0
    assert out["landed_z"] == pytest.approx(0.0, abs=0.01)
    assert not srv.vehicles[0].armed
