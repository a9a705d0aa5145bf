"""Stock clients on their default connection strings against `python -m sim_sitl -n 1`
with its default ports (the stacks' own): MAVSDK ``udpin://...:14540`` (PX4) and
``tcpout://127.0.0.1:5760`` (ArduPilot), pymavlink ``udpin:127.0.0.1:14540`` and
``tcp:127.0.0.1:5760`` (MAVProxy's ``--master``). The only tests on fixed ports: a port
already taken on this machine fails the test with a message saying which (never a skip)."""

from __future__ import annotations

import math
import socket
import time

import pytest
from pymavlink import mavutil

from uavbridge.mavlink.endpoints import PortPlan

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402  a declared dev dependency
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402

# the stacks' fixed ports: with xdist, these tests run in one worker, one after the other
pytestmark = [pytest.mark.expensive, pytest.mark.timeout(600), pytest.mark.xdist_group("default-ports")]

HOME = (47.397742, 8.545594, 488.0)  # the SITL's default home


def _require_free(udp: list[int], tcp: list[int]) -> None:
    """Fail (not skip) with the port's name when one this test binds is taken."""
    for kind, ports in ((socket.SOCK_DGRAM, udp), (socket.SOCK_STREAM, tcp)):
        for port in ports:
            with socket.socket(socket.AF_INET, kind) as s:
                try:
                    s.bind(("127.0.0.1", port))
                except OSError as exc:
                    proto = "UDP" if kind == socket.SOCK_DGRAM else "TCP"
                    pytest.fail(f"default port {proto} 127.0.0.1:{port} is taken on this machine ({exc.strerror}): "
                                f"this test needs the stack's own ports (stop the other SITL / client)")


def _sitl(sitl_process, autopilot: str) -> dict:
    plan = PortPlan.default(autopilot, 1)
    # what the SITL binds (PX4: 14580, 18570; ArduPilot: TCP 5760) and what the client binds (14540)
    _require_free([p for p in (plan.api_local_port(1), plan.gcs_local_port(1)) if p] + [plan.api_port(1)],
                  plan.tcp_ports())
    _proc, ports = sitl_process("-n", "1", "--autopilot", autopilot, "--scenario", "open")  # no port flag
    return ports


async def _mavsdk_sees_vehicle_1(url: str) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as sdk:
        await sdk.add_any_connection(url)
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None, f"MAVSDK on {url} saw no autopilot"
        assert await system.get_system_id() == 1
        tel = TelemetryAsync(system)
        deadline = time.monotonic() + 120
        pos = await tel.position()
        while math.isnan(pos.latitude_deg) and time.monotonic() < deadline:
            pos = await tel.position()
        assert abs(pos.latitude_deg - HOME[0]) < 0.01 and abs(pos.longitude_deg - HOME[1]) < 0.01
        assert pos.absolute_altitude_m == pytest.approx(HOME[2], abs=0.5)
        assert not await tel.armed()


async def test_mavsdk_default_px4_udpin_14540(sitl_process):
    ports = _sitl(sitl_process, "px4")
    assert ports["vehicles"][0]["api_port"] == 14540
    await _mavsdk_sees_vehicle_1("udpin://127.0.0.1:14540")


async def test_mavsdk_default_ardupilot_tcpout_5760(sitl_process):
    ports = _sitl(sitl_process, "ardupilot")
    assert ports["vehicles"][0]["tcp_port"] == 5760
    await _mavsdk_sees_vehicle_1("tcpout://127.0.0.1:5760")


def _mavutil_reads(url: str, autopilot: int) -> None:
    master = mavutil.mavlink_connection(url, source_system=255)
    try:
        hb = master.wait_heartbeat(timeout=15)
        assert hb is not None, f"pymavlink on {url}: no HEARTBEAT"
        assert master.target_system == 1 and hb.autopilot == autopilot
        m = master.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=10)
        assert m is not None and abs(m.lat / 1e7 - HOME[0]) < 0.01
    finally:
        master.close()


def test_pymavlink_default_px4_udpin_14540(sitl_process):
    _sitl(sitl_process, "px4")
    _mavutil_reads("udpin:127.0.0.1:14540", mavutil.mavlink.MAV_AUTOPILOT_PX4)


def test_pymavlink_default_ardupilot_tcp_5760(sitl_process):
    _sitl(sitl_process, "ardupilot")
    _mavutil_reads("tcp:127.0.0.1:5760", mavutil.mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)
