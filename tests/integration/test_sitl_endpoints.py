"""The SITL's endpoints on a free port plan (uavbridge.mavlink.endpoints): 12 PX4
vehicles whose instances >= 10 share one API port, each agent hearing and moving only
its own vehicle; clients connecting out to PX4's fixed local ports; ArduPilot's MAVLink
TCP server (several clients, frames split across segments). The stacks' own default
ports are in test_client_defaults.py."""

from __future__ import annotations

import asyncio
import socket

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sitl_helpers import RawClient
from uavbridge.mavlink import protocol as P
from uavbridge.mavlink.link import MavlinkLink
from client_helpers import until as _until

pytestmark = pytest.mark.timeout(180)
M = mavlink2


async def test_twelve_px4_vehicles_each_agent_hears_and_moves_only_its_own(sitl_factory):
    n = 12
    srv = await sitl_factory(n, speed=2.0)
    plan = srv.plan
    shared = plan.api_port_base + 9
    assert [plan.api_port(i) for i in (10, 11, 12)] == [shared] * 3  # PX4: every instance >= 9 sends there
    assert len({plan.api_port(i) for i in range(1, 11)}) == 10 and plan.gcs_port not in map(plan.api_port, range(1, 13))
    start = {i: tuple(srv.state[i - 1, :2]) for i in range(1, n + 1)}
    assert len({(round(x, 1), round(y, 1)) for x, y in start.values()}) == n  # else "its own position" proves nothing

    links = {i: await MavlinkLink.open(plan.agent_url(i), target_system=i, stale_s=60.0) for i in range(1, n + 1)}
    try:
        assert links[10]._mode_dir == "in" and links[11]._mode_dir == "out" and links[12]._mode_dir == "out"
        for i, link in links.items():
            assert await link.wait_heartbeat(15) == i
        for i, link in links.items():
            t = await link.next_telemetry(timeout_s=10)
            assert t.pos_ned_m == pytest.approx(start[i], abs=1e-3), f"agent {i} sees another vehicle's position"
        # the agent listening on the shared port got vehicles 11 and 12's traffic and ignored it
        assert links[10].stats["rx_other_system"] > 0
        assert all(links[i].stats["rx_other_system"] == 0 for i in range(1, 10))

        # every agent streams its own setpoint: each vehicle receives exactly its agent's
        for i, link in links.items():
            link.set_velocity_setpoint((0.1 * i, 0.0), 0.0)
        await _until(lambda: all(v.counters["setpoints"] >= 5 for v in srv.vehicles), 30, "setpoints at every vehicle")
        for v in srv.vehicles:
            assert v.setpoint is not None and v.setpoint.vel_m_s == pytest.approx((0.1 * v.sysid, 0.0)), v.sysid
            assert v.counters["setpoints_ignored"] == 0, f"vehicle {v.sysid} got another vehicle's setpoints"

        # two of the shared-port vehicles fly (one agent listening, one connected out)
        movers = (10, 12)
        for i, link in links.items():
            link.set_velocity_setpoint((2.0, 0.0) if i in movers else (0.0, 0.0), 0.0)
        for i in movers:
            await links[i].arm()
            await links[i].takeoff(3.0)
            await links[i].start_offboard()
        assert [v.sysid for v in srv.vehicles if v.armed] == list(movers)
        await _until(lambda: all(srv.state[i - 1, 0] > start[i][0] + 3.0 for i in movers), 30, "the movers north")
        for i in range(1, n + 1):
            if i not in movers:
                assert tuple(srv.state[i - 1, :2]) == pytest.approx(start[i], abs=1e-6), f"vehicle {i} moved"
        assert all(v.counters["setpoints_ignored"] == 0 for v in srv.vehicles)
    finally:
        for link in links.values():
            await link.close()


async def test_udpout_to_px4_fixed_local_ports(sitl_factory):
    """PX4 binds instance k's API socket to 14580+k and its GCS socket to 18570+k: a client
    sending there becomes a destination (and the stream port still gets the stream)."""
    srv = await sitl_factory(2)
    plan = srv.plan
    assert [api.local_port for api, _ in srv.links] == [plan.api_local_port_base, plan.api_local_port_base + 1]
    assert [gcs.local_port for _, gcs in srv.links] == [plan.gcs_local_port_base, plan.gcs_local_port_base + 1]
    listener = await RawClient.open(plan.api_port(2))
    api = await MavlinkLink.open(f"udpout:127.0.0.1:{plan.api_local_port(2)}", target_system=2)
    gcs = await MavlinkLink.open(f"udpout:127.0.0.1:{plan.gcs_local_port(2)}", target_system=2)
    try:
        assert await api.wait_heartbeat(10) == 2 and await gcs.wait_heartbeat(10) == 2
        t = await api.next_telemetry(timeout_s=10)
        assert t.pos_ned_m == pytest.approx(tuple(srv.state[1, :2]), abs=1e-3)
        await api.arm()  # the COMMAND_ACK comes back to the client that connected out
        assert srv.vehicles[1].armed and not srv.vehicles[0].armed
        await gcs.disarm()
        assert not srv.vehicles[1].armed
        assert listener.of_type("HEARTBEAT") and {m.get_srcSystem() for m in listener.of_type("HEARTBEAT")} == {2}
    finally:
        await api.close()
        await gcs.close()
        await listener.aclose()


class _TcpClient:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer
        self.rx = P.RxCounters()
        self.mav = P.new_codec(self._send, 255, 190)
        self.msgs: list = []
        self.task = asyncio.create_task(self._read())

    @classmethod
    async def open(cls, port: int) -> "_TcpClient":
        r, w = await asyncio.open_connection("127.0.0.1", port)
        w.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return cls(r, w)

    def _send(self, buf: bytes) -> None:
        self.writer.write(bytes(buf))

    async def _read(self) -> None:
        while data := await self.reader.read(4096):
            self.msgs += P.parse_stream(self.mav, data, self.rx)

    def of(self, t: str) -> list:
        return [m for m in self.msgs if m.get_type() == t]

    async def send_split(self, msg) -> None:
        """One frame, a byte per segment (TCP_NODELAY, a drain between bytes)."""
        frame = msg.pack(self.mav)
        for b in frame:
            self.writer.write(bytes([b]))
            await self.writer.drain()
            await asyncio.sleep(0.002)

    async def close(self) -> None:
        self.task.cancel()
        self.writer.close()
        await asyncio.gather(self.task, return_exceptions=True)


async def test_ardupilot_tcp_server_per_instance(sitl_factory):
    srv = await sitl_factory(2, autopilot="ardupilot")
    plan = srv.plan
    assert plan.tcp_port(2) == plan.tcp_port(1) + 10  # SITL instance k: 5760 + 10k
    a = await _TcpClient.open(plan.tcp_port(1))
    b = await _TcpClient.open(plan.tcp_port(1))  # several clients at once
    c = await _TcpClient.open(plan.tcp_port(2))
    try:
        await _until(lambda: a.of("HEARTBEAT") and b.of("HEARTBEAT") and c.of("HEARTBEAT"), 10, "heartbeats over TCP")
        await _until(lambda: a.of("LOCAL_POSITION_NED") and c.of("LOCAL_POSITION_NED"), 10, "telemetry over TCP")
        assert {m.get_srcSystem() for m in a.msgs + b.msgs} == {1} and {m.get_srcSystem() for m in c.msgs} == {2}
        assert a.of("HEARTBEAT")[0].autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA
        # a command whose frame spans many segments is parsed and answered on every client
        await a.send_split(M.MAVLink_command_long_message(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        await _until(lambda: srv.vehicles[0].armed, 10, "armed over TCP")
        await _until(lambda: a.of("COMMAND_ACK") and b.of("COMMAND_ACK"), 5, "the ACK on both clients")
        assert a.of("COMMAND_ACK")[0].result == M.MAV_RESULT_ACCEPTED and not srv.vehicles[1].armed
        assert a.rx.rx_bad_crc == 0 and srv.stats()["rx_bad_crc"] == 0
        assert len(srv.tcp_servers[0].clients) == 2
        await b.close()
        await _until(lambda: len(srv.tcp_servers[0].clients) == 1, 5, "the closed client forgotten")
    finally:
        for cl in (a, b, c):
            await cl.close()
