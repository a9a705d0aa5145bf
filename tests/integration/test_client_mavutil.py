"""pymavlink's mavutil, used the way users use it (mavlink_connection, recv_match,
set_mode, command_long_send), flies a SITL vehicle of each personality from a thread."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from pymavlink import mavutil

from uavbridge.mavlink.protocol import TYPEMASK_VELOCITY_YAW_RATE
from client_helpers import ack as _ack, wait as _wait

pytestmark = [pytest.mark.expensive, pytest.mark.timeout(600)]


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
    out = await asyncio.wait_for(asyncio.to_thread(_fly, srv.api_port(1), autopilot, speed), 500)
    expected_ap = mavutil.mavlink.MAV_AUTOPILOT_PX4 if autopilot == "px4" else mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert out["autopilot"] == expected_ap
    assert out["mode"] == ("OFFBOARD" if autopilot == "px4" else "GUIDED")
    assert out["speed_leg"] == pytest.approx(6.0, abs=0.3)
    assert out["moved_m"] > 5.0
    assert out["landed_z"] == pytest.approx(0.0, abs=0.01)
    assert not srv.vehicles[0].armed


def _mission_and_global(port: int, home: tuple[float, float, float]) -> dict:
    """mavutil against a PX4-personality vehicle: mission upload/download with its error
    codes (waypoint_*_send, the calls MAVProxy's wp module makes), COMMAND_INT, and a
    SET_POSITION_TARGET_GLOBAL_INT flight."""
    from sim_sitl.geodesy import geo_to_ned, ned_to_geo

    mav = mavutil.mavlink
    master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    out: dict = {}
    try:
        assert master.wait_heartbeat(timeout=10) is not None
        ts, tc = master.target_system, master.target_component

        def ack(timeout_s: float = 5.0) -> int:
            return _wait(master, lambda m: True, "MISSION_ACK", timeout_s).type

        # empty mission: MISSION_COUNT 0
        master.waypoint_request_list_send()
        out["empty_count"] = _wait(master, lambda m: True, "MISSION_COUNT", 5).count
        gp = _wait(master, lambda m: True, "GLOBAL_POSITION_INT", 5)
        lat0, lon0 = gp.lat / 1e7, gp.lon / 1e7
        wps = [(lat0 + 1e-4 * k, lon0 + 2e-4 * k, 10.0 + k) for k in range(3)]

        def upload(items, frame=mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            master.mav.mission_count_send(ts, tc, len(items), mav.MAV_MISSION_TYPE_MISSION)
            while True:
                m = master.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True,
                                      timeout=5)
                assert m is not None, "no MISSION_REQUEST_INT / MISSION_ACK"
                if m.get_type() == "MISSION_ACK":
                    return m.type
                la, lo, alt = items[m.seq]
                master.mav.mission_item_int_send(ts, tc, m.seq, frame, mav.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0,
                                                 math.nan, int(round(la * 1e7)), int(round(lo * 1e7)), alt,
                                                 mav.MAV_MISSION_TYPE_MISSION)

        out["upload"] = upload(wps)
        master.waypoint_request_list_send()
        n = _wait(master, lambda m: True, "MISSION_COUNT", 5).count
        got = []
        for seq in range(n):
            master.mav.mission_request_int_send(ts, tc, seq, mav.MAV_MISSION_TYPE_MISSION)
            it = _wait(master, lambda m, s=seq: m.seq == s, "MISSION_ITEM_INT", 5)
            got.append((it.x / 1e7, it.y / 1e7, it.z))
        master.mav.mission_ack_send(ts, tc, mav.MAV_MISSION_ACCEPTED, mav.MAV_MISSION_TYPE_MISSION)
        out["downloaded"], out["uploaded"] = got, wps
        # error codes
        out["bad_frame"] = upload(wps[:1], frame=mav.MAV_FRAME_LOCAL_NED)
        out["bad_lat"] = upload([(95.0, lon0, 10.0)])
        master.mav.mission_count_send(ts, tc, 60000, mav.MAV_MISSION_TYPE_MISSION)
        out["no_space"] = ack()
        master.mav.mission_count_send(ts, tc, 2, mav.MAV_MISSION_TYPE_MISSION)
        _wait(master, lambda m: m.seq == 0, "MISSION_REQUEST_INT", 5)
        master.mav.mission_item_int_send(ts, tc, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_NAV_WAYPOINT,
                                         0, 1, 0, 0, 0, 0, int(lat0 * 1e7), int(lon0 * 1e7), 5.0,
                                         mav.MAV_MISSION_TYPE_MISSION)
        out["out_of_sequence"] = ack()
        master.mav.mission_request_int_send(ts, tc, 7, mav.MAV_MISSION_TYPE_MISSION)
        out["bad_request"] = ack()
        master.waypoint_request_list_send()
        out["count_after_errors"] = _wait(master, lambda m: True, "MISSION_COUNT", 5).count
        master.mav.mission_ack_send(ts, tc, mav.MAV_MISSION_ACCEPTED, mav.MAV_MISSION_TYPE_MISSION)
        master.mav.mission_set_current_send(ts, tc, 2)
        out["current"] = _wait(master, lambda m: m.seq == 2, "MISSION_CURRENT", 5).total

        # COMMAND_INT: arm, then take off (z = AMSL altitude on PX4)
        master.mav.command_int_send(ts, tc, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 1, 0, 0, 0,
                                    0, 0, 0)
        out["arm_int"] = _ack(master, mav.MAV_CMD_COMPONENT_ARM_DISARM)
        master.mav.command_int_send(ts, tc, mav.MAV_FRAME_GLOBAL, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, math.nan,
                                    2**31 - 1, 2**31 - 1, home[2] + 5.0)
        out["takeoff_int"] = _ack(master, mav.MAV_CMD_NAV_TAKEOFF)
        master.mav.command_int_send(ts, tc, mav.MAV_FRAME_GLOBAL, 31999, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        out["unknown_int"] = _ack(master, 31999)
        _wait(master, lambda m: m.z < -4.7, "LOCAL_POSITION_NED", 15)

        # SET_POSITION_TARGET_GLOBAL_INT: 20 m north-east of here, 8 m above home
        lp = _wait(master, lambda m: True, "LOCAL_POSITION_NED", 5)
        tla, tlo = ned_to_geo(lp.x + 12.0, lp.y + 16.0, home[0], home[1])
        target = geo_to_ned(tla, tlo, home[0], home[1])

        def send_global():
            master.mav.set_position_target_global_int_send(0, ts, tc, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0x0DF8,
                                                           int(round(tla * 1e7)), int(round(tlo * 1e7)), 8.0,
                                                           0, 0, 0, 0, 0, 0, 0, 0)

        for _ in range(10):
            send_global()
            time.sleep(0.03)
        master.set_mode("OFFBOARD")
        out["offboard"] = _ack(master, mav.MAV_CMD_DO_SET_MODE)
        end = time.monotonic() + 120
        last = lp
        while time.monotonic() < end:
            send_global()
            m = master.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.1)
            last = m or last
            if math.hypot(last.x - target[0], last.y - target[1]) < 0.3 and abs(last.z + 8.0) < 0.1:
                break
        out["err_xy"] = math.hypot(last.x - target[0], last.y - target[1])
        out["z"] = last.z
    finally:
        master.close()
    return out


async def test_mavutil_mission_command_int_and_global_setpoints(sitl_factory):
    from sitl_helpers import open_scenario

    home = (47.397742, 8.545594, 488.0)
    srv = await sitl_factory(1, speed=2.0, scenario=open_scenario(), home_lat_deg=home[0], home_lon_deg=home[1],
                             home_alt_m=home[2])
    out = await asyncio.wait_for(asyncio.to_thread(_mission_and_global, srv.api_port(1), home), 500)
    mav = mavutil.mavlink
    assert out["empty_count"] == 0
    assert out["upload"] == mav.MAV_MISSION_ACCEPTED
    assert [(round(a, 7), round(b, 7), c) for a, b, c in out["downloaded"]] == \
        [(round(a, 7), round(b, 7), c) for a, b, c in out["uploaded"]]
    assert out["bad_frame"] == mav.MAV_MISSION_UNSUPPORTED_FRAME
    assert out["bad_lat"] == mav.MAV_MISSION_INVALID_PARAM5_X
    assert out["no_space"] == mav.MAV_MISSION_NO_SPACE
    assert out["out_of_sequence"] == mav.MAV_MISSION_INVALID_SEQUENCE
    assert out["bad_request"] == mav.MAV_MISSION_INVALID_SEQUENCE
    assert out["count_after_errors"] == 3  # failed uploads kept the mission
    assert out["current"] == 3
    assert (out["arm_int"], out["takeoff_int"]) == (mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_ACCEPTED)
    assert out["unknown_int"] == mav.MAV_RESULT_UNSUPPORTED
    assert out["offboard"] == mav.MAV_RESULT_ACCEPTED
    assert out["err_xy"] < 0.3 and out["z"] == pytest.approx(-8.0, abs=0.1)
