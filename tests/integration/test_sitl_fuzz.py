"""Hostile input never crashes the SITL or the link: garbage, truncated, oversized and
wrong-CRC datagrams, unknown message ids, and valid frames with NaN/inf/huge fields are
dropped (or clamped) and counted; the receive path keeps working afterwards."""

from __future__ import annotations

import asyncio
import math
import struct

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl.config import SitlConfig
from sim_sitl.server import SitlServer, VehicleLink
from sitl_helpers import open_scenario
from uavbridge.mavlink.link import MavlinkLink

hostile_float = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, 0.0]),
                          st.floats(width=32, allow_nan=True, allow_infinity=True))
u8 = st.integers(0, 255)
u16 = st.integers(0, 65535)
u32 = st.integers(0, 2**32 - 1)


def _frame(msg, sysid: int = 255, comp: int = 190) -> bytes:
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=comp)
    return bytes(msg.pack(mav))


@st.composite
def hostile_to_vehicle(draw) -> bytes:
    """A valid frame a GCS could send, with hostile values."""
    f = hostile_float
    kind = draw(st.sampled_from(["sp", "cmd", "cmdint", "mode", "param_set", "param_read", "interval", "ping", "ts"]))
    if kind == "sp":
        m = mavlink2.MAVLink_set_position_target_local_ned_message(
            draw(u32), draw(st.sampled_from([1, 0, 2])), 1, draw(u8), draw(u16), draw(f), draw(f), draw(f),
            draw(f), draw(f), draw(f), draw(f), draw(f), draw(f), draw(f), draw(f))
    elif kind == "cmd":
        m = mavlink2.MAVLink_command_long_message(1, 1, draw(st.sampled_from([400, 176, 22, 21, 511, 512, 520, 0, 65535])),
                                                  draw(u8), *[draw(f) for _ in range(7)])
    elif kind == "cmdint":
        m = mavlink2.MAVLink_command_int_message(1, 1, draw(u8), draw(u16), draw(u8), draw(u8), draw(f), draw(f),
                                                 draw(f), draw(f), draw(st.integers(-2**31, 2**31 - 1)),
                                                 draw(st.integers(-2**31, 2**31 - 1)), draw(f))
    elif kind == "mode":
        m = mavlink2.MAVLink_set_mode_message(1, draw(u8), draw(u32))
    elif kind == "param_set":
        m = mavlink2.MAVLink_param_set_message(1, 1, draw(st.sampled_from([b"COM_OF_LOSS_T", b"GUID_TIMEOUT", b"\xff\xfe", b"X" * 16])),
                                               draw(f), draw(u8))
    elif kind == "param_read":
        m = mavlink2.MAVLink_param_request_read_message(1, 1, draw(st.sampled_from([b"", b"MIS_TAKEOFF_ALT", b"\x00\x80"])),
                                                        draw(st.integers(-32768, 32767)))
    elif kind == "interval":
        m = mavlink2.MAVLink_command_long_message(1, 1, 511, 0, draw(f), draw(f), 0, 0, 0, 0, draw(f))
    elif kind == "ping":
        m = mavlink2.MAVLink_ping_message(draw(st.integers(0, 2**64 - 1)), draw(u32), draw(u8), draw(u8))
    else:
        m = mavlink2.MAVLink_timesync_message(draw(st.integers(-2**63, 2**63 - 1)), draw(st.integers(-2**63, 2**63 - 1)))
    return _frame(m)


@st.composite
def hostile_to_link(draw) -> bytes:
    f = hostile_float
    kind = draw(st.sampled_from(["lpn", "att", "obs", "ack", "hb", "gpi"]))
    if kind == "lpn":
        m = mavlink2.MAVLink_local_position_ned_message(draw(u32), draw(f), draw(f), draw(f), draw(f), draw(f), draw(f))
    elif kind == "att":
        m = mavlink2.MAVLink_attitude_message(draw(u32), draw(f), draw(f), draw(f), draw(f), draw(f), draw(f))
    elif kind == "obs":
        m = mavlink2.MAVLink_obstacle_distance_message(draw(st.integers(0, 2**64 - 1)), draw(u8),
                                                       draw(st.lists(u16, min_size=72, max_size=72)), draw(u8),
                                                       draw(u16), draw(u16), draw(f), draw(f), draw(u8))
    elif kind == "ack":
        m = mavlink2.MAVLink_command_ack_message(draw(u16), draw(u8), draw(u8), draw(st.integers(-2**31, 2**31 - 1)),
                                                 draw(u8), draw(u8))
    elif kind == "gpi":
        m = mavlink2.MAVLink_global_position_int_message(draw(u32), *[draw(st.integers(-2**31, 2**31 - 1)) for _ in range(4)],
                                                         draw(st.integers(-32768, 32767)), draw(st.integers(-32768, 32767)),
                                                         draw(st.integers(-32768, 32767)), draw(u16))
    else:
        m = mavlink2.MAVLink_heartbeat_message(draw(u8), draw(u8), draw(u8), draw(u32), draw(u8), 3)
    return _frame(m, sysid=1, comp=1)


def _mangle(frame: bytes, how: str, data: st.DataObject) -> bytes:
    if how == "truncate":
        return frame[: data.draw(st.integers(1, max(1, len(frame) - 1)))]
    if how == "crc":
        b = bytearray(frame)
        b[-1] ^= 0x5A
        return bytes(b)
    if how == "oversize":
        return frame * 40
    if how == "garbage_prefix":
        return data.draw(st.binary(min_size=1, max_size=64)).replace(b"\xfd", b"").replace(b"\xfe", b"") + frame
    if how == "unknown_id":
        b = bytearray(frame)
        b[7:10] = struct.pack("<I", 0xFFFFF0)[:3]
        return bytes(b)
    return frame


def _offline_sitl(kind: str = "api") -> tuple[SitlServer, VehicleLink]:
    """A 2-vehicle SITL with no sockets: datagrams go straight into vehicle 1's ``kind``
    link's receive path (the GCS link routes frames naming vehicle 2 to it)."""
    srv = SitlServer(SitlConfig(n_vehicles=2, gcs_port=3, api_port_base=1), open_scenario())
    for v in srv.vehicles:
        srv.links.append((VehicleLink(srv, v, "api", ("127.0.0.1", 9)), VehicleLink(srv, v, "gcs", ("127.0.0.1", 10))))
    api, gcs = srv.links[0]
    return srv, (api if kind == "api" else gcs)


def _state(srv: SitlServer) -> list:
    """What undecodable bytes must never change."""
    out: list = [srv.state.tolist()]
    for v in srv.vehicles:
        out.append((v.mode, v.armed, v.phase, v.down_m, v.setpoint, v.failsafe, v.crashed, dict(v.params),
                    v.last_setpoint_s, v.locked_step_ms))
    out.append([(dict(a.every_steps), dict(g.every_steps)) for a, g in srv.links])
    return out


def _assert_sane(srv: SitlServer) -> None:
    st_ = srv.state
    assert np.all(np.isfinite(st_))
    srv.step()  # the world still steps
    assert np.all(np.isfinite(srv.state))
    for v in srv.vehicles:
        assert math.isfinite(v.down_m)
        assert all(math.isfinite(x) for x in v.params.values())
        if v.setpoint is not None:
            assert all(math.isfinite(x) for x in v.setpoint.vel_m_s)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(st.binary(max_size=600), hostile_to_vehicle(),
                 st.tuples(hostile_to_vehicle(), st.sampled_from(["truncate", "crc", "oversize", "garbage_prefix",
                                                                  "unknown_id", "none"]))),
       st.sampled_from(["api", "gcs"]), st.data())
def test_sitl_survives_hostile_datagrams(payload, kind, data):
    srv, link = _offline_sitl(kind)
    # arm and fly first so setpoints and commands reach the interesting states
    for v in srv.vehicles:
        v.arm(True, False, 0.0)
        v.takeoff(5.0, 0.0)
    for _ in range(30):
        srv.step()
    if isinstance(payload, tuple):
        payload = _mangle(payload[0], payload[1], data)
    before = sum(link.rx.as_dict().values())
    decoded = link.rx.rx_packets
    state = _state(srv)
    link.on_datagram(payload, ("127.0.0.1", 40000))
    assert sum(link.rx.as_dict().values()) > before  # every datagram is counted somewhere
    if link.rx.rx_packets == decoded:
        assert _state(srv) == state, "bytes that decode to nothing changed the SITL"
    _assert_sane(srv)
    # the receive path still works: a good PING gets a reply through the codec
    got: list[bytes] = []
    link._sendto = got.append  # capture what the vehicle answers (no socket here)
    link.on_datagram(_frame(mavlink2.MAVLink_ping_message(1, 7, 0, 0)), ("127.0.0.1", 40000))
    assert got, "no PING reply after hostile input"


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.binary(max_size=600), hostile_to_link(),
                 st.tuples(hostile_to_link(), st.sampled_from(["truncate", "crc", "oversize", "garbage_prefix",
                                                               "unknown_id", "none"]))),
       st.data())
def test_link_survives_hostile_datagrams(payload, data):
    async def go():
        link = await MavlinkLink.open("udpout:127.0.0.1:9")
        try:
            if isinstance(payload, tuple):
                raw = _mangle(payload[0], payload[1], data)
            else:
                raw = payload
            before = link.stats
            link._on_datagram(raw, ("127.0.0.1", 9))
            after = link.stats
            assert after["rx_datagrams"] == before["rx_datagrams"] + 1
            t = link.latest
            if t is not None:
                assert all(math.isfinite(x) for x in (*t.pos_ned_m, t.down_m, *t.vel_ned_m_s, t.speed_m_s))
                assert max(abs(x) for x in (*t.pos_ned_m, t.down_m)) <= 1e6  # no 1e38 "positions"
                assert max(abs(x) for x in t.vel_ned_m_s) <= 1e3
                assert 0.0 <= t.heading_rad < 2 * math.pi
            sc = link.latest_scan
            if sc is not None:
                assert 0.0 < sc.increment_deg <= 360.0 and math.isfinite(sc.angle_offset_deg)
            if link.amsl_offset_m is not None:
                assert -1000.0 <= link.amsl_offset_m <= 10000.0
            # a good sample still goes through
            good = _frame(mavlink2.MAVLink_local_position_ned_message(123, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0), 1, 1)
            link._on_datagram(good, ("127.0.0.1", 9))
            assert link.latest is not None and link.latest.pos_ned_m == (1.0, 2.0)
        finally:
            await link.close()

    asyncio.run(go())


async def test_udp_flood_is_counted_and_sitl_keeps_flying(sitl_factory):
    """Over real sockets: a flood of mixed garbage at the API and GCS sockets while a link flies."""
    import socket

    srv = await sitl_factory(1, speed=4.0)
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}")
    try:
        await link.wait_heartbeat(5)
        api, gcs = srv.links[0]
        rng = np.random.default_rng(0)
        good = _frame(mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for i in range(1200):
                kind = i % 4
                if kind == 0:
                    pkt = rng.bytes(int(rng.integers(1, 300)))
                elif kind == 1:
                    pkt = good[: int(rng.integers(1, len(good)))]
                elif kind == 2:
                    pkt = good[:-1] + bytes([good[-1] ^ 1])
                else:
                    pkt = rng.bytes(9000)
                target = api if i < 600 else gcs  # the API port, then the GCS port
                s.sendto(pkt, ("127.0.0.1", target.local_port))
                if i % 4 == 3:
                    await asyncio.sleep(0.002)  # let the SITL drain its socket
        await asyncio.sleep(0.3)
        for rx in (api.rx, gcs.rx):
            assert rx.rx_datagrams >= 300  # the kernel may drop some under load; the rest are counted
            assert rx.rx_oversized > 0 and rx.rx_bad_crc > 0 and rx.rx_truncated + rx.rx_garbage_bytes > 0
        assert not srv.vehicles[0].armed  # no garbage armed it
        await link.arm()
        await link.takeoff(3.0)
        assert srv.vehicles[0].airborne
    finally:
        await link.close()
