"""The bridge's link: signing both ways, reconnect after link loss, the setpoint
streamer's stale watchdog, clean shutdown, lockstep stamping (URL parsing and key files:
tests/unit/uavbridge/mavlink/)."""

from __future__ import annotations

import asyncio
import math
import os

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl_helpers import RawClient
from zenoh_helpers import until
from uavbridge.mavlink.ports import free_udp_port
from uavbridge.mavlink.link import LinkError, MavlinkLink
from uavbridge.runtime.link_api import CommandRefused

pytestmark = pytest.mark.timeout(60)
M = mavlink2


async def test_signed_link_flies_and_unsigned_is_rejected(sitl_factory):
    key = os.urandom(32)
    srv = await sitl_factory(1, signing_key=key, speed=4.0)
    v = srv.vehicles[0]
    api = srv.links[0][0]

    # an unsigned client: it hears the vehicle but its commands and setpoints are dropped
    cl = await RawClient.open(srv.api_port(1))
    await cl.wait("HEARTBEAT")
    assert all(m._signed is False for m in cl.of_type("HEARTBEAT"))  # it cannot check them
    cl.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    cl.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0x05C7, 0, 0, 0, 5, 0, 0, 0, 0, 0, 0, 0)
    await asyncio.sleep(0.5)
    assert not v.armed and v.counters["setpoints"] == 0
    assert api.rx.rx_unsigned_rejected >= 2
    assert not [m for m in cl.of_type("COMMAND_ACK")]
    await cl.aclose()

    # a client with the wrong key is rejected too
    bad = await RawClient.open(srv.api_port(1), signing_key=os.urandom(32))
    for _ in range(50):
        if bad.peer is not None:
            break
        await asyncio.sleep(0.05)
    assert bad.peer is not None and not bad.of_type("HEARTBEAT")  # it cannot verify the vehicle either
    assert bad.rx.rx_bad_signature_rejected > 0  # the vehicle's frames fail its key
    before = api.rx.rx_bad_signature_rejected
    bad.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    await asyncio.sleep(0.5)
    assert not v.armed and api.rx.rx_bad_signature_rejected > before
    await bad.aclose()

    # the bridge signs, and checks the vehicle's signatures
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}", signing_key=key)
    try:
        await link.wait_heartbeat(5)
        await link.arm()
        await link.takeoff(3.0)
        assert v.armed and v.airborne
        assert link.stats["rx_unsigned_rejected"] == 0
    finally:
        await link.close()

    # and an unsigned vehicle cannot talk to a signing link
    srv2 = await sitl_factory(1)
    link2 = await MavlinkLink.open(f"udpin:127.0.0.1:{srv2.api_port(1)}", signing_key=key)
    try:
        with pytest.raises(LinkError):
            await link2.wait_heartbeat(1.5)
        assert link2.stats["rx_unsigned_rejected"] > 0
    finally:
        await link2.close()


async def test_reconnect_after_link_loss(sitl_factory):
    base = free_udp_port()
    srv = await sitl_factory(1, api_port_base=base)
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}", link_timeout_s=1.0)
    try:
        await link.wait_heartbeat(5)
        await srv.close()  # the vehicle goes away
        await until(lambda: link.stats["link_lost"] >= 1, timeout_s=60.0, what="link_lost")
        assert link.stats["link_lost"] == 1
        with pytest.raises(LinkError):
            await link.wait_heartbeat(0.2)
        srv2 = await sitl_factory(1, api_port_base=base)  # comes back from another socket
        assert await link.wait_heartbeat(5) == 1
        assert link.stats["reconnects"] >= 1
        t = await link.next_telemetry(timeout_s=3)
        assert t.pos_ned_m == pytest.approx(tuple(srv2.state[0, :2]), abs=1e-3)
        await link.arm()  # commands reach the new vehicle
        assert srv2.vehicles[0].armed
    finally:
        await link.close()


async def test_streamer_watchdog_sends_hold_when_stale(sitl_factory):
    srv = await sitl_factory(1, speed=4.0)
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}", stale_s=0.4, stream_hz=20.0)
    v = srv.vehicles[0]
    try:
        await link.wait_heartbeat(5)
        await link.arm()
        await link.takeoff(3.0)
        link.set_velocity_setpoint((8.0, 0.0), 0.0)
        await link.start_offboard()
        await until(lambda: v.setpoint is not None and v.setpoint.vel_m_s[0] == pytest.approx(8.0), timeout_s=60.0,
                    what="the 8 m/s setpoint at the vehicle")
        # the controller went quiet (stale_s): the streamer now sends zeros
        await until(lambda: link.stats["watchdog_holds"] >= 1 and v.setpoint.vel_m_s == (0.0, 0.0), timeout_s=60.0,
                    what="the watchdog's hold at the vehicle")
        assert link.stats["watchdog_holds"] == 1
        assert v.mode == "offboard" and not v.failsafe  # the stream itself stays alive
        await until(lambda: srv.state[0, 3] < 0.5, timeout_s=60.0, what="the vehicle slowing down")
        link.set_velocity_setpoint((4.0, 0.0), 0.0)  # fresh again
        await until(lambda: v.setpoint.vel_m_s[0] == pytest.approx(4.0), timeout_s=60.0,
                    what="the fresh 4 m/s setpoint at the vehicle")
        assert link.stats["watchdog_holds"] == 1
        with pytest.raises(ValueError):
            link.set_velocity_setpoint((math.nan, 0.0), 0.0)
    finally:
        await link.close()


async def test_hold_and_lockstep_stamp(sitl_factory):
    srv = await sitl_factory(1, clock="lockstep", speed=10.0)
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}", stale_s=5.0)
    try:
        await link.wait_heartbeat(5)
        await link.arm()
        await link.takeoff(3.0)
        await link.start_offboard()
        link.stream_enabled = False  # from here only the stamped answers below reach the vehicle
        # a legacy client (lockstep_expect 0) attaches with its first answer to the step that is
        # current when it arrives: the world may have stepped on since link.latest, so answer
        # until one is taken (an event, not a wall-clock guess)
        t = link.latest
        for _ in range(50):
            await link.send_velocity_setpoint((3.0, 0.0), 0.0, time_boot_ms=t.time_boot_ms)
            t2 = await link.next_telemetry(newer_than_ms=t.time_boot_ms)
            taken = srv.vehicles[0].locked_step_ms == t.time_boot_ms
            t = t2
            if taken:
                break
        else:
            raise AssertionError("no answer was taken as a lockstep step's answer")
        for _ in range(5):  # attached: answering each sample releases exactly one step
            await link.send_velocity_setpoint((3.0, 0.0), 0.0, time_boot_ms=t.time_boot_ms)
            t2 = await link.next_telemetry(newer_than_ms=t.time_boot_ms)
            assert t2.time_boot_ms == t.time_boot_ms + 100
            assert srv.vehicles[0].locked_step_ms == t.time_boot_ms
            t = t2
        await link.hold()
        assert link.mode == "hold" and srv.vehicles[0].mode == "hold"
        assert srv.lockstep_timeouts == 0
    finally:
        await link.close()


async def test_clean_shutdown(sitl_factory):
    srv = await sitl_factory(1)
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}")
    await link.wait_heartbeat(5)
    stream = link.telemetry_stream()
    first = await asyncio.wait_for(stream.__anext__(), 3)
    # the stream carries the vehicle's step stamps: whole 100 ms steps, strictly increasing
    # (none twice), never ahead of the SITL's clock
    stamps = [first.time_boot_ms]
    for _ in range(3):
        stamps.append((await asyncio.wait_for(stream.__anext__(), 3)).time_boot_ms)
    assert all(s % 100 == 0 for s in stamps), stamps
    assert all(b > a for a, b in zip(stamps, stamps[1:])), stamps
    assert 0 < stamps[-1] <= srv.time_boot_ms, (stamps, srv.time_boot_ms)
    waiter = asyncio.create_task(link.next_telemetry(timeout_s=30))
    await asyncio.sleep(0)
    await link.close()
    await link.close()  # idempotent
    with pytest.raises(LinkError):
        await waiter
    with pytest.raises(StopAsyncIteration):
        await asyncio.wait_for(stream.__anext__(), 2)
    assert not [t for t in asyncio.all_tasks() if t.get_name().startswith("link-")]
    assert link._transport.is_closing()


async def test_request_rates_disarm_and_refusals(sitl_factory):
    srv = await sitl_factory(1, speed=2.0)
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}")
    try:
        await link.wait_heartbeat(5)
        await link.request_rates({M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 2.0, M.MAVLINK_MSG_ID_BATTERY_STATUS: 0})
        api = srv.links[0][0]
        assert api.every_steps["LOCAL_POSITION_NED"] == 5 and api.every_steps["BATTERY_STATUS"] == 0
        t0 = (await link.next_telemetry()).time_boot_ms
        t1 = (await link.next_telemetry(newer_than_ms=t0)).time_boot_ms
        assert t1 - t0 == 500  # 2 Hz in simulated time
        with pytest.raises(LinkError, match="refused"):
            await link.request_rates({424242: 1.0})
        with pytest.raises(CommandRefused, match="refused"):
            await link.takeoff(3.0)  # not armed
        await link.arm()
        await link.disarm()
        assert not srv.vehicles[0].armed
        with pytest.raises(LinkError, match="unknown"):
            await link.set_mode("warp")
    finally:
        await link.close()


async def test_link_over_tcp_reassembles_frames_split_across_segments():
    """``tcp:HOST:PORT`` (ArduPilot SITL's serial-over-TCP): a byte stream, so a frame cut
    between two segments must still decode (UDP's per-datagram reset would drop it), and
    what the link sends reaches the server on the same connection."""
    from pymavlink.dialects.v20 import common as mavlink2

    from uavbridge.mavlink import protocol as P
    from uavbridge.mavlink.link import MavlinkLink

    got = bytearray()
    got_event = asyncio.Event()
    vehicle = P.new_codec(lambda b: None, 1, 1)
    hb = vehicle.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                  mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, mavlink2.MAV_STATE_STANDBY).pack(vehicle)

    writers = []

    async def serve(reader, writer):
        writers.append(writer)
        for _ in range(20):  # one HEARTBEAT every 50 ms, each cut in two segments
            writer.write(hb[:7])
            await writer.drain()
            await asyncio.sleep(0.02)
            writer.write(hb[7:])
            await writer.drain()
            await asyncio.sleep(0.03)
            try:
                got.extend(await asyncio.wait_for(reader.read(4096), 0.001))
                if got:
                    got_event.set()
            except TimeoutError:
                pass
        writer.close()

    server = await asyncio.start_server(serve, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    link = await MavlinkLink.open(f"tcp:127.0.0.1:{port}", target_system=1)
    try:
        assert await link.wait_heartbeat(5) == 1
        assert link.autopilot == P.ARDUPILOT
        assert link.stats["rx_truncated"] == 0 and link.stats["rx_packets"] >= 1
        await asyncio.wait_for(got_event.wait(), 5)  # the link's own GCS heartbeat came back up the stream
        assert got[0] == 0xFD
    finally:
        await link.close()
        for w in writers:
            w.close()
        server.close()
        await server.wait_closed()


async def test_tcp_link_to_nobody_is_a_link_error():
    from uavbridge.mavlink.link import LinkError, MavlinkLink
    from uavbridge.mavlink.ports import free_tcp_port

    port = free_tcp_port()
    with pytest.raises(LinkError, match="cannot connect"):
        await MavlinkLink.open(f"tcp:127.0.0.1:{port}")


async def test_takeoff_after_an_auto_disarm_is_refused_and_flies_once_armed_again(sitl_factory):
    """What the agent's real-time take-off retry (Agent._take_off) stands on, on the real
    link and SITL: a vehicle that auto-disarmed on the ground after the armed HEARTBEAT
    refuses the take-off (a CommandRefused LinkError; the link may still believe it
    armed), and arming again makes the same take-off fly."""
    srv = await sitl_factory(1, speed=4.0)
    v = srv.vehicles[0]
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}")
    try:
        await link.wait_heartbeat(5)
        assert v.set_param("COM_DISARM_PRFLT", 0.5)  # a starved client's take-off comes later than this
        await link.arm()
        await until(lambda: not v.armed, 10, "the auto-disarm")
        with pytest.raises(CommandRefused, match="refused"):
            await link.takeoff(3.0)
        v.set_param("COM_DISARM_PRFLT", 10.0)
        await link.arm()
        await link.takeoff(3.0)
        assert v.armed and link.reached_altitude(3.0)  # flown up, on the refused-then-re-armed path
    finally:
        await link.close()
