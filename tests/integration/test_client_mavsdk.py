"""MAVSDK (the native `mavsdk` 4.x binding, C++ core in-process) flies a vehicle of each
personality of the real `python -m sim_sitl` entry point: telemetry + health, arm,
takeoff, offboard NED and body velocity legs, land."""

from __future__ import annotations

import asyncio
import math

import pytest

from dataclasses import replace

from uavbridge.mavlink.ports import free_port_plan

import mavsdk  # noqa: E402  a declared dev dependency (mavsdk>=4.0): missing fails collection, never skips
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.mission_raw import MissionItem, MissionRawAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import (OffboardAsync, PositionNedYaw, VelocityBodyYawspeed,  # noqa: E402
                                             VelocityNedYaw)
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync  # noqa: E402
from client_helpers import until_value as _until

pytestmark = [pytest.mark.expensive, pytest.mark.timeout(150)]


def test_mavsdk_is_the_4x_binding():
    assert int(mavsdk.__version__.split(".")[0]) >= 4, mavsdk.__version__


HOME = (47.397742, 8.545594, 488.0)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_mavsdk_flies_both_personalities(sitl_process, autopilot):
    plan = replace(free_port_plan(autopilot, 1), gcs_port=None)
    _proc, ports = sitl_process("-n", "1", "--autopilot", autopilot, *plan.to_argv(), "--scenario", "open",
                                "--home", "%f,%f,%f" % HOME)
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{plan.api_port(1)}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK saw no autopilot"
        assert await system.get_system_id() == 1
        tel, act, off = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)

        health = await _until(tel.health, lambda h: h.is_armable and h.is_global_position_ok, 10, "health")
        assert health.is_local_position_ok and health.is_gyrometer_calibration_ok
        pos = await _until(tel.position, lambda p: not math.isnan(p.latitude_deg), 10, "position")
        # the "open" built-in scenario starts a few hundred metres from the NED origin
        assert abs(pos.latitude_deg - HOME[0]) < 0.01 and abs(pos.longitude_deg - HOME[1]) < 0.01
        assert pos.absolute_altitude_m == pytest.approx(HOME[2], abs=0.5)

        await act.arm()
        await _until(tel.armed, bool, 5, "armed")
        await act.set_takeoff_altitude(5.0)
        await act.takeoff()
        await _until(tel.position, lambda p: p.relative_altitude_m > 4.7, 15, "takeoff altitude")
        await _until(tel.in_air, bool, 5, "in air")

        await off.set_velocity_ned(VelocityNedYaw(5.0, 0.0, 0.0, 0.0))
        await off.start()
        await _until(tel.flight_mode, lambda m: m == FlightMode.OFFBOARD, 5, "offboard mode")
        # the vehicle starts heading for the scenario goal (north-east): it turns north
        await _until(tel.velocity_ned, lambda v: abs(v.north_m_s - 5.0) < 0.2 and abs(v.east_m_s) < 0.2, 8,
                     "north 5 m/s")
        assert (await tel.heading()).heading_deg == pytest.approx(0.0, abs=3.0) or \
            (await tel.heading()).heading_deg == pytest.approx(360.0, abs=3.0)

        # body leg: 4 m/s forward while yawing at 30 deg/s -> heading sweeps to the east
        h0 = (await tel.heading()).heading_deg
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        await off.set_velocity_body(VelocityBodyYawspeed(4.0, 0.0, 0.0, 30.0))
        await asyncio.sleep(3.0)
        h1 = (await tel.heading()).heading_deg
        span = loop.time() - t0  # ~3 s; more where a loaded machine oversleeps (a real-time SITL)
        turned = (h1 - h0) % 360.0
        assert 20.0 * span < turned < 40.0 * span, f"heading {h0} -> {h1} in {span:.1f} s"
        vel = await tel.velocity_ned()
        assert math.hypot(vel.north_m_s, vel.east_m_s) == pytest.approx(4.0, abs=0.3)
        await off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        await asyncio.sleep(1.0)
        await off.stop()

        await act.land()
        await _until(tel.armed, lambda a: not a, 20, "disarmed after landing")
        await _until(tel.landed_state, lambda s: s == LandedState.ON_GROUND, 5, "on ground")


async def test_mavsdk_mission_position_and_climb(sitl_process):
    """MissionRaw upload/download/clear, then offboard PositionNedYaw and a climb with
    VelocityNedYaw's down_m_s (PX4 personality)."""
    from pymavlink.dialects.v20 import common as M

    plan = replace(free_port_plan("px4", 1), gcs_port=None)
    _proc, ports = sitl_process("-n", "1", "--autopilot", "px4", *plan.to_argv(), "--scenario", "open",
                                "--home", "%f,%f,%f" % HOME)
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{plan.api_port(1)}")
        system = await sdk.first_autopilot(timeout_s=10.0)
        assert system is not None, "MAVSDK saw no autopilot"
        tel, act, off, mis = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system), MissionRawAsync(system)
        await _until(tel.health, lambda h: h.is_armable and h.is_global_position_ok, 10, "health")

        assert await mis.download_mission() == []  # MISSION_COUNT 0
        items = [MissionItem(seq=k, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command=M.MAV_CMD_NAV_WAYPOINT,
                             current=int(k == 0), autocontinue=1, param1=0.0, param2=1.0, param3=0.0,
                             param4=float("nan"), x=int(round((HOME[0] + 1e-4 * k) * 1e7)),
                             y=int(round((HOME[1] + 2e-4 * k) * 1e7)), z=10.0 + k, mission_type=0)
                 for k in range(4)]
        await mis.upload_mission(items)
        back = await mis.download_mission()
        assert [(b.seq, b.frame, b.command, b.x, b.y, b.z) for b in back] == \
            [(i.seq, i.frame, i.command, i.x, i.y, i.z) for i in items]
        await mis.clear_mission()
        assert await mis.download_mission() == []

        await act.arm()
        await _until(tel.armed, bool, 5, "armed")
        await act.set_takeoff_altitude(5.0)
        await act.takeoff()
        await _until(tel.position, lambda p: p.relative_altitude_m > 4.7, 15, "takeoff altitude")
        here = (await tel.position_velocity_ned()).position
        target = (here.north_m + 15.0, here.east_m - 10.0, -8.0)
        await off.set_position_ned(PositionNedYaw(*target, 0.0))
        await off.start()
        await _until(tel.flight_mode, lambda m: m == FlightMode.OFFBOARD, 5, "offboard mode")
        await _until(tel.position_velocity_ned,
                     lambda pv: math.dist((pv.position.north_m, pv.position.east_m), target[:2]) < 0.5
                     and abs(pv.position.down_m - target[2]) < 0.1, 40, "position setpoint reached")
        # climb at 1.5 m/s with VelocityNedYaw (down negative): the altitude changes, the
        # horizontal position does not
        await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.5, 0.0))
        pv = await _until(tel.position_velocity_ned, lambda pv: pv.position.down_m < -13.0, 15, "climb with vz")
        assert math.dist((pv.position.north_m, pv.position.east_m), target[:2]) < 1.0
        await off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        await off.stop()
        await act.land()
        await _until(tel.armed, lambda a: not a, 30, "disarmed after landing")
