"""Per-vehicle frames and clocks of the SITL (sim_sitl.frames): what a stock pymavlink
client reads agrees with itself (GPS_GLOBAL_ORIGIN, HOME_POSITION, GLOBAL_POSITION_INT,
LOCAL_POSITION_NED, SYSTEM_TIME), the lockstep protocol waits for each vehicle's own stamp,
and a reboot restarts a staggered vehicle clock that the agents' clock mapping re-learns."""

from __future__ import annotations

import asyncio
import time
from dataclasses import replace

import pytest
from pymavlink import mavutil

from sim_sitl.config import boot_offset_ms
from uavbridge.mavlink.link import MavlinkLink
from uavbridge.mavlink.ports import free_port_plan
from uavbridge.models.geodesy import DEFAULT_ORIGIN, GeoPoint, from_e7, reframe, to_geodetic, to_ned
from uavbridge.runtime.frames import VehicleClock

pytestmark = pytest.mark.timeout(600)
HOME = GeoPoint(*DEFAULT_ORIGIN)
M = mavutil.mavlink
WANT = ("GPS_GLOBAL_ORIGIN", "HOME_POSITION", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "SYSTEM_TIME")


def _read_vehicle(port: int) -> dict:
    """One stock mavutil client: request GPS_GLOBAL_ORIGIN and HOME_POSITION, then collect one
    of each WANT message (LOCAL_POSITION_NED and GLOBAL_POSITION_INT of the same step)."""
    master = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    try:
        assert master.wait_heartbeat(timeout=10) is not None
        acks, n_acks = {}, 0
        for msg_id in (M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, M.MAVLINK_MSG_ID_HOME_POSITION):
            master.mav.command_long_send(master.target_system, master.target_component, M.MAV_CMD_REQUEST_MESSAGE,
                                         0, msg_id, 0, 0, 0, 0, 0, 0)
        got: dict = {}
        local_by_ms: dict[int, object] = {}
        # until every WANT message and both requests' acks came (``acks`` is keyed by the
        # command: both acks are of MAV_CMD_REQUEST_MESSAGE, so count them); a hang bound
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (len(got) < len(WANT) or n_acks < 2):
            m = master.recv_match(type=[*WANT, "COMMAND_ACK"], blocking=True, timeout=0.5)
            if m is None:
                continue
            t = m.get_type()
            if t == "COMMAND_ACK":
                acks[m.command] = m.result
                n_acks += 1
            elif t == "LOCAL_POSITION_NED":
                local_by_ms[m.time_boot_ms] = m
            elif t == "GLOBAL_POSITION_INT":
                if m.time_boot_ms in local_by_ms:
                    got["GLOBAL_POSITION_INT"], got["LOCAL_POSITION_NED"] = m, local_by_ms[m.time_boot_ms]
            else:
                got.setdefault(t, m)
        assert set(got) == set(WANT), f"got only {sorted(got)}"
        got["acks"] = acks
        return got
    finally:
        master.close()


async def test_a_stock_client_reads_consistent_frames_and_clocks(sitl_process):
    plan = replace(free_port_plan("px4", 3), gcs_port=None)
    _p, ports = sitl_process("-n", "3", *plan.to_argv(), "--speed", "2")
    assert ports["gcs_port"] is None
    seen = {}
    for sysid in (2, 3):
        seen[sysid] = await asyncio.to_thread(_read_vehicle, plan.api_port(sysid))
    for sysid, g in seen.items():
        assert g["acks"] == {M.MAV_CMD_REQUEST_MESSAGE: M.MAV_RESULT_ACCEPTED}
        o = g["GPS_GLOBAL_ORIGIN"]
        origin = from_e7(o.latitude, o.longitude, o.altitude)
        assert origin.alt_m == HOME.alt_m
        # its own EKF origin is its spawn point: it sits at (0, 0) of its local frame (e7 grid: ~1 cm)
        loc, gp = g["LOCAL_POSITION_NED"], g["GLOBAL_POSITION_INT"]
        assert abs(loc.x) < 0.02 and abs(loc.y) < 0.02
        # GLOBAL_POSITION_INT is LOCAL_POSITION_NED about that origin (same step)
        p = to_geodetic(loc.x, loc.y, loc.z, origin)
        assert to_ned(from_e7(gp.lat, gp.lon, gp.alt), p) == pytest.approx((0, 0, 0), abs=0.02)
        assert gp.relative_alt == pytest.approx(-loc.z * 1000, abs=1)
        # HOME_POSITION: the same point, its local x, y about the origin
        h = g["HOME_POSITION"]
        assert to_ned(from_e7(h.latitude, h.longitude, h.altitude), origin) == pytest.approx((h.x, h.y, -h.z),
                                                                                             abs=0.02)
    # separate origins: the two spawn points are apart, and in the mission frame (about the
    # SITL's home) where the shared-origin world has them
    o2, o3 = (from_e7(seen[i]["GPS_GLOBAL_ORIGIN"].latitude, seen[i]["GPS_GLOBAL_ORIGIN"].longitude, 0)
              for i in (2, 3))
    assert o2 != o3
    spawn = {i: reframe(seen[i]["LOCAL_POSITION_NED"].x, seen[i]["LOCAL_POSITION_NED"].y,
                        from_e7(seen[i]["GPS_GLOBAL_ORIGIN"].latitude, seen[i]["GPS_GLOBAL_ORIGIN"].longitude,
                                seen[i]["GPS_GLOBAL_ORIGIN"].altitude), HOME) for i in (2, 3)}
    assert abs(spawn[2][0] - spawn[3][0]) + abs(spawn[2][1] - spawn[3][1]) > 1.0
    # staggered clocks: time_boot_ms - UTC differs per vehicle by the boot offsets; UTC is common
    skew = {i: seen[i]["SYSTEM_TIME"].time_unix_usec // 1000 - seen[i]["SYSTEM_TIME"].time_boot_ms for i in (2, 3)}
    assert skew[2] - skew[3] == boot_offset_ms(3) - boot_offset_ms(2) != 0


async def test_mission_frame_of_separate_origins_is_the_shared_world(sitl_factory):
    from sim_sitl.frames import SitlFrames  # noqa: F401  (the module under test)
    shared = await sitl_factory(3)
    sep = await sitl_factory(3, separate_origins=True, stagger_boot=True)
    for i in range(3):
        (xs, ys), (xl, yl) = shared._step_values()[i][:2], sep._step_values()[i][:2]
        assert (xs, ys) != (xl, yl)
        assert reframe(xl, yl, sep.frames.origins[i], HOME) == pytest.approx((xs, ys), abs=1e-6)
        assert shared._geo(i) == sep._geo(i)  # GLOBAL_POSITION_INT: the world's, either way


async def _answer_own_stamps(link: MavlinkLink, stop: asyncio.Event, log: list) -> None:
    """A lockstep agent's telemetry side: answer every step with its own time_boot_ms."""
    last = -1
    while not stop.is_set():
        tel = await link.next_telemetry(timeout_s=30)
        if tel.time_boot_ms == last:
            continue
        last = tel.time_boot_ms
        log.append((tel.time_boot_ms, link.system_time))
        await link.send_velocity_setpoint((0.0, 0.0), 0.0, time_boot_ms=tel.time_boot_ms)


async def test_lockstep_waits_for_each_vehicles_own_stamp(sitl_factory):
    srv = await sitl_factory(2, clock="lockstep", speed=10.0, lockstep_expect=2, stagger_boot=True,
                             separate_origins=True)
    assert srv.vehicle_ms(1) != srv.vehicle_ms(2)
    links = [await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(i)}") for i in (1, 2)]
    stop = asyncio.Event()
    try:
        for link in links:
            link.stream_enabled = False
        tasks = [asyncio.create_task(_answer_own_stamps(links[0], stop, []))]
        # vehicle 2 answers with the world's step time instead of its own clock: not an answer
        await links[1].wait_heartbeat(5)
        for _ in range(3):
            await links[1].send_velocity_setpoint((0.0, 0.0), 0.0, time_boot_ms=srv.time_boot_ms)
            await asyncio.sleep(0.1)
        assert srv.step_index == 0 and srv._missing() == [2]
        tasks.append(asyncio.create_task(_answer_own_stamps(links[1], stop, [])))
        deadline = time.monotonic() + 120
        while srv.step_index < 10:
            assert time.monotonic() < deadline, "lockstep did not step with both vehicles' own stamps"
            await asyncio.sleep(0.02)
        assert srv.lockstep_timeouts == 0
    finally:
        stop.set()
        for t in tasks:
            t.cancel()
        for link in links:
            await link.close()


async def test_a_reboot_restarts_a_staggered_clock_and_the_mapping_relearns(sitl_factory):
    srv = await sitl_factory(1, clock="lockstep", speed=10.0, lockstep_expect=1, stagger_boot=True,
                             separate_origins=True)
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}")
    link.stream_enabled = False
    stop = asyncio.Event()
    seen: list = []
    task = asyncio.create_task(_answer_own_stamps(link, stop, seen))
    try:
        deadline = time.monotonic() + 120
        while srv.step_index < 15:
            assert time.monotonic() < deadline
            await asyncio.sleep(0.02)
        k_reboot = srv.step_index
        srv.restart_vehicle(1)
        assert srv.vehicle_ms(1) == 0  # its own clock restarts; the world's does not
        while srv.step_index < k_reboot + 15:
            assert time.monotonic() < deadline + 120
            await asyncio.sleep(0.02)
    finally:
        stop.set()
        task.cancel()
        await link.close()
    boots = [b for b, _ in seen]
    back = [i for i in range(1, len(boots)) if boots[i] < boots[i - 1]]
    # time_boot_ms restarted once, at 0 (the first sample after it within a step of it)
    assert len(back) == 1 and boots[back[0]] <= 100
    clock = VehicleClock(srv.cfg.utc_start_unix_ms)
    swarm = [clock.swarm_ms(b, p) for b, p in seen]
    # one swarm time base across the reboot: the common UTC's step time (each sample's
    # SYSTEM_TIME came with it in the step's burst), strictly increasing
    assert all(p[1] == b for b, p in seen)
    assert swarm == [p[0] // 1000 - srv.cfg.utc_start_unix_ms for _b, p in seen]
    assert all(b > a for a, b in zip(swarm, swarm[1:]))
    assert swarm[0] == seen[0][0] - boot_offset_ms(1)
    assert clock.restarts == 1 and clock.relearned == 1
