"""What a MAVLink client depends on, one test each: heartbeat timer, streams and rates,
SET_MESSAGE_INTERVAL / REQUEST_MESSAGE, TIMESYNC, PING, PARAM, COMMAND_ACK for every
command, arming checks, auto-disarm, modes per personality, setpoint masks and frames,
failsafe, collisions, OBSTACLE_DISTANCE. (The protocol module's pure parts:
tests/unit/uavbridge/mavlink/test_protocol.py.)"""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl.config import DEFAULT_RATES_HZ
from sitl_helpers import RawClient, open_scenario, wall_scenario
from zenoh_helpers import until
from uavbridge.config import DEFAULT, UINT16_MAX
from uavbridge.mavlink import protocol as P
from uavbridge.models.sensor import scan_cm

pytestmark = pytest.mark.timeout(60)
M = mavlink2


async def _client(srv, sysid: int = 1) -> RawClient:
    cl = await RawClient.open(srv.api_port(sysid))
    await cl.wait("HEARTBEAT", timeout_s=5)
    return cl


async def _airborne(cl: RawClient, srv, personality: str, alt: float = 5.0, target: int = 1) -> None:
    assert await cl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=target) == M.MAV_RESULT_ACCEPTED
    if personality == "ardupilot":
        assert await cl.command(M.MAV_CMD_DO_SET_MODE, 1, 4, target=target) == M.MAV_RESULT_ACCEPTED
        assert await cl.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt,
                                target=target) == M.MAV_RESULT_ACCEPTED
    else:
        assert await cl.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                                srv.cfg.home_alt_m + alt, target=target) == M.MAV_RESULT_ACCEPTED
    await cl.wait("LOCAL_POSITION_NED", lambda m: m.z <= -alt + 0.01, 20)


def _sp(cl: RawClient, vn: float, ve: float, *, yaw_rate: float = 0.0, yaw: float = 0.0,
        mask: int = P.TYPEMASK_VELOCITY_YAW_RATE, frame: int = M.MAV_FRAME_LOCAL_NED, target: int = 1, stamp: int = 0):
    cl.mav.set_position_target_local_ned_send(stamp, target, 1, frame, mask, 0, 0, 0, vn, ve, 0, 0, 0, 0, yaw, yaw_rate)


async def _stream(cl: RawClient, seconds: float, *args, **kw) -> None:
    end = asyncio.get_running_loop().time() + seconds
    while asyncio.get_running_loop().time() < end:
        _sp(cl, *args, **kw)
        await asyncio.sleep(0.03)


async def _offboard(cl: RawClient, personality: str, tries: int = 10) -> None:
    """Stream setpoints, then (PX4) OFFBOARD as a real client asks for it: a fresh setpoint
    right before the request, and again after a TEMPORARILY_REJECTED. PX4 (and this SITL)
    wants a setpoint within 0.5 s of simulated time; at ``speed=10`` in lockstep that is
    50 ms of wall time, which a starved test loop oversleeps between two stream sends."""
    await _stream(cl, 0.2, 0.0, 0.0)
    if personality != "px4":
        return
    for _ in range(tries):
        _sp(cl, 0.0, 0.0)  # no await between: the setpoint is on the wire before the command
        res = await cl.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        if res != M.MAV_RESULT_TEMPORARILY_REJECTED:
            break
    assert res == M.MAV_RESULT_ACCEPTED, res


async def test_heartbeat_keeps_1hz_while_lockstep_physics_stalls(sitl_factory):
    srv = await sitl_factory(1, clock="lockstep", speed=10.0, lockstep_grace_s=30.0)
    cl = await _client(srv)
    try:
        await _airborne(cl, srv, "px4")
        await _offboard(cl, "px4")
        assert srv.vehicles[0].under_setpoint_control(srv.now_s)
        await asyncio.sleep(0.3)
        step0 = srv.step_index
        t0 = asyncio.get_running_loop().time()
        await asyncio.sleep(3.5)  # no stamped setpoint comes: the world must not step
        # the span actually waited (a loaded machine oversleeps): the rule of the rates below
        span = asyncio.get_running_loop().time() - t0
        assert srv.step_index == step0, "lockstep advanced without the active vehicle's setpoint"
        hbs = cl.of_type("HEARTBEAT", since=t0)
        assert span * 0.6 <= len(hbs) <= span * 1.3 + 1, f"{len(hbs)} heartbeats in {span:.1f} s"
        assert hbs[-1].custom_mode == P.PX4_MODES["offboard"]
        assert hbs[-1].base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED and hbs[-1].base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hbs[-1].system_status == M.MAV_STATE_ACTIVE and hbs[-1].type == M.MAV_TYPE_QUADROTOR
        # the stamped setpoint for this step releases it at once
        _sp(cl, 1.0, 0.0, stamp=srv.time_boot_ms)
        await cl.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms > step0 * 100, 2)
    finally:
        cl.close()


@pytest.mark.expensive
async def test_default_stream_rates(sitl_factory):
    srv = await sitl_factory(1)
    cl = await _client(srv)
    try:
        t0 = asyncio.get_running_loop().time()
        await asyncio.sleep(4.0)
        span = asyncio.get_running_loop().time() - t0
        for name, hz in DEFAULT_RATES_HZ["api"].items():
            n = len(cl.of_type(name, since=t0))
            if name == "POSITION_TARGET_LOCAL_NED":
                assert n == 0  # only under setpoint control
            elif hz >= 1.0:
                assert hz * span * 0.6 <= n <= hz * span * 1.3 + 1, f"{name}: {n} in {span:.1f} s, want {hz} Hz"
            else:
                assert n >= 1, name
        hb = len(cl.of_type("HEARTBEAT", since=t0))
        assert span * 0.6 <= hb <= span * 1.3 + 1, f"{hb} heartbeats in {span:.1f} s"
    finally:
        cl.close()


async def test_set_message_interval_and_request_message(sitl_factory):
    srv = await sitl_factory(1, speed=2.0)
    cl = await _client(srv)
    try:
        assert await cl.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 500_000) == M.MAV_RESULT_ACCEPTED
        assert await cl.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_BATTERY_STATUS, -1) == M.MAV_RESULT_ACCEPTED
        await asyncio.sleep(0.2)
        t0 = asyncio.get_running_loop().time()
        await asyncio.sleep(2.0)  # 4 s simulated
        n_att = len(cl.of_type("ATTITUDE", since=t0))
        n_lpn = len(cl.of_type("LOCAL_POSITION_NED", since=t0))
        assert 5 <= n_att <= 10 and n_lpn >= 30, (n_att, n_lpn)
        assert cl.of_type("BATTERY_STATUS", since=t0 + 0.1) == []
        # back to the default rate with interval 0
        assert await cl.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, 0) == M.MAV_RESULT_ACCEPTED
        assert await cl.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 424242, 1000) == M.MAV_RESULT_DENIED
        assert await cl.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, math.nan, 1000) == M.MAV_RESULT_DENIED

        assert await cl.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
        av = await cl.wait("AUTOPILOT_VERSION", timeout_s=2, since=0)
        assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        assert await cl.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == M.MAV_RESULT_ACCEPTED
        home = await cl.wait("HOME_POSITION", timeout_s=2, since=0)
        assert (home.x, home.y) == pytest.approx(srv.vehicles[0].home_xy_m)
        assert home.altitude == round(srv.cfg.home_alt_m * 1000)
        assert await cl.command(M.MAV_CMD_REQUEST_MESSAGE, 9999) == M.MAV_RESULT_DENIED
    finally:
        cl.close()


async def test_every_command_gets_an_ack(sitl_factory):
    srv = await sitl_factory(1)
    cl = await _client(srv)
    try:
        assert await cl.command(31999) == M.MAV_RESULT_UNSUPPORTED  # unknown: never silence
        assert await cl.command(M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 2) == M.MAV_RESULT_UNSUPPORTED  # shutdown
        assert await cl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, math.nan) == M.MAV_RESULT_DENIED
        assert await cl.command(M.MAV_CMD_DO_SET_MODE, math.nan, math.inf) == M.MAV_RESULT_DENIED
        assert await cl.command(M.MAV_CMD_NAV_TAKEOFF) == M.MAV_RESULT_DENIED  # not armed
        assert await cl.command(M.MAV_CMD_DO_SET_MODE, 1, 99, 0) == M.MAV_RESULT_DENIED  # no such PX4 mode
        # COMMAND_INT goes through the same handler
        since = asyncio.get_running_loop().time()
        cl.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL, 31998, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        assert (await cl.wait("COMMAND_ACK", lambda m: m.command == 31998, since=since)).result == M.MAV_RESULT_UNSUPPORTED
        since = asyncio.get_running_loop().time()
        cl.mav.command_int_send(1, 1, M.MAV_FRAME_GLOBAL, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0, 0, 0, 0)
        assert (await cl.wait("COMMAND_ACK", lambda m: m.command == 400, since=since)).result == M.MAV_RESULT_ACCEPTED
        assert srv.vehicles[0].armed
        # a command for another system is not ours to answer
        since = asyncio.get_running_loop().time()
        cl.mav.command_long_send(7, 1, 31997, 0, 0, 0, 0, 0, 0, 0, 0)
        await asyncio.sleep(0.3)
        assert not [m for m in cl.of_type("COMMAND_ACK", since=since) if m.command == 31997]
    finally:
        cl.close()


async def test_timesync_and_ping(sitl_factory):
    srv = await sitl_factory(1)
    cl = await _client(srv)
    try:
        cl.mav.timesync_send(0, 123456789)
        ts = await cl.wait("TIMESYNC", lambda m: m.ts1 == 123456789)
        assert ts.tc1 != 0
        cl.mav.ping_send(42, 7, 0, 0)
        pong = await cl.wait("PING", lambda m: m.seq == 7)
        assert pong.time_usec == 42 and pong.target_system == 255 and pong.target_component == 190
    finally:
        cl.close()


@pytest.mark.parametrize("autopilot,loss_param", [("px4", "COM_OF_LOSS_T"), ("ardupilot", "GUID_TIMEOUT")])
async def test_param_protocol(sitl_factory, autopilot, loss_param):
    srv = await sitl_factory(1, autopilot=autopilot)
    cl = await _client(srv)
    try:
        cl.mav.param_request_list_send(1, 1)
        await asyncio.sleep(0.5)
        values = {m.param_id: m for m in cl.of_type("PARAM_VALUE")}
        assert loss_param in values and len(values) == values[loss_param].param_count
        assert {m.param_index for m in values.values()} == set(range(len(values)))
        idx = values[loss_param].param_index
        cl.mav.param_request_read_send(1, 1, b"", idx)
        by_index = await cl.wait("PARAM_VALUE", lambda m: m.param_index == idx, since=asyncio.get_running_loop().time())
        assert by_index.param_id == loss_param
        cl.mav.param_request_read_send(1, 1, loss_param.encode(), -1)
        by_name = await cl.wait("PARAM_VALUE", lambda m: m.param_id == loss_param, since=asyncio.get_running_loop().time())
        assert by_name.param_value == pytest.approx(1.0 if autopilot == "px4" else 3.0)
        cl.mav.param_set_send(1, 1, loss_param.encode(), 2.5, M.MAV_PARAM_TYPE_REAL32)
        echo = await cl.wait("PARAM_VALUE", lambda m: m.param_id == loss_param and m.param_value == 2.5,
                             since=asyncio.get_running_loop().time())
        assert echo.param_type == M.MAV_PARAM_TYPE_REAL32
        assert srv.vehicles[0].params[loss_param] == 2.5
        cl.mav.param_set_send(1, 1, loss_param.encode(), math.nan, M.MAV_PARAM_TYPE_REAL32)
        await asyncio.sleep(0.2)
        assert srv.vehicles[0].params[loss_param] == 2.5  # NaN refused, old value echoed
    finally:
        cl.close()


async def test_health_position_and_state_messages(sitl_factory):
    srv = await sitl_factory(1, speed=3.0)
    cl = await _client(srv)
    try:
        ss = await cl.wait("SYS_STATUS")
        assert ss.onboard_control_sensors_health & M.MAV_SYS_STATUS_PREARM_CHECK
        assert ss.onboard_control_sensors_health & M.MAV_SYS_STATUS_SENSOR_GPS
        ext = await cl.wait("EXTENDED_SYS_STATE")
        assert ext.landed_state == M.MAV_LANDED_STATE_ON_GROUND
        bat = await cl.wait("BATTERY_STATUS", timeout_s=3)
        assert bat.battery_remaining == 90
        gp = await cl.wait("GLOBAL_POSITION_INT")
        lp = await cl.wait("LOCAL_POSITION_NED", lambda m: m.time_boot_ms == gp.time_boot_ms, since=0)
        lat0, lon0 = srv.cfg.home_lat_deg, srv.cfg.home_lon_deg
        north = math.radians(gp.lat / 1e7 - lat0) * 6378137.0
        east = math.radians(gp.lon / 1e7 - lon0) * 6378137.0 * math.cos(math.radians(lat0))
        assert (north, east) == pytest.approx((lp.x, lp.y), abs=0.05)
        assert gp.alt == round(srv.cfg.home_alt_m * 1000) and gp.relative_alt == 0
        await _airborne(cl, srv, "px4")
        ext = await cl.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_IN_AIR, 3)
        gp = await cl.wait("GLOBAL_POSITION_INT", since=asyncio.get_running_loop().time())
        assert gp.relative_alt == 5000
        hb = await cl.wait("HEARTBEAT", lambda m: m.custom_mode == P.PX4_MODES["hold"], 3, since=0)
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4
    finally:
        cl.close()


async def test_arming_checks_and_auto_disarm(sitl_factory):
    srv = await sitl_factory(1, speed=4.0)
    cl = await _client(srv)
    try:
        cl.mav.param_set_send(1, 1, b"COM_DISARM_PRFLT", 1.0, M.MAV_PARAM_TYPE_REAL32)
        await cl.wait("PARAM_VALUE")
        assert await cl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        txt = await cl.wait("STATUSTEXT", lambda m: "Auto-disarm" in m.text, 5)
        assert txt.severity == M.MAV_SEVERITY_INFO
        assert not srv.vehicles[0].armed
        # airborne: a plain disarm is denied, a forced one is not
        assert await cl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert await cl.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == M.MAV_RESULT_ACCEPTED
        await asyncio.sleep(0.3)
        assert await cl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_DENIED
        assert await cl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196) == M.MAV_RESULT_ACCEPTED
        assert not srv.vehicles[0].armed
    finally:
        cl.close()


async def test_px4_refuses_offboard_without_setpoint_stream(sitl_factory):
    srv = await sitl_factory(1, speed=3.0)
    cl = await _client(srv)
    try:
        await _airborne(cl, srv, "px4")
        assert await cl.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == M.MAV_RESULT_TEMPORARILY_REJECTED
        await _stream(cl, 0.3, 0.0, 0.0)
        assert await cl.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == M.MAV_RESULT_ACCEPTED
        # SET_MODE (the message) is acknowledged too
        since = asyncio.get_running_loop().time()
        cl.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, P.PX4_MODES["hold"])
        ack = await cl.wait("COMMAND_ACK", lambda m: m.command == M.MAVLINK_MSG_ID_SET_MODE, since=since)
        assert ack.result == M.MAV_RESULT_ACCEPTED and srv.vehicles[0].mode == "hold"
    finally:
        cl.close()


async def test_ardupilot_ignores_setpoints_outside_guided(sitl_factory):
    srv = await sitl_factory(1, autopilot="ardupilot", speed=3.0)
    cl = await _client(srv)
    try:
        await _airborne(cl, srv, "ardupilot")
        assert await cl.command(M.MAV_CMD_DO_SET_MODE, 1, 5) == M.MAV_RESULT_ACCEPTED  # LOITER
        v = srv.vehicles[0]
        n0 = v.counters["setpoints_ignored"]
        await _stream(cl, 0.5, 8.0, 0.0)
        assert v.counters["setpoints_ignored"] > n0 and srv.state[0, 3] == 0.0
        assert await cl.command(M.MAV_CMD_DO_SET_MODE, 1, 4) == M.MAV_RESULT_ACCEPTED  # GUIDED
        await _stream(cl, 1.0, 8.0, 0.0)
        assert srv.state[0, 3] > 5.0
        # takeoff outside GUIDED fails on ArduCopter
        assert await cl.command(M.MAV_CMD_DO_SET_MODE, 1, 5) == M.MAV_RESULT_ACCEPTED
        assert await cl.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == M.MAV_RESULT_FAILED
    finally:
        cl.close()


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_setpoint_masks_and_frames(sitl_factory, autopilot):
    # heading east at start: a BODY_NED forward setpoint must fly east
    srv = await sitl_factory(1, autopilot=autopilot, speed=4.0, scenario=open_scenario(start_heading_rad=math.pi / 2))
    cl = await _client(srv)
    v = srv.vehicles[0]
    try:
        await _airborne(cl, srv, autopilot)
        v.params["COM_OF_LOSS_T" if autopilot == "px4" else "GUID_TIMEOUT"] = 5.0  # a loaded CI box stalls streams
        await _offboard(cl, autopilot)
        await _stream(cl, 1.0, 6.0, 0.0, frame=M.MAV_FRAME_BODY_NED)
        vel = srv.state[0, 3] * np.array([math.cos(srv.state[0, 2]), math.sin(srv.state[0, 2])])
        assert vel == pytest.approx([0.0, 6.0], abs=0.05)
        await _stream(cl, 0.5, 6.0, 0.0, frame=M.MAV_FRAME_BODY_OFFSET_NED)
        assert srv.state[0, 2] == pytest.approx(math.pi / 2, abs=1e-6)
        # velocity-only mask: heading servoes onto the velocity (north)
        await _stream(cl, 1.5, 6.0, 0.0, mask=P.TYPEMASK_VELOCITY)
        assert min(srv.state[0, 2], 2 * math.pi - srv.state[0, 2]) < 0.05
        # velocity + yaw: heading goes to the requested yaw (west-ish, 3π/2)
        await _stream(cl, 1.5, 0.0, 0.0, yaw=-math.pi / 2, mask=P.TYPEMASK_VELOCITY_YAW)
        assert srv.state[0, 2] == pytest.approx(3 * math.pi / 2, abs=0.05)
        # velocity + yaw rate: 1 rad/s for ~2 s simulated turns by ~2 rad
        _sp(cl, 0.0, 0.0, yaw_rate=1.0)
        for _ in range(100):
            if v.setpoint is not None and v.setpoint.yaw_rate_rad_s == 1.0:
                break
            await asyncio.sleep(0.005)
        h0 = srv.state[0, 2]
        s0 = srv.step_index
        await _stream(cl, 0.5, 0.0, 0.0, yaw_rate=1.0)
        turned = (srv.state[0, 2] - h0) % (2 * math.pi)
        steps = srv.step_index - s0
        assert turned == pytest.approx(steps * 0.1, abs=0.35)
        # a setpoint for another system is ignored and counted
        n0 = v.counters["setpoints_ignored"]
        sp_before = v.setpoint
        _sp(cl, 9.0, 9.0, target=9)
        await asyncio.sleep(0.1)
        assert v.counters["setpoints_ignored"] == n0 + 1 and v.setpoint is sp_before
        # position setpoints are not supported: rejected and counted, nothing flown
        r0 = v.counters["setpoints_rejected"]
        _sp(cl, 9.0, 9.0, mask=0)
        _sp(cl, math.nan, 0.0)
        await asyncio.sleep(0.1)
        assert v.counters["setpoints_rejected"] == r0 + 2
        # POSITION_TARGET_LOCAL_NED echoes the flown target while under setpoint control
        _sp(cl, 3.0, 0.0)
        pt = await cl.wait("POSITION_TARGET_LOCAL_NED", lambda m: abs(m.vx - 3.0) < 1e-3, 2)
        assert pt.type_mask == P.TYPEMASK_VELOCITY_YAW_RATE and pt.coordinate_frame == M.MAV_FRAME_LOCAL_NED
    finally:
        cl.close()


@pytest.mark.parametrize("autopilot,timeout_s,mode_after", [("px4", 1.0, "hold"), ("ardupilot", 3.0, "guided")])
async def test_setpoint_loss_failsafe(sitl_factory, autopilot, timeout_s, mode_after):
    srv = await sitl_factory(1, autopilot=autopilot, speed=4.0)
    v = srv.vehicles[0]
    change: list[float] = []
    srv.on_step = lambda k: change.append(srv.now_s) if v.failsafe and not change else None
    cl = await _client(srv)
    try:
        await _airborne(cl, srv, autopilot)
        await _offboard(cl, autopilot)
        await _stream(cl, 1.0, 8.0, 0.0)
        last_sp = v.last_setpoint_s
        assert srv.state[0, 3] > 5.0
        # the failsafe is timed on the vehicle clock: wait for it (and for the stop), whatever
        # the wall time a loaded machine needs
        await until(lambda: bool(change), timeout_s=120.0, what="the failsafe")
        assert change[0] - last_sp == pytest.approx(timeout_s + 0.1, abs=0.15)
        assert v.mode == mode_after
        txt = await cl.wait("STATUSTEXT", lambda m: "Failsafe" in m.text, 30, since=0)
        assert txt.severity == M.MAV_SEVERITY_WARNING
        await until(lambda: srv.state[0, 3] < 0.5, timeout_s=120.0, what="the vehicle stopping")  # it stopped
    finally:
        cl.close()


async def test_collision_is_reported_and_vehicle_stops(sitl_factory):
    srv = await sitl_factory(1, speed=4.0, scenario=wall_scenario())
    cl = await _client(srv)
    v = srv.vehicles[0]
    try:
        await _airborne(cl, srv, "px4")
        await _offboard(cl, "px4")
        await _stream(cl, 2.0, 15.0, 0.0)  # 20 m to the circle's surface, 8 s simulated
        txt = await cl.wait("STATUSTEXT", lambda m: "Collision" in m.text, 3, since=0)
        assert txt.severity == M.MAV_SEVERITY_CRITICAL and "obstacle" in txt.text
        assert v.crashed and v.mode == "hold" and srv.state[0, 3] == 0.0
        x = srv.state[0, 0]
        await _stream(cl, 0.5, 15.0, 0.0)
        assert srv.state[0, 0] == x  # stays stopped
        hb = await cl.wait("HEARTBEAT", lambda m: m.system_status == M.MAV_STATE_CRITICAL, 3, since=0)
        assert hb is not None
        assert await cl.command(M.MAV_CMD_NAV_LAND) == M.MAV_RESULT_ACCEPTED
        await cl.wait("LOCAL_POSITION_NED", lambda m: m.z >= 0.0, 10)
        await asyncio.sleep(0.2)
        assert await cl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_DENIED  # pre-arm fails
    finally:
        cl.close()


async def test_vehicle_vehicle_collision(sitl_factory):
    sc = open_scenario(start_heading_rad=0.0)
    srv = await sitl_factory(2, speed=4.0, scenario=sc)  # grid: vehicle 2 is 10 m east of vehicle 1
    c1, c2 = await _client(srv, 1), await _client(srv, 2)
    try:
        for i, cl in enumerate((c1, c2), start=1):
            await _airborne(cl, srv, "px4", target=i)
        await _stream(c2, 0.2, 0.0, 0.0, target=2)
        assert await c2.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0, target=2) == M.MAV_RESULT_ACCEPTED
        await _stream(c2, 2.0, 0.0, -8.0, target=2, mask=P.TYPEMASK_VELOCITY)
        txt = await c2.wait("STATUSTEXT", lambda m: "Collision" in m.text, 3, since=0)
        assert "vehicle 1" in txt.text
        assert srv.vehicles[1].crashed
    finally:
        c1.close()
        c2.close()


async def test_obstacle_distance_is_the_range_sensor(sitl_factory):
    sc = wall_scenario()
    srv = await sitl_factory(1, scenario=sc)
    cl = await _client(srv)
    try:
        od = await cl.wait("OBSTACLE_DISTANCE")
        expect = scan_cm(np.array([[sc.start_m]]), sc.world(), DEFAULT.sensor)[0, 0]
        assert list(od.distances) == [int(x) for x in expect]
        assert od.distances[0] == 2000  # 30 m north, radius 10 m
        assert od.distances[36] == UINT16_MAX
        assert len(od.distances) == 72 and od.increment_f == 5.0 and od.angle_offset == 0.0
        assert od.frame == M.MAV_FRAME_LOCAL_NED
        assert (od.min_distance, od.max_distance) == (DEFAULT.sensor.min_distance_cm, DEFAULT.sensor.max_distance_cm)
    finally:
        cl.close()


async def test_swarm_ports_and_gcs_link(sitl_factory):
    n = 3
    srv = await sitl_factory(n)
    gcs = await RawClient.open(srv.cfg.gcs_port)
    clients = [await _client(srv, i) for i in range(1, n + 1)]
    try:
        for i, cl in enumerate(clients, start=1):
            assert {m.get_srcSystem() for m in cl.of_type("HEARTBEAT")} == {i}
        await until(lambda: {m.get_srcSystem() for m in gcs.of_type("HEARTBEAT")} == set(range(1, n + 1)),
                    timeout_s=60.0, what="every vehicle's HEARTBEAT on the GCS link")
        # the GCS can command a vehicle through its GCS link
        gcs.peer = ("127.0.0.1", srv.links[1][1].local_port)
        assert await gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=2) == M.MAV_RESULT_ACCEPTED
        assert srv.vehicles[1].armed and not srv.vehicles[0].armed
        # ... and through any vehicle's GCS socket: a message naming vehicle 3 reaches vehicle 3
        since = asyncio.get_running_loop().time()
        gcs.mav.command_long_send(3, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = await gcs.wait("COMMAND_ACK", lambda m: m.command == 400 and m.get_srcSystem() == 3, since=since)
        assert ack.result == M.MAV_RESULT_ACCEPTED and srv.vehicles[2].armed
    finally:
        for cl in clients:
            cl.close()
        gcs.close()
