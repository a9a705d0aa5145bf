"""Stock clients against the real `python -m sim_sitl --airframe multicopter` (issue 14):
a NED velocity is held while the vehicle yaws, as a PX4 or ArduPilot multicopter does.

* pymavlink's mavutil streams SET_POSITION_TARGET_LOCAL_NED with the mission's own type
  mask 0x05C7: vx = 3 m/s north and a yaw rate of 0.3 rad/s for 4 s of sim time (read
  from LOCAL_POSITION_NED.time_boot_ms, not the wall clock), then zero until at rest;
* MAVSDK's offboard plugin streams a NED velocity of 2 m/s north while sweeping its yaw
  setpoint at 30 deg/s (VelocityNedYaw carries a yaw angle) and expects >= 1.5 m/s while
  the stream goes on.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import replace

import pytest
from pymavlink import mavutil

from uavbridge.mavlink.ports import free_port_plan
from uavbridge.mavlink.protocol import TYPEMASK_VELOCITY_YAW_RATE

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402  declared dev dependency
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402
from client_helpers import ack as _ack, wait as _wait, until_value as _until

pytestmark = [pytest.mark.expensive, pytest.mark.timeout(150)]

LEG_S, VX, YAW_RATE = 4.0, 3.0, 0.3


def _leg(port: int, autopilot: str) -> dict:
    """Arm, take off, OFFBOARD/GUIDED, the 4 s leg, brake to rest; what telemetry said."""
    master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    out: dict = {"yawspeed": []}
    try:
        assert master.wait_heartbeat(timeout=10) is not None
        ts, tc = master.target_system, master.target_component
        offboard = "OFFBOARD" if autopilot == "px4" else "GUIDED"
        master.mav.command_long_send(ts, tc, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert _ack(master, mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        master.motors_armed_wait()
        if autopilot == "ardupilot":
            master.set_mode(offboard)
            assert _ack(master, mavutil.mavlink.MAV_CMD_DO_SET_MODE) == mavutil.mavlink.MAV_RESULT_ACCEPTED
            alt_param = 5.0
        else:
            gp = _wait(master, lambda m: True, "GLOBAL_POSITION_INT", 5)
            alt_param = (gp.alt - gp.relative_alt) / 1000.0 + 5.0
        master.mav.command_long_send(ts, tc, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, math.nan, math.nan,
                                     math.nan, alt_param)
        assert _ack(master, mavutil.mavlink.MAV_CMD_NAV_TAKEOFF) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        _wait(master, lambda m: m.z < -4.7, "LOCAL_POSITION_NED", 15)

        def send(vn: float, yaw_rate: float) -> None:
            master.mav.set_position_target_local_ned_send(
                0, ts, tc, mavutil.mavlink.MAV_FRAME_LOCAL_NED, TYPEMASK_VELOCITY_YAW_RATE,
                0, 0, 0, vn, 0, 0, 0, 0, 0, 0, yaw_rate)

        def stream(vn: float, yaw_rate: float, until) -> object:
            """Send at about 20 Hz until ``until(LOCAL_POSITION_NED)``; its last one."""
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                send(vn, yaw_rate)
                m = master.recv_match(type=["LOCAL_POSITION_NED", "ATTITUDE"], blocking=True, timeout=0.05)
                if m is None:
                    continue
                if m.get_type() == "ATTITUDE":
                    out["yaw"] = m.yaw
                    if yaw_rate:
                        out["yawspeed"].append(m.yawspeed)
                elif until(m):
                    return m
            raise AssertionError("stream: condition never met")

        stream(0.0, 0.0, lambda m: True)  # PX4 needs a live stream before OFFBOARD
        master.set_mode(offboard)
        assert _ack(master, mavutil.mavlink.MAV_CMD_DO_SET_MODE) == mavutil.mavlink.MAV_RESULT_ACCEPTED
        start = stream(0.0, 0.0, lambda m: math.hypot(m.vx, m.vy) < 1e-3)
        yaw0 = out.get("yaw")
        t_end = start.time_boot_ms + LEG_S * 1000
        end_leg = stream(VX, YAW_RATE, lambda m: m.time_boot_ms >= t_end)
        out["leg_ms"] = end_leg.time_boot_ms - start.time_boot_ms
        out["vel_leg"] = (end_leg.vx, end_leg.vy)
        out["turned"] = (out["yaw"] - yaw0) % (2 * math.pi)
        rest = stream(0.0, 0.0, lambda m: math.hypot(m.vx, m.vy) < 1e-3 and m.time_boot_ms > end_leg.time_boot_ms)
        out["moved"] = (rest.x - start.x, rest.y - start.y)
        master.mav.command_long_send(ts, tc, mavutil.mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, math.nan, math.nan,
                                     math.nan, math.nan)
        assert _ack(master, mavutil.mavlink.MAV_CMD_NAV_LAND) == mavutil.mavlink.MAV_RESULT_ACCEPTED
    finally:
        master.close()
    return out


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_mavutil_multicopter_holds_a_ned_velocity_while_yawing(sitl_process, autopilot):
    plan = replace(free_port_plan(autopilot, 1), gcs_port=None)
    sitl_process("-n", "1", "--airframe", "multicopter", "--autopilot", autopilot, *plan.to_argv(),
                 "--scenario", "open", "--speed", "2")
    out = await asyncio.wait_for(asyncio.to_thread(_leg, plan.api_port(1), autopilot), 120)
    north, east = out["moved"]
    # the leg lasted 4 s of sim time (to a telemetry period: LOCAL_POSITION_NED comes every step)
    assert out["leg_ms"] == pytest.approx(LEG_S * 1000, abs=200)
    assert north == pytest.approx(VX * out["leg_ms"] / 1000, rel=0.15)
    assert abs(east) < 1.0
    # telemetry reports the true velocity (north, while the nose swung ~69 deg east) and yaw rate
    assert out["vel_leg"] == pytest.approx((VX, 0.0), abs=0.1)
    assert out["turned"] == pytest.approx(YAW_RATE * LEG_S, abs=0.15)
    assert out["yawspeed"] and max(abs(r - YAW_RATE) for r in out["yawspeed"][2:]) < 1e-3


async def test_mavsdk_offboard_ned_velocity_with_a_yaw_sweep_on_multicopter(sitl_process):
    plan = replace(free_port_plan("px4", 1), gcs_port=None)
    sitl_process("-n", "1", "--airframe", "multicopter", "--autopilot", "px4", *plan.to_argv(), "--scenario", "open")
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{plan.api_port(1)}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK saw no autopilot"
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        await _until(tel.health, lambda h: h.is_armable and h.is_global_position_ok, 10, "health")
        await act.arm()
        await _until(tel.armed, bool, 5, "armed")
        await act.set_takeoff_altitude(5.0)
        await act.takeoff()
        await _until(tel.position, lambda p: p.relative_altitude_m > 4.7, 15, "takeoff altitude")

        yaw0 = (await tel.heading()).heading_deg
        await off.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, yaw0))
        await off.start()
        await _until(tel.flight_mode, lambda m: m == FlightMode.OFFBOARD, 5, "offboard mode")
        await _until(tel.velocity_ned, lambda v: abs(v.north_m_s - 2.0) < 0.05, 8, "north 2 m/s")
        # the yaw setpoint sweeps at 30 deg/s for 3 s (90 deg) while the velocity stays north
        speeds = []
        for k in range(1, 31):
            await off.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, (yaw0 + 3.0 * k) % 360.0))
            await asyncio.sleep(0.1)
            v = await tel.velocity_ned()
            speeds.append(math.hypot(v.north_m_s, v.east_m_s))
        turned = ((await tel.heading()).heading_deg - yaw0) % 360.0
        await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, (yaw0 + 90.0) % 360.0))
        await asyncio.sleep(0.5)
        await off.stop()
        await act.land()
    assert min(speeds) >= 1.5, speeds
    assert 45.0 < turned < 120.0, turned
