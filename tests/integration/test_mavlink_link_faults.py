"""The link's fault-facing API over loopback: ``tap``, ``silence``/``silenced``,
``last_rx_mono``, ``status_texts``, and MAVLink 2 signing refusals counted by cause."""

from __future__ import annotations

import asyncio
import math
import os
import struct
import time

import pytest
from pymavlink.dialects.v20 import common as M
from uavbridge.mavlink.ports import free_udp_port

from uavbridge.mavlink import protocol as P
from uavbridge.mavlink.link import MavlinkLink
from zenoh_helpers import until


def _decode(chunks: list[bytes]) -> list[str]:
    """Message types in raw datagrams (a fresh unsigned-tolerant codec)."""
    mav = P.new_codec(lambda b: None, 250, 1)
    rx = P.RxCounters()
    out: list[str] = []
    for c in chunks:
        out += [m.get_type() for m in P.parse_datagram(mav, c, rx)]
    return out


async def test_tap_sees_both_directions_and_never_breaks_the_link(sitl_factory):
    srv = await sitl_factory(1, speed=4.0)
    seen: list[tuple[bytes, bool]] = []
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}", tap=lambda raw, out: seen.append((raw, out)))
    try:
        assert link.last_rx_mono is None
        await link.wait_heartbeat(5)
        t0 = time.monotonic()
        await link.arm()
        assert link.last_rx_mono is not None and link.last_rx_mono >= t0 - 0.01
        inbound = _decode([raw for raw, out in seen if not out])
        outbound = _decode([raw for raw, out in seen if out])
        assert "HEARTBEAT" in inbound and "LOCAL_POSITION_NED" in inbound and "COMMAND_ACK" in inbound
        assert "COMMAND_LONG" in outbound
        assert sum(1 for _, out in seen if out) == link.stats["tx_packets"]
        # a tap that raises is counted; the link keeps working
        link.tap = lambda raw, out: 1 / 0
        await link.next_telemetry(timeout_s=30.0)
        assert link.stats["tap_errors"] > 0
        await link.disarm()
    finally:
        await link.close()


async def test_silence_drops_both_directions_then_the_link_resumes(sitl_factory):
    srv = await sitl_factory(1, speed=4.0)
    tapped: list[bool] = []
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}", tap=lambda raw, out: tapped.append(out),
                                  link_timeout_s=1.3)  # > the 1 Hz HEARTBEAT period
    try:
        await link.wait_heartbeat(5)
        await link.arm()
        with pytest.raises(ValueError):
            link.silence(math.nan)
        with pytest.raises(ValueError):
            link.silence(-1.0)
        commands_before = srv.vehicles[0].counters["commands"]
        # an outage far longer than the test waits in it (a loaded machine may stall the loop
        # for seconds: the checks below must still run inside the outage); it ends on its
        # own clock below, by a later call that replaces its end time
        link.silence(600.0)
        assert link.silenced
        n_tap = len(tapped)
        seq = link._tel_seq
        rx_mono = link.last_rx_mono
        link.set_velocity_setpoint((0.0, 0.0), 0.0)  # the streamer tries to send meanwhile
        # the outage is long enough to be noticed (link_timeout_s without a datagram)
        await until(lambda: link.stats["link_lost"] >= 1, timeout_s=60.0, what="link_lost")
        assert link.silenced
        assert link._tel_seq == seq and link.last_rx_mono == rx_mono  # nothing got in
        assert len(tapped) == n_tap  # a silenced datagram never crossed: not tapped
        assert srv.vehicles[0].counters["commands"] == commands_before
        s = link.stats
        assert s["silenced_rx"] > 0 and s["silenced_tx"] > 0
        assert s["link_lost"] == 1
        link.silence(0.25)  # the outage now ends on its own, 0.25 s from here
        assert link.silenced
        await until(lambda: not link.silenced, timeout_s=60.0, what="the end of the outage")
        tel = await link.next_telemetry(timeout_s=30.0)
        assert tel.armed and link.last_rx_mono > rx_mono
        await link.wait_heartbeat(30.0)
        assert link.stats["reconnects"] >= 1
        await link.disarm()  # commands flow again
        # silence(0) lifts an outage at once
        link.silence(10.0)
        link.silence(0.0)
        assert not link.silenced
    finally:
        await link.close()


async def test_status_texts_from_the_target_are_kept_clean_and_bounded(sitl_factory):
    srv = await sitl_factory(1, speed=4.0)
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}")
    try:
        await link.wait_heartbeat(5)
        await link.arm()
        await link._wait_for(lambda: any(t == "Armed" for _, _, t in link.status_texts), 30.0, "Armed text")
        mono, sev, text = next(x for x in link.status_texts if x[2] == "Armed")
        assert sev == M.MAV_SEVERITY_INFO and mono <= time.monotonic()
        # binary garbage or a bad severity from the target is a counted drop
        mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
        bad = link.stats["rx_bad_values"]
        n = len(link.status_texts)
        for sev, raw in ((M.MAV_SEVERITY_ALERT, b"\xff\x01bad\x7f"), (M.MAV_SEVERITY_ALERT, b"tab\tbell\x07"),
                         (200, b"x")):
            link._on_datagram(bytes(M.MAVLink_statustext_message(sev, raw).pack(mav)), ("127.0.0.1", 1))
        assert link.stats["rx_bad_values"] == bad + 3 and len(link.status_texts) == n
        link._on_datagram(bytes(M.MAVLink_statustext_message(1, "Höhe 5 m".encode()).pack(mav)), ("127.0.0.1", 1))
        assert len(link.status_texts) == n  # pymavlink decodes text as ASCII: U+FFFD, dropped
        link._on_datagram(bytes(M.MAVLink_statustext_message(1, b"Battery 5 % low").pack(mav)), ("127.0.0.1", 1))
        assert link.status_texts[-1][1:] == (1, "Battery 5 % low")
        # another system's text is not the target's
        other = M.MAVLink(None, srcSystem=7, srcComponent=1)
        link._on_datagram(bytes(M.MAVLink_statustext_message(2, b"spoof").pack(other)), ("127.0.0.1", 1))
        assert all(t != "spoof" for _, _, t in link.status_texts)
        for i in range(100):
            link._on_datagram(bytes(M.MAVLink_statustext_message(6, f"t{i}".encode()).pack(mav)), ("127.0.0.1", 1))
        assert len(link.status_texts) == 64 and link.status_texts[-1][2] == "t99"
        await link.disarm()
    finally:
        await link.close()


# ----------------------------------------------------------------------------- signing codec
def _signed(key: bytes, msg, *, sysid: int = 1, comp: int = 1, link_id: int = 0, stamp: int | None = None) -> bytes:
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=comp)
    P.setup_signing(mav, key, link_id=link_id, timestamp_10us=stamp)
    return bytes(msg.pack(mav))


def _lpn(x: float = 1.0):
    return M.MAVLink_local_position_ned_message(100, x, 2.0, -3.0, 0.0, 0.0, 0.0)


def test_codec_counts_signing_refusals_by_cause():
    key = os.urandom(32)
    rx_mav = P.new_codec(lambda b: None, 245, 191)
    P.setup_signing(rx_mav, key, allow_unsigned=lambda mid: mid == M.MAVLINK_MSG_ID_HEARTBEAT)
    rx = P.RxCounters()
    good = _signed(key, _lpn())
    assert [m.get_type() for m in P.parse_datagram(rx_mav, good, rx)] == ["LOCAL_POSITION_NED"]
    assert P.parse_datagram(rx_mav, good, rx) == []  # the same frame again: a replay
    assert rx.rx_replay_rejected == 1
    unsigned = bytes(_lpn().pack(M.MAVLink(None, srcSystem=1, srcComponent=1)))
    assert P.parse_datagram(rx_mav, unsigned, rx) == []
    assert rx.rx_unsigned_rejected == 1
    wrong = _signed(os.urandom(32), _lpn())
    assert P.parse_datagram(rx_mav, wrong, rx) == []
    assert rx.rx_bad_signature_rejected == 1
    # a corrupted signature byte is a bad signature too
    corrupt = bytearray(_signed(key, _lpn()))
    corrupt[-1] ^= 0xFF
    assert P.parse_datagram(rx_mav, bytes(corrupt), rx) == []
    assert rx.rx_bad_signature_rejected == 2
    # a new stream (other link id) starting more than a minute in the past: a replayed capture
    old = _signed(key, _lpn(), link_id=9, stamp=rx_mav.signing.timestamp - 7_000_000)
    assert P.parse_datagram(rx_mav, old, rx) == []
    assert rx.rx_replay_rejected == 2
    # unsigned HEARTBEAT is allowed where the callback says so, and is not a refusal
    hb = bytes(M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(M.MAVLink(None, 255, 190)))
    assert [m.get_type() for m in P.parse_datagram(rx_mav, hb, rx)] == ["HEARTBEAT"]
    assert (rx.rx_unsigned_rejected, rx.rx_bad_signature_rejected, rx.rx_replay_rejected) == (1, 2, 2)


def test_a_forged_future_timestamp_does_not_lock_out_the_genuine_stream():
    """pymavlink's own check records the timestamp before verifying the signature; ours
    verifies first, so a forged frame cannot make the real sender look like a replay."""
    key = os.urandom(32)
    rx_mav = P.new_codec(lambda b: None, 245, 191)
    P.setup_signing(rx_mav, key)
    rx = P.RxCounters()
    now = rx_mav.signing.timestamp
    forged = bytearray(_signed(os.urandom(32), _lpn(), stamp=now + 10**12))
    assert P.parse_datagram(rx_mav, bytes(forged), rx) == [] and rx.rx_bad_signature_rejected == 1
    genuine = _signed(key, _lpn(5.0), stamp=now + 100)
    got = P.parse_datagram(rx_mav, genuine, rx)
    assert [m.x for m in got] == [5.0] and rx.rx_replay_rejected == 0
    assert len(rx_mav.signing.stream_timestamps) == 1  # forged frames add no streams


async def test_signed_link_rejects_unsigned_forged_and_replayed_telemetry():
    key = os.urandom(32)
    port = free_udp_port()
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{port}", signing_key=key, target_system=1)
    try:
        addr = ("127.0.0.1", 40000)
        vehicle = M.MAVLink(None, srcSystem=1, srcComponent=1)
        P.setup_signing(vehicle, key)
        hb = bytes(M.MAVLink_heartbeat_message(2, 12, 0, P.PX4_MODES["hold"], 3, 3).pack(vehicle))
        first = bytes(_lpn(1.0).pack(vehicle))
        link._on_datagram(hb, addr)
        link._on_datagram(first, addr)
        assert link.latest is not None and link.latest.pos_ned_m == (1.0, 2.0)
        before = link.latest
        link._on_datagram(bytes(_lpn(66.0).pack(M.MAVLink(None, srcSystem=1, srcComponent=1))), addr)
        link._on_datagram(_signed(os.urandom(32), _lpn(77.0)), addr)
        link._on_datagram(first, addr)  # replayed capture
        assert link.latest is before
        s = link.stats
        assert (s["rx_unsigned_rejected"], s["rx_bad_signature_rejected"], s["rx_replay_rejected"]) == (1, 1, 1)
    finally:
        await link.close()


def test_signed_frame_layout_is_what_the_checker_reads():
    """The 13-byte signature block: link id, 48-bit timestamp, 6-byte HMAC (spec)."""
    key = bytes(range(32))
    raw = _signed(key, _lpn(), link_id=3, stamp=123456789)
    assert raw[2] & M.MAVLINK_IFLAG_SIGNED
    assert raw[-13] == 3
    lo, hi = struct.unpack("<IH", raw[-12:-6])
    assert lo + (hi << 32) == 123456789
