"""The SITL flies what a ground station asks of it on its own, as PX4 and ArduCopter do,
driven by pymavlink's mavutil from a thread: an uploaded mission in AUTO (PX4 AUTO.MISSION,
ArduCopter AUTO) with MISSION_ITEM_REACHED and MISSION_CURRENT, MAV_CMD_DO_REPOSITION
(PX4: to Hold there) and a GUIDED goto (ArduPilot: one SET_POSITION_TARGET_GLOBAL_INT,
held past GUID_TIMEOUT), and the refusals (on the ground, no mission, not in GUIDED)."""

from __future__ import annotations

import asyncio
import math
import time

import pytest
from pymavlink import mavutil

from client_helpers import ack as _ack, wait as _wait
from sim_sitl.geodesy import geo_to_ned, ned_to_geo

pytestmark = [pytest.mark.expensive, pytest.mark.timeout(600)]
mav = mavutil.mavlink
HOME = (47.397742, 8.545594, 488.0)
#: the mission: three waypoints (north, east) m from the takeoff point, 10 m up
LEGS = [(25.0, 0.0), (25.0, 25.0), (0.0, 25.0)]


def _upload(master, ts: int, tc: int, points: list[tuple[float, float]], alt: float) -> int:
    master.mav.mission_count_send(ts, tc, len(points), mav.MAV_MISSION_TYPE_MISSION)
    while True:
        m = master.recv_match(type=["MISSION_REQUEST_INT", "MISSION_ACK"], blocking=True, timeout=5)
        assert m is not None, "no MISSION_REQUEST_INT / MISSION_ACK"
        if m.get_type() == "MISSION_ACK":
            return m.type
        la, lo = points[m.seq]
        master.mav.mission_item_int_send(ts, tc, m.seq, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_NAV_WAYPOINT,
                                         0, 1, 0, 0, 0, math.nan, int(round(la * 1e7)), int(round(lo * 1e7)), alt,
                                         mav.MAV_MISSION_TYPE_MISSION)


def _mode_cmd(master, ts, tc, autopilot: str, name: str) -> int:
    """MAV_CMD_DO_SET_MODE as mavutil's set_mode sends it; the COMMAND_ACK's result."""
    if autopilot == "px4":
        main, sub = {"MISSION": (4, 4), "OFFBOARD": (6, 0)}[name]
    else:
        main, sub = {"AUTO": 3, "GUIDED": 4}[name], 0
    master.mav.command_long_send(ts, tc, mav.MAV_CMD_DO_SET_MODE, 0, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub,
                                 0, 0, 0, 0)
    return _ack(master, mav.MAV_CMD_DO_SET_MODE)


def _position(master) -> tuple[float, float, float]:
    gp = _wait(master, lambda m: True, "GLOBAL_POSITION_INT", 5)
    n, e = geo_to_ned(gp.lat / 1e7, gp.lon / 1e7, HOME[0], HOME[1])
    return n, e, gp.relative_alt / 1000.0


def _until_at(master, target_ne: tuple[float, float], radius_m: float, timeout_s: float) -> float:
    deadline = time.monotonic() + timeout_s
    err = math.inf
    while time.monotonic() < deadline:
        n, e, _ = _position(master)
        err = math.hypot(n - target_ne[0], e - target_ne[1])
        if err <= radius_m:
            return err
    return err


def _fly_auto(port: int, autopilot: str) -> dict:
    master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    out: dict = {}
    auto = "MISSION" if autopilot == "px4" else "AUTO"
    try:
        assert master.wait_heartbeat(timeout=10) is not None
        ts, tc = master.target_system, master.target_component
        n0, e0, _ = _position(master)
        pts = [ned_to_geo(n0 + dn, e0 + de, HOME[0], HOME[1]) for dn, de in LEGS]
        out["no_mission"] = _mode_cmd(master, ts, tc, autopilot, auto)  # on the ground, no mission
        assert _upload(master, ts, tc, pts, 10.0) == mav.MAV_MISSION_ACCEPTED
        if autopilot == "ardupilot":
            assert _mode_cmd(master, ts, tc, autopilot, "GUIDED") == mav.MAV_RESULT_ACCEPTED
        master.mav.command_long_send(ts, tc, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        assert _ack(master, mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
        out["on_ground"] = _mode_cmd(master, ts, tc, autopilot, auto)
        alt = 5.0 if autopilot == "ardupilot" else HOME[2] + 5.0  # ArduCopter: relative, PX4: AMSL
        master.mav.command_long_send(ts, tc, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, math.nan, math.nan, math.nan, alt)
        assert _ack(master, mav.MAV_CMD_NAV_TAKEOFF) == mav.MAV_RESULT_ACCEPTED
        _wait(master, lambda m: m.z < -4.7, "LOCAL_POSITION_NED", 15)
        out["auto"] = _mode_cmd(master, ts, tc, autopilot, auto)
        reached, current = [], []
        deadline = time.monotonic() + 60
        while len(reached) < len(LEGS) and time.monotonic() < deadline:
            m = master.recv_match(type=["MISSION_ITEM_REACHED", "MISSION_CURRENT"], blocking=True, timeout=0.5)
            if m is None:
                continue
            if m.get_type() == "MISSION_ITEM_REACHED":
                reached.append(m.seq)
            elif not current or current[-1] != m.seq:
                current.append(m.seq)
        out["reached"], out["current"] = reached, current
        out["state"] = _wait(master, lambda m: True, "MISSION_CURRENT", 5).mission_state
        n, e, up = _position(master)
        out["end_err"] = math.hypot(n - (n0 + LEGS[-1][0]), e - (e0 + LEGS[-1][1]))
        out["end_alt"] = up
        hb = _wait(master, lambda m: m.get_srcSystem() == ts, "HEARTBEAT", 5)
        out["mode_after"] = mavutil.mode_string_v10(hb)
        # reposition 20 m further east, from AUTO
        tla, tlo = ned_to_geo(n0 + LEGS[-1][0], e0 + LEGS[-1][1] + 20.0, HOME[0], HOME[1])

        def reposition(flags: int) -> int:
            master.mav.command_int_send(ts, tc, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_DO_REPOSITION, 0, 0,
                                        -1, flags, 0, math.nan, int(round(tla * 1e7)), int(round(tlo * 1e7)), 10.0)
            return _ack(master, mav.MAV_CMD_DO_REPOSITION)

        if autopilot == "ardupilot":
            out["reposition_not_guided"] = reposition(0)  # AUTO, no change-mode flag: refused
            # a GUIDED goto: ONE position-only SET_POSITION_TARGET_GLOBAL_INT (MAVProxy's `guided`)
            assert _mode_cmd(master, ts, tc, autopilot, "GUIDED") == mav.MAV_RESULT_ACCEPTED
            gla, glo = ned_to_geo(n0, e0, HOME[0], HOME[1])
            master.mav.set_position_target_global_int_send(0, ts, tc, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0x0DF8,
                                                           int(round(gla * 1e7)), int(round(glo * 1e7)), 10.0,
                                                           0, 0, 0, 0, 0, 0, 0, 0)
            t0 = time.monotonic()
            out["goto_err"] = _until_at(master, (n0, e0), 0.5, 30)
            out["goto_s"] = time.monotonic() - t0
            tla, tlo = ned_to_geo(n0, e0 + 20.0, HOME[0], HOME[1])
            out["reposition"] = reposition(mav.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
            target = (n0, e0 + 20.0)
        else:
            out["reposition"] = reposition(0)
            target = (n0 + LEGS[-1][0], e0 + LEGS[-1][1] + 20.0)
        out["reposition_err"] = _until_at(master, target, 0.5, 30)
        hb = _wait(master, lambda m: m.get_srcSystem() == ts, "HEARTBEAT", 5)
        out["mode_reposition"] = mavutil.mode_string_v10(hb)
    finally:
        master.close()
    return out


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
async def test_mission_flown_in_auto_and_reposition(sitl_factory, autopilot):
    from sitl_helpers import open_scenario

    srv = await sitl_factory(1, autopilot=autopilot, speed=4.0, scenario=open_scenario(), home_lat_deg=HOME[0],
                             home_lon_deg=HOME[1], home_alt_m=HOME[2])
    out = await asyncio.wait_for(asyncio.to_thread(_fly_auto, srv.api_port(1), autopilot), 500)
    px4 = autopilot == "px4"
    assert out["no_mission"] == (mav.MAV_RESULT_TEMPORARILY_REJECTED)  # on the ground is checked first
    assert out["on_ground"] == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert out["auto"] == mav.MAV_RESULT_ACCEPTED
    assert out["reached"] == [0, 1, 2]
    assert out["current"][-3:] == [0, 1, 2] or out["current"][-2:] == [1, 2], out["current"]
    assert out["state"] == mav.MISSION_STATE_COMPLETE
    assert out["end_err"] < 2.5 and out["end_alt"] == pytest.approx(10.0, abs=0.3)
    assert out["mode_after"] == ("MISSION" if px4 else "AUTO")  # holds at the last waypoint
    assert out["reposition"] == mav.MAV_RESULT_ACCEPTED and out["reposition_err"] <= 0.5
    if px4:
        assert out["mode_reposition"] in ("LOITER", "HOLD")  # AUTO.LOITER
    else:
        assert out["reposition_not_guided"] == mav.MAV_RESULT_DENIED
        assert out["goto_err"] <= 0.5 and out["goto_s"] * 4.0 > 3.0  # flown past GUID_TIMEOUT (sim s)
        assert out["mode_reposition"] == "GUIDED"


async def test_auto_without_a_flyable_mission_is_refused(sitl_factory):
    """Airborne, but the mission holds no waypoint: DENIED (PX4), and the vehicle stays put."""
    from sitl_helpers import open_scenario
    from sitl_helpers import RawClient

    srv = await sitl_factory(1, speed=4.0, scenario=open_scenario())
    v = srv.vehicles[0]
    gcs = await RawClient.open(srv.api_port(1))
    try:
        await gcs.wait("HEARTBEAT")
        assert await gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        assert await gcs.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == \
            mav.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 120
        while v.phase != "air":
            assert time.monotonic() < deadline, "no takeoff"
            await asyncio.sleep(0.02)
        assert await gcs.command(mav.MAV_CMD_MISSION_START, 0, 0) == mav.MAV_RESULT_DENIED
        assert v.mode == "hold" and v.auto_target is None
    finally:
        await gcs.aclose()
