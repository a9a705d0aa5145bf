"""What stock ground stations and MAVSDK programs expect of the SITL, over its sockets with
a bare client: the arena as geofence (SYS_STATUS bits, FENCE_STATUS), AUTOPILOT_VERSION's
capabilities, the FTP NAK, the mission protocol's wiring (GCS routing, retries,
DO_SET_MISSION_CURRENT), position / offset / vz setpoints flown. (The pure parts:
tests/unit/sim_sitl/.)"""

from __future__ import annotations

import asyncio
import math
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl import ftp
from sitl_helpers import RawClient, open_scenario
from client_helpers import until as _until

pytestmark = pytest.mark.timeout(60)
M = mavlink2
GEOFENCE = M.MAV_SYS_STATUS_GEOFENCE


async def _client(port: int) -> RawClient:
    cl = await RawClient.open(port)
    await cl.wait("HEARTBEAT", timeout_s=5)
    return cl


async def _airborne(cl: RawClient, srv, alt: float = 5.0, target: int = 1) -> None:
    assert await cl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=target) == M.MAV_RESULT_ACCEPTED
    assert await cl.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, srv.cfg.home_alt_m + alt,
                            target=target) == M.MAV_RESULT_ACCEPTED
    await cl.wait("LOCAL_POSITION_NED", lambda m: m.z <= -alt + 0.01, 20)


async def _stream(cl: RawClient, seconds: float, send) -> None:
    end = asyncio.get_running_loop().time() + seconds
    while asyncio.get_running_loop().time() < end:
        send()
        await asyncio.sleep(0.03)


async def _offboard(cl: RawClient, send) -> None:
    await _stream(cl, 0.2, send)
    assert await cl.command(M.MAV_CMD_DO_SET_MODE, 1, 6, 0) == M.MAV_RESULT_ACCEPTED


async def test_autopilot_version_says_what_the_sitl_does(sitl_factory):
    srv = await sitl_factory(1)
    cl = await _client(srv.api_port(1))
    try:
        for cmd, args in ((M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION,)),
                          (M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, (1,))):
            since = asyncio.get_running_loop().time()
            assert await cl.command(cmd, *args) == M.MAV_RESULT_ACCEPTED
            caps = (await cl.wait("AUTOPILOT_VERSION", since=since)).capabilities
            for bit in (M.MAV_PROTOCOL_CAPABILITY_MISSION_INT, M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
                        M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT, M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED,
                        M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT, M.MAV_PROTOCOL_CAPABILITY_MAVLINK2):
                assert caps & bit, bit
            for bit in (M.MAV_PROTOCOL_CAPABILITY_FTP, M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,
                        M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY):
                assert not caps & bit, bit
    finally:
        await cl.aclose()


async def test_ftp_is_refused_at_once(sitl_factory):
    srv = await sitl_factory(1)
    cl = await _client(srv.api_port(1))
    try:
        req = struct.pack("<HBBBBBBI", 5, 0, 4, 16, 0, 0, 0, 0) + b"@PARAM/param.pck"
        cl.mav.file_transfer_protocol_send(0, 1, 1, list(req.ljust(251, b"\0")))
        m = await cl.wait("FILE_TRANSFER_PROTOCOL", timeout_s=2)
        seq, _sess, opcode, size, req_op = struct.unpack_from("<HBBBB", bytes(m.payload))
        assert (seq, opcode, size, req_op, m.payload[12]) == (6, ftp.OP_NAK, 1, 4, ftp.ERR_UNKNOWN_COMMAND)
        assert m.target_system == 255
    finally:
        await cl.aclose()


async def test_arena_is_a_geofence(sitl_factory):
    # 40 m north-south (arena_m is (east, north) extents): 10 m/s north reaches the edge in about 2 s (wide east-west, so the
    # turn back south does not press the vehicle against another edge)
    srv = await sitl_factory(1, speed=4.0, scenario=open_scenario(arena_m=(200.0, 40.0), start_m=(20.0, 100.0),
                                                                  goal_m=(35.0, 150.0)))
    cl = await _client(srv.api_port(1))
    try:
        st = await cl.wait("SYS_STATUS")
        assert st.onboard_control_sensors_present & GEOFENCE and st.onboard_control_sensors_enabled & GEOFENCE
        assert st.onboard_control_sensors_health & GEOFENCE
        fs = await cl.wait("FENCE_STATUS")
        assert (fs.breach_status, fs.breach_count) == (0, 0)
        await _airborne(cl, srv)

        def north():
            cl.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x05C7, 0, 0, 0, 10.0, 0, 0,
                                                      0, 0, 0, 0, 0)

        await _offboard(cl, north)
        since = asyncio.get_running_loop().time()
        task = asyncio.ensure_future(_stream(cl, 30.0, north))
        try:
            fs = await cl.wait("FENCE_STATUS", lambda m: m.breach_status == 1, 20, since=since)
            assert fs.breach_count == 1 and fs.breach_type == M.FENCE_BREACH_BOUNDARY
            st = await cl.wait("SYS_STATUS", lambda m: True, 5, since=asyncio.get_running_loop().time())
            assert not st.onboard_control_sensors_health & GEOFENCE and st.onboard_control_sensors_enabled & GEOFENCE
            assert any("Geofence breach" in m.text for m in cl.of_type("STATUSTEXT", since))
            assert float(srv.state[0, 0]) == pytest.approx(40.0)
        finally:
            task.cancel()

        def south():  # velocity only (0x0DC7): the heading servoes onto it
            cl.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, -5.0, 1.0, 0,
                                                      0, 0, 0, 0, 0)

        since = asyncio.get_running_loop().time()
        task = asyncio.ensure_future(_stream(cl, 30.0, south))
        try:
            fs = await cl.wait("FENCE_STATUS", lambda m: m.breach_status == 0, 20, since=since)
            assert fs.breach_count == 1
        finally:
            task.cancel()
    finally:
        await cl.aclose()


async def test_fence_and_speed_parameters(sitl_factory):
    for ap, names in (("px4", ("GF_ACTION", "GF_MAX_HOR_DIST", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_DN", "COM_OF_LOSS_T")),
                      ("ardupilot", ("FENCE_ENABLE", "FENCE_TYPE", "FENCE_ACTION", "WPNAV_SPEED", "WPNAV_SPEED_DN",
                                     "GUID_TIMEOUT"))):
        srv = await sitl_factory(1, autopilot=ap)
        cl = await _client(srv.api_port(1))
        try:
            cl.mav.param_request_list_send(1, 1)
            n = (await cl.wait("PARAM_VALUE")).param_count
            for _ in range(50):
                if len({m.param_id for m in cl.of_type("PARAM_VALUE")}) >= n:
                    break
                await asyncio.sleep(0.05)
            got = {m.param_id: m.param_value for m in cl.of_type("PARAM_VALUE")}
            assert set(names) <= set(got), sorted(got)
            fixed = names[0]
            cl.mav.param_set_send(1, 1, fixed.encode(), got[fixed] + 1.0, M.MAV_PARAM_TYPE_REAL32)
            echo = await cl.wait("PARAM_VALUE", lambda m: m.param_id == fixed,
                                 since=asyncio.get_running_loop().time())
            assert echo.param_value == got[fixed]  # read-only: the SITL's fence is the arena
        finally:
            await cl.aclose()


async def test_mission_over_the_gcs_port_reaches_the_named_vehicle(sitl_factory):
    srv = await sitl_factory(2)
    gcs = await RawClient.open(srv.cfg.gcs_port)
    try:
        await gcs.wait("HEARTBEAT", lambda m: m.get_srcSystem() == 2)
        since = asyncio.get_running_loop().time()
        gcs.mav.mission_count_send(2, 1, 2, M.MAV_MISSION_TYPE_MISSION)
        req = await gcs.wait("MISSION_REQUEST_INT", since=since)
        assert req.get_srcSystem() == 2 and req.seq == 0
        # do not answer: the request is re-sent (PX4's retry) until the item comes
        await gcs.wait("MISSION_REQUEST_INT", since=asyncio.get_running_loop().time() + 0.05, timeout_s=3)
        for seq in range(2):
            gcs.mav.mission_item_int_send(2, 1, seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, 0, 1,
                                          0, 0, 0, 0, 473977420 + seq, 85455940, 10.0, M.MAV_MISSION_TYPE_MISSION)
            if seq == 0:
                await gcs.wait("MISSION_REQUEST_INT", lambda m: m.seq == 1, since=since)
        ack = await gcs.wait("MISSION_ACK", since=since)
        assert ack.type == M.MAV_MISSION_ACCEPTED and ack.get_srcSystem() == 2
        assert len(srv.vehicles[1].mission.items) == 2 and srv.vehicles[0].mission.items == []
        assert srv.stats()["mission_uploads"] == 1
        cur = await gcs.wait("MISSION_CURRENT", lambda m: m.get_srcSystem() == 2 and m.total == 2)
        assert cur.seq == 0
        since = asyncio.get_running_loop().time()
        assert await gcs.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 1, target=2) == M.MAV_RESULT_ACCEPTED
        assert (await gcs.wait("MISSION_CURRENT", lambda m: m.get_srcSystem() == 2 and m.seq == 1, since=since))
        assert await gcs.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, 5, target=2) == M.MAV_RESULT_DENIED
        # a reboot keeps the mission (it is stored like the parameters)
        srv.restart_vehicle(2)
        assert len(srv.vehicles[1].mission.items) == 2
    finally:
        await gcs.aclose()


async def test_position_offset_and_vz_setpoints_fly(sitl_factory):
    srv = await sitl_factory(1, speed=4.0, scenario=open_scenario(start_heading_rad=0.0))
    cl = await _client(srv.api_port(1))
    try:
        await _airborne(cl, srv)
        x0, y0 = float(srv.state[0, 0]), float(srv.state[0, 1])

        def climb():  # velocity + vz: 1 m/s up, no horizontal motion
            cl.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DC7, 0, 0, 0, 0, 0, -1.0,
                                                      0, 0, 0, 0, 0)

        await _offboard(cl, climb)
        task = asyncio.ensure_future(_stream(cl, 30.0, climb))
        try:
            await cl.wait("LOCAL_POSITION_NED", lambda m: m.z < -7.0, 15)
            assert math.hypot(float(srv.state[0, 0]) - x0, float(srv.state[0, 1]) - y0) < 1e-6  # straight up
            x0, y0 = float(srv.state[0, 0]), float(srv.state[0, 1])
        finally:
            task.cancel()
        # one LOCAL_OFFSET_NED position setpoint: 10 m north, 5 m east, 2 m down of where it is
        down0 = srv.vehicles[0].down_m
        cl.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_OFFSET_NED, 0x0DF8, 10.0, 5.0, 2.0,
                                                  0, 0, 0, 0, 0, 0, 0, 0)
        await _until(lambda: srv.vehicles[0].setpoint.pos_ned_m is not None, 5, "the position setpoint")
        sp = srv.vehicles[0].setpoint
        assert sp.pos_ned_m[0] == pytest.approx(x0 + 10.0, abs=0.5) and sp.down_m == pytest.approx(down0 + 2.0)
        target = sp.pos_ned_m

        def hold_target():  # the same target, absolute, so the stream stays alive
            cl.mav.set_position_target_local_ned_send(0, 1, 1, M.MAV_FRAME_LOCAL_NED, 0x0DF8, target[0], target[1],
                                                      down0 + 2.0, 0, 0, 0, 0, 0, 0, 0, 0)

        task = asyncio.ensure_future(_stream(cl, 40.0, hold_target))
        try:
            await cl.wait("LOCAL_POSITION_NED", lambda m: math.hypot(m.x - target[0], m.y - target[1]) < 0.3
                          and abs(m.z - (down0 + 2.0)) < 0.05, 30)
        finally:
            task.cancel()
        assert abs(float(srv.state[0, 1]) - y0 - 5.0) < 0.5
    finally:
        await cl.aclose()


async def test_telemetry_reports_the_vertical_speed_of_a_climb(sitl_factory):
    """LOCAL_POSITION_NED.vz and GLOBAL_POSITION_INT.vz carry the climb (negative: up), as a
    stock client reading its vehicle's climb rate expects, and 0 once the altitude holds."""
    srv = await sitl_factory(1, speed=4.0, scenario=open_scenario(start_heading_rad=0.0))
    cl = await _client(srv.api_port(1))
    try:
        assert await cl.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert await cl.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                                srv.cfg.home_alt_m + 10.0) == M.MAV_RESULT_ACCEPTED
        m = await cl.wait("LOCAL_POSITION_NED", lambda m: -8.0 < m.z < -2.0, 20)
        assert m.vz == pytest.approx(-srv.cfg.climb_rate_m_s, abs=1e-3)
        g = await cl.wait("GLOBAL_POSITION_INT", lambda m: 2000 < m.relative_alt < 8000, 20)  # mm, up +
        assert g.vz == round(-srv.cfg.climb_rate_m_s * 100)
        m = await cl.wait("LOCAL_POSITION_NED", lambda m: m.z < -9.99, 20)
        m = await cl.wait("LOCAL_POSITION_NED", lambda m: True, 5)
        assert m.vz == 0.0
    finally:
        await cl.aclose()
