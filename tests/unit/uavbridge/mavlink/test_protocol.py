"""The MAVLink protocol layer (uavbridge.mavlink.protocol) on its own: type masks, mode
encodings, the datagram parser's counters, signing-key files. No sockets."""

from __future__ import annotations

import os

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from uavbridge.mavlink import protocol as P
from uavbridge.mavlink.protocol import load_key_file

M = mavlink2


def test_velocity_yaw_rate_type_mask_is_0x05c7():
    # ArduPilot "Copter commands in guided mode": 0b010111000111 = use vx, vy, vz, yaw rate
    assert P.TYPEMASK_VELOCITY_YAW_RATE == 0x05C7
    assert P.TYPEMASK_VELOCITY_YAW_RATE == (
        P.POSITION_TARGET_TYPEMASK_X_IGNORE | P.POSITION_TARGET_TYPEMASK_Y_IGNORE | P.POSITION_TARGET_TYPEMASK_Z_IGNORE
        | P.POSITION_TARGET_TYPEMASK_AX_IGNORE | P.POSITION_TARGET_TYPEMASK_AY_IGNORE
        | P.POSITION_TARGET_TYPEMASK_AZ_IGNORE | P.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
    assert P.TYPEMASK_VELOCITY == 0x0DC7 and P.TYPEMASK_VELOCITY_YAW == 0x09C7
    # the names agree with pymavlink's generated enum
    assert P.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE == M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    assert P.POSITION_TARGET_TYPEMASK_YAW_IGNORE == M.POSITION_TARGET_TYPEMASK_YAW_IGNORE


def test_mode_encodings():
    assert P.PX4_MODES["offboard"] == 6 << 16
    assert P.PX4_MODES["hold"] == (4 << 16) | (3 << 24)
    assert P.ARDUPILOT_MODES["guided"] == 4 and P.ARDUPILOT_MODES["loiter"] == 5
    assert P.ARDUPILOT_MODES["brake"] == 17 and P.ARDUPILOT_MODES["land"] == 9
    assert P.mode_name("px4", (6 << 16) | (9 << 24)) == "offboard"  # sub mode ignored outside AUTO
    assert P.mode_name("ardupilot", 99).startswith("unknown")


def test_parse_datagram_counts_each_kind_of_bad_input():
    mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    good = bytes(M.MAVLink_ping_message(1, 2, 0, 0).pack(mav))
    rx_mav = P.new_codec(lambda b: None, 1, 1)
    c = P.RxCounters()
    assert len(P.parse_datagram(rx_mav, good + good, c)) == 2 and c.rx_packets == 2
    P.parse_datagram(rx_mav, good[:-3], c)
    assert c.rx_truncated == 1
    bad = bytearray(good)
    bad[-2] ^= 0xFF
    P.parse_datagram(rx_mav, bytes(bad), c)
    assert c.rx_bad_crc == 1
    P.parse_datagram(rx_mav, b"\x01\x02\x03" + good, c)
    assert c.rx_garbage_bytes == 3 and c.rx_packets == 3
    P.parse_datagram(rx_mav, b"\x00" * (P.MAX_DATAGRAM_BYTES + 1), c)
    assert c.rx_oversized == 1
    unk = bytearray(good)
    unk[7:10] = (0xF0, 0xFF, 0xFF)
    P.parse_datagram(rx_mav, bytes(unk), c)
    assert c.rx_unknown_msgid == 1
    # state never leaks across datagrams: a good frame after a truncated one decodes
    assert len(P.parse_datagram(rx_mav, good, c)) == 1


def test_key_file_formats(tmp_path):
    raw = os.urandom(32)
    (tmp_path / "raw").write_bytes(raw)
    (tmp_path / "hex").write_text(raw.hex() + "\n")
    (tmp_path / "pass").write_text("correct horse battery staple\n")
    assert load_key_file(str(tmp_path / "raw")) == raw
    assert load_key_file(str(tmp_path / "hex")) == raw
    k = load_key_file(str(tmp_path / "pass"))
    assert len(k) == 32 and k != raw
    (tmp_path / "empty").write_text("")
    with pytest.raises(ValueError):
        load_key_file(str(tmp_path / "empty"))


def test_parse_stream_keeps_a_frame_across_segments():
    """TCP: a frame split at any byte is decoded once complete (a datagram parser drops it)."""
    from uavbridge.mavlink import protocol as P

    tx = P.new_codec(lambda b: None, 7, 1)
    frames = b"".join(m.pack(tx) for m in (
        mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3),
        mavlink2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
    for cut in range(1, len(frames)):
        rx, counters = P.new_codec(lambda b: None, 1, 1), P.RxCounters()
        got = P.parse_stream(rx, frames[:cut], counters) + P.parse_stream(rx, frames[cut:], counters)
        assert [m.get_type() for m in got] == ["HEARTBEAT", "COMMAND_LONG"], cut
        assert counters.rx_packets == 2 and counters.rx_bad_crc == 0
    rx, counters = P.new_codec(lambda b: None, 1, 1), P.RxCounters()
    got = [m for b in frames for m in P.parse_stream(rx, bytes([b]), counters)]  # a byte per segment
    assert [m.get_srcSystem() for m in got] == [7, 7]


def test_split_clean_frames_gives_the_decoded_frames_bytes_or_none():
    """The tlog tap's fast path: a datagram of clean frames (zero-truncated MAVLink 2
    payloads included) splits into exactly the bytes each decoded message carries;
    every kind of unclean datagram is refused (None), so the decoding path counts it."""
    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    msgs = [M.MAVLink_local_position_ned_message(1200, 1.0, -2.5, -3.0, 0.0, 0.0, 0.0),  # zeros: truncated
            M.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3),
            M.MAVLink_obstacle_distance_message(5, 0, [1000] * 72, 5, 20, 3000, 5.0, 0.0, 12)]
    frames = [bytes(m.pack(mav)) for m in msgs]
    data = b"".join(frames)
    rx = P.new_codec(lambda b: None, 1, 1)
    decoded = [bytes(m.get_msgbuf()) for m in P.parse_datagram(rx, data, P.RxCounters())]
    assert P.split_clean_frames(data) == decoded == frames
    # parse_datagram's fast path decodes exactly what pymavlink's byte parser does
    ref = P.new_codec(lambda b: None, 1, 1).parse_buffer(data)
    fast = P.parse_datagram(P.new_codec(lambda b: None, 1, 1), data, P.RxCounters())
    assert [(m.get_type(), m.to_dict(), m.get_srcSystem(), m.get_seq()) for m in fast] == \
        [(m.get_type(), m.to_dict(), m.get_srcSystem(), m.get_seq()) for m in ref]
    bad_crc = bytearray(data)
    bad_crc[len(frames[0]) - 1] ^= 0x01
    unknown = bytearray(frames[1])
    unknown[7:10] = (0xF0, 0xFF, 0xFF)
    signed = bytearray(frames[1])
    signed[2] = 0x01
    for dirty in (bytes(bad_crc), data[:-1], b"\x00" + data, bytes(unknown), bytes(signed),
                  data + b"\xfd", b"\x00" * (P.MAX_DATAGRAM_BYTES + 1)):
        assert P.split_clean_frames(dirty) is None
    assert P.split_clean_frames(b"") == []


def _fields(m) -> list[str]:
    """A message's fields, compared as text (NaN equals NaN, -0.0 differs from 0.0)."""
    return [repr(getattr(m, f)) for f in m.get_fieldnames()]


def _random_frames(rng, per_class: int = 3):
    """Per message class of the dialect, frames of random payloads (random length: cut
    trailing zeros), packed by pymavlink, as they arrive."""
    out = []
    for msgid, cls in sorted(mavlink2.mavlink_map.items()):
        for _ in range(per_class):
            size = cls.unpacker.size
            payload = bytearray(rng.bytes(size))
            if rng.random() < 0.5:  # a zero tail: cut on the wire, padded again by the decoder
                cut = int(rng.integers(0, size))
                payload[cut:] = bytes(size - cut)
            body = bytes(payload).rstrip(b"\x00") or b"\x00"
            hdr = bytes((253, len(body), 0, 0, int(rng.integers(256)), int(rng.integers(1, 256)), int(rng.integers(256)),
                         msgid & 0xFF, (msgid >> 8) & 0xFF, msgid >> 16))
            crc = mavlink2.x25crc(hdr[1:] + body)
            crc.accumulate(bytes((cls.crc_extra,)))
            out.append(hdr + body + bytes((crc.crc & 0xFF, crc.crc >> 8)))
    return out


def test_decode_frame_is_pymavlinks_decode_for_every_message():
    rng = np.random.default_rng(7)
    mav = P.new_codec(lambda _b: None, 0, 0)
    frames = _random_frames(rng)
    assert len(frames) >= 3 * 200
    assert P.split_clean_frames(b"".join(frames[:50])) == frames[:50]
    for f in frames:
        want = mav.decode(bytearray(f))
        got = P.decode_frame(f)
        assert type(got) is type(want)
        assert _fields(got) == _fields(want), want.get_type()
        assert got.get_msgbuf() == want.get_msgbuf() and got.get_payload() == want.get_payload()
        assert got.get_crc() == want.get_crc() and got.get_signed() is want.get_signed() is False
        assert vars(got.get_header()) == vars(want.get_header())


def test_send_frame_sends_pymavlinks_bytes_for_every_message():
    rng = np.random.default_rng(8)
    mine, theirs = [], []
    a = P.new_codec(mine.append, 7, 191)
    b = P.new_codec(theirs.append, 7, 191)
    for _ in range(3):  # the sequence numbers wrap
        for f in _random_frames(rng, per_class=1):
            m = P.decode_frame(f)
            # as a sender gives them: a char field as bytes (the message keeps them as _<name>_raw)
            values = [getattr(m, f"_{name}_raw", getattr(m, name)) for name in m.get_fieldnames()]
            P.send_frame(a, type(m), *values)
            b.send(type(m)(*values))
            assert mine[-1] == theirs[-1], m.get_type()
    assert (a.seq, a.total_packets_sent, a.total_bytes_sent) == (b.seq, b.total_packets_sent, b.total_bytes_sent)
    assert a.total_packets_sent > 256
    # the generated wrapper takes the same arguments
    P.send_frame(a, mavlink2.MAVLink_local_position_ned_message, 5, 1.5, -2.25, -10.0, 0.5, 0.0, -0.0)
    b.local_position_ned_send(5, 1.5, -2.25, -10.0, 0.5, 0.0, -0.0)
    assert mine[-1] == theirs[-1]


def test_send_frame_signs_as_pymavlink_does():
    mine, theirs = [], []
    a = P.new_codec(mine.append, 3, 1)
    b = P.new_codec(theirs.append, 3, 1)
    for mav in (a, b):
        P.setup_signing(mav, bytes(range(32)), timestamp_10us=1000)
    P.send_frame(a, mavlink2.MAVLink_attitude_message, 10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.5)
    b.attitude_send(10, 0.1, 0.2, 0.3, 0.0, 0.0, 0.5)
    assert mine == theirs and len(mine[0]) == 12 + 28 + 13


def test_split_clean_frames_of_the_same_datagram_twice_is_one_split():
    mav = P.new_codec(lambda _b: None, 1, 1)
    data = b"".join(bytes(mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav)) for _ in range(3))
    first = P.split_clean_frames(data)
    assert P.split_clean_frames(data) is first  # the link's tlog tap, then its parser
    again = P.split_clean_frames(bytes(bytearray(data)))  # equal bytes, another datagram: split again
    assert again == first and again is not first
    assert P.split_clean_frames(data[:-1]) is None and P.split_clean_frames(data) == first
