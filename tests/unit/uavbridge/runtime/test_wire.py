"""Wire format: round trip, and every malformed sample rejected with its reason."""

import math
import struct

import pytest
from hypothesis import given, strategies as st

from uavbridge.runtime import wire
from uavbridge.runtime.wire import Flags, SequenceGate, StateSample, WireError, decode, encode

finite = st.floats(allow_nan=False, allow_infinity=False, width=32)
speed = st.floats(-wire.MAX_SPEED_M_S, wire.MAX_SPEED_M_S, width=32)
heading = st.floats(-12.5, 12.5, width=32)  # inside ±MAX_HEADING_RAD, float32-exact bounds


def sample(**kw) -> StateSample:
    base = dict(sender_id=3, seq=7, stamp_ms=1200, sent_us=1_700_000_000_000_000, pos_ned_m=(101.25, -3.5),
                vel_ned_m_s=(4.0, -2.0), heading_rad=1.25, speed_m_s=4.5, clearance_m=12.5,
                flags=Flags.ARMED | Flags.OFFBOARD)
    base.update(kw)
    return StateSample(**base)


@given(sender=st.integers(1, 65535), seq=st.integers(0, 2**32 - 1), stamp=st.integers(0, 2**63),
       pn=st.floats(-1e6, 1e6), pe=st.floats(-1e6, 1e6), vn=speed, ve=speed, hdg=heading, spd=speed,
       flags=st.integers(0, 63))
def test_round_trip(sender, seq, stamp, pn, pe, vn, ve, hdg, spd, flags):
    s = sample(sender_id=sender, seq=seq, stamp_ms=stamp, pos_ned_m=(pn, pe), vel_ned_m_s=(vn, ve),
               heading_rad=hdg, speed_m_s=spd, flags=Flags(flags))
    buf = encode(s)
    assert len(buf) == wire.STATE_SIZE
    d = decode(buf)
    assert (d.sender_id, d.seq, d.stamp_ms, d.pos_ned_m, d.flags) == (sender, seq, stamp, (pn, pe), Flags(flags))
    assert d.vel_ned_m_s == (vn, ve)  # float32 values survive exactly


def test_infinite_clearance_round_trips():
    assert math.isinf(decode(encode(sample(clearance_m=math.inf))).clearance_m)


@pytest.mark.parametrize("buf, reason", [
    (b"", "malformed"),
    (b"XX" + bytes(62), "malformed"),
    (encode(sample())[:-1], "malformed"),
    (encode(sample()) + b"\0", "malformed"),
    (b"UB\x02" + encode(sample())[3:], "unknown_version"),
    (b"UB\x00", "unknown_version"),
    (encode(sample()) + bytes(wire.MAX_PAYLOAD_BYTES), "oversized"),
    (b"UB\x01" + bytes(4 << 20), "oversized"),
    (b"UB\x02" + bytes(wire.MAX_PAYLOAD_BYTES - 3), "unknown_version"),  # a later, longer version
])
def test_malformed_rejected(buf, reason):
    with pytest.raises(WireError) as ei:
        decode(buf)
    assert ei.value.reason == reason


def test_non_finite_and_zero_sender_rejected():
    good = bytearray(encode(sample()))
    off = struct.calcsize("<2sBBHHIQQ")
    bad = bytes(good[:off]) + struct.pack("<d", math.nan) + bytes(good[off + 8:])
    with pytest.raises(WireError, match="malformed"):
        decode(bad)
    with pytest.raises(WireError, match="malformed"):
        decode(encode(sample(sender_id=0)))


def test_sequence_gate_drops_out_of_order_and_stale():
    g = SequenceGate(stale_ms=500)
    g.accept(sample(seq=5, stamp_ms=1000))
    for s in (sample(seq=5, stamp_ms=1100), sample(seq=4, stamp_ms=1100), sample(seq=6, stamp_ms=900)):
        with pytest.raises(WireError) as ei:
            g.accept(s)
        assert ei.value.reason == "out_of_order"
    with pytest.raises(WireError) as ei:
        g.accept(sample(seq=9, stamp_ms=1200), now_ms=1800)
    assert ei.value.reason == "stale"
    g.accept(sample(seq=9, stamp_ms=1200), now_ms=1600)
    g.forget(3)  # the sender left; it may come back with a fresh sequence
    g.accept(sample(seq=1, stamp_ms=1300))


@pytest.mark.parametrize("kw", [dict(pos_ned_m=(1e6 + 1, 0.0)), dict(pos_ned_m=(0.0, -2e7)),
                                dict(vel_ned_m_s=(1500.0, 0.0)), dict(speed_m_s=1001.0), dict(speed_m_s=-3e4),
                                dict(heading_rad=100.0), dict(clearance_m=-math.inf)])
def test_implausible_values_rejected(kw):
    with pytest.raises(WireError) as ei:
        decode(encode(sample(**kw)))
    assert ei.value.reason == "implausible"
    decode(encode(sample(pos_ned_m=(1e6, -1e6), speed_m_s=1000.0)))  # the limits themselves pass


def test_sequence_gate_future_stamp_is_implausible_and_leaves_the_gate_alone():
    g = SequenceGate(stale_ms=500, future_ms=2000)
    g.accept(sample(seq=5, stamp_ms=1000), now_ms=1000)
    with pytest.raises(WireError) as ei:
        g.accept(sample(seq=6, stamp_ms=1000 + 2001), now_ms=1000)
    assert ei.value.reason == "implausible"
    g.accept(sample(seq=6, stamp_ms=1100), now_ms=1100)  # the real next sample still passes
    g.accept(sample(seq=7, stamp_ms=3100), now_ms=1100)  # 2000 ms ahead: clocks may differ that much


def test_replay_gate():
    g = wire.ReplayGate(max_step=10)
    g.accept(sample(seq=5))
    for seq, reason in ((5, "out_of_order"), (1, "out_of_order"), (16, "implausible"), (2**32 - 1, "implausible")):
        with pytest.raises(WireError) as ei:
            g.accept(sample(seq=seq))
        assert ei.value.reason == reason
    g.accept(sample(seq=15))  # the garbage seq did not move the gate
    g.accept(sample(seq=3, sender_id=4))  # per sender
    g.forget(3)
    g.accept(sample(seq=1))


def test_every_reason_is_listed():
    import inspect

    from uavbridge.runtime import bus
    src = inspect.getsource(wire) + inspect.getsource(bus)
    import re
    used = set(re.findall(r'WireError\("([a-z_]+)"', src)) | set(re.findall(r'drops\["([a-z_]+)"\]', src))
    assert used and used <= set(wire.DROP_REASONS)
