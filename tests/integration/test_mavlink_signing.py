"""MAVLink 2 signing at the MAVLink layer (issue 7, access): a SITL with a key and a signed
link fly; unsigned setpoints, setpoints signed with another key and replays of captured
signed setpoints are rejected, counted by cause, and do not move the vehicle; the link
rejects unsigned, forged and replayed LOCAL_POSITION_NED the same way."""

from __future__ import annotations

import asyncio
import math
import os

import pytest
from mav_helpers import Injector, decode_types, frame, running_sitl
from pymavlink.dialects.v20 import common as M

from uavbridge.mavlink import protocol as P
from uavbridge.mavlink.link import MavlinkLink
from client_helpers import until as _until

pytestmark = pytest.mark.timeout(120)
SIGNING_COUNTERS = ("rx_unsigned_rejected", "rx_bad_signature_rejected", "rx_replay_rejected")


def _counts(stats: dict) -> tuple[int, int, int]:
    return tuple(int(stats[k]) for k in SIGNING_COUNTERS)  # type: ignore[return-value]


async def test_signed_flight_rejects_unsigned_forged_and_replayed_setpoints():
    key = os.urandom(32)
    async with running_sitl(1, speed=4.0, signing_key=key) as srv:
        v = srv.vehicles[0]
        captured: list[bytes] = []

        def tap(raw: bytes, outbound: bool) -> None:
            if outbound and any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for m in decode_types(raw)):
                captured.append(raw)

        link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}", signing_key=key, tap=tap, stale_s=60.0)
        attacker = Injector()
        try:
            await link.wait_heartbeat(5)
            await link.arm()
            await link.takeoff(3.0)
            link.set_velocity_setpoint((0.0, 3.0), 0.0)  # fly east: these are the frames captured
            await link.start_offboard()
            await _until(lambda: len(captured) >= 20, 5, "signed setpoints on the wire")
            assert v.under_setpoint_control(srv.now_s) and v.setpoint.vel_m_s == pytest.approx((0.0, 3.0))
            assert all(raw[0] == 0xFD and raw[2] & M.MAVLINK_IFLAG_SIGNED for raw in captured)  # signed on the wire
            link.set_velocity_setpoint((0.0, 0.0), 0.0)  # now hold still
            await _until(lambda: v.setpoint.vel_m_s == (0.0, 0.0), 2, "the hold setpoint")
            await asyncio.sleep(0.3)
            stats0 = srv.stats()
            remote = link._remote
            api_port = srv.links[0][0].local_port
            reply_to = srv.links[0][0].reply_to
            y0 = float(srv.state[0, 1])
            counts0 = _counts(stats0)

            def sp(vel_e: float):
                return M.MAVLink_set_position_target_local_ned_message(
                    srv.time_boot_ms, 1, 1, M.MAV_FRAME_LOCAL_NED, P.TYPEMASK_VELOCITY_YAW_RATE,
                    0, 0, 0, 0.0, vel_e, 0, 0, 0, 0, 0, 0.0)

            n = 25
            for i in range(n):
                attacker.send(frame(sp(8.0), sysid=245, comp=191), api_port)  # unsigned, posing as the bridge
                attacker.send(frame(sp(8.0), sysid=245, comp=191, key=os.urandom(32), stamp=10**13 + i), api_port)
                attacker.send(captured[i], api_port)  # replay of a genuine signed setpoint
                attacker.send(frame(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)), api_port)  # unsigned HB: allowed
                await asyncio.sleep(0.02)
            await _until(lambda: sum(_counts(srv.stats())) - sum(counts0) >= 3 * n, 5, "every injected frame counted")
            await asyncio.sleep(0.1)
            un, bad, rep = (a - b for a, b in zip(_counts(srv.stats()), counts0))
            assert (un, bad, rep) == (n, n, n), f"refusals by cause: unsigned {un}, bad signature {bad}, replay {rep}"
            assert v.setpoint.vel_m_s == (0.0, 0.0) and abs(float(srv.state[0, 1]) - y0) < 1e-6, "an injected setpoint moved it"
            assert srv.links[0][0].reply_to == reply_to, "an unsigned frame redirected the vehicle's replies"
            assert link._remote == remote
            # the genuine link still commands it
            link.set_velocity_setpoint((0.0, 1.0), 0.0)
            await _until(lambda: v.setpoint.vel_m_s == (0.0, 1.0), 2, "the link's new setpoint")
            assert _counts(link.stats) == (0, 0, 0)  # the vehicle's own signed stream was all good
        finally:
            attacker.close()
            await link.close()


async def test_unsigned_commands_are_rejected_and_counted():
    key = os.urandom(32)
    async with running_sitl(1, speed=4.0, signing_key=key) as srv:
        attacker = Injector()
        try:
            port = srv.links[0][0].local_port
            gcs_port = srv.links[0][1].local_port
            c0 = _counts(srv.stats())
            for target_port in (port, gcs_port):
                attacker.send(frame(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                                   1, 0, 0, 0, 0, 0, 0)), target_port)
                attacker.send(frame(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0,
                                                                   1, 0, 0, 0, 0, 20190226, 0), key=os.urandom(32)),
                              target_port)
                attacker.send(frame(M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 30.0, 9)), target_port)
            await _until(lambda: sum(_counts(srv.stats())) - sum(c0) >= 6, 5, "every injected frame counted")
            await asyncio.sleep(0.1)
            un, bad, rep = (a - b for a, b in zip(_counts(srv.stats()), c0))
            assert (un, bad, rep) == (4, 2, 0)
            v = srv.vehicles[0]
            assert not v.armed and v.counters["reboots"] == 0 and v.params["COM_OF_LOSS_T"] == 1.0
            assert v.counters["commands"] == 0
        finally:
            attacker.close()


async def test_signed_link_rejects_unsigned_forged_and_replayed_telemetry():
    key = os.urandom(32)
    async with running_sitl(1, speed=4.0, signing_key=key) as srv:
        captured: list[bytes] = []

        def tap(raw: bytes, outbound: bool) -> None:
            if not outbound and any(m.get_type() == "LOCAL_POSITION_NED" for m in decode_types(raw)):
                captured.append(raw)

        link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}", signing_key=key, tap=tap)
        attacker = Injector()
        try:
            await link.wait_heartbeat(5)
            await _until(lambda: len(captured) >= 10, 5, "signed telemetry")
            remote = link._remote
            c0 = _counts(link.stats)
            fake_seen: list = []

            async def watch() -> None:
                async for tel in link.telemetry_stream():
                    if abs(tel.pos_ned_m[0] - 1000.0) < 1e-3:
                        fake_seen.append(tel)

            watcher = asyncio.create_task(watch())
            fake = M.MAVLink_local_position_ned_message(srv.time_boot_ms + 100, 1000.0, 0.0, -3.0, 0, 0, 0)
            hb = M.MAVLink_heartbeat_message(2, M.MAV_AUTOPILOT_PX4, 0x80 | 1, P.PX4_MODES["land"], 3, 3)
            n = 10
            for i in range(n):
                attacker.send(frame(fake, sysid=1, comp=1), link.local_port)
                attacker.send(frame(fake, sysid=1, comp=1, key=os.urandom(32), stamp=10**13 + i), link.local_port)
                attacker.send(captured[i], link.local_port)  # replayed genuine sample (link id 1: the API link)
                attacker.send(frame(hb, sysid=1, comp=1), link.local_port)  # unsigned "armed, landing"
                await asyncio.sleep(0.02)
            replayed = sum(len(decode_types(captured[i])) for i in range(n))  # a burst holds several frames
            await _until(lambda: sum(_counts(link.stats)) - sum(c0) >= 3 * n + replayed, 5, "every frame counted")
            await asyncio.sleep(0.1)
            watcher.cancel()
            un, bad, rep = (a - b for a, b in zip(_counts(link.stats), c0))
            assert (un, bad, rep) == (2 * n, n, replayed)
            assert not fake_seen and not link.armed and link.mode == "hold"
            assert link._remote == remote  # rejected frames never redirect the link
            tel = await link.next_telemetry(timeout_s=2)
            assert math.isclose(tel.pos_ned_m[0], float(srv.state[0, 0]), abs_tol=1e-3)
        finally:
            attacker.close()
            await link.close()


def test_signed_sitl_ignores_every_unsigned_command_on_both_ports():
    """With a key, even perfectly valid unsigned (or wrongly signed) commands change nothing
    on the API or the GCS link; each is counted by its cause."""
    from mav_helpers import offline_sitl, sitl_snapshot, assert_same, assert_sane

    key = os.urandom(32)
    off = offline_sitl(n=2, state="offboard", key=key)
    before = sitl_snapshot(off.srv)
    valid = [
        M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0),
        M.MAVLink_command_long_message(1, 1, M.MAV_CMD_NAV_LAND, 0, 0, 0, 0, math.nan, math.nan, math.nan, math.nan),
        M.MAVLink_command_long_message(1, 1, M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0, 1, 0, 0, 0, 0, 20190226, 0),
        M.MAVLink_command_long_message(2, 1, M.MAV_CMD_DO_SET_MODE, 0, 1, 4, 3, 0, 0, 0, 0),
        M.MAVLink_command_long_message(1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, -1, 0, 0, 0, 0, 0),
        M.MAVLink_set_mode_message(1, 1, P.PX4_MODES["hold"]),
        M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 30.0, M.MAV_PARAM_TYPE_REAL32),
        M.MAVLink_set_position_target_local_ned_message(0, 1, 1, M.MAV_FRAME_LOCAL_NED, P.TYPEMASK_VELOCITY_YAW_RATE,
                                                        0, 0, 0, 0.0, 9.0, 0, 0, 0, 0, 0, 0.0),
    ]
    n = 0
    for kind in ("api", "gcs"):
        for m in valid:
            off.feed(frame(m), 1, kind)
            off.feed(frame(m, key=os.urandom(32)), 1, kind)
            n += 1
    assert_same(before, sitl_snapshot(off.srv), "unsigned commands to a signed SITL")
    st = off.srv.stats()
    assert (st["rx_unsigned_rejected"], st["rx_bad_signature_rejected"]) == (n, n)
    assert not [m for m in off.replies(1, "api") + off.replies(1, "gcs") if m.get_type() == "COMMAND_ACK"]
    # the same commands signed with the key are obeyed (the refusals above were the signing)
    off.feed(frame(valid[1], key=key, link_id=0))
    assert off.srv.vehicles[0].mode == "land"
    assert_sane(off.srv)
