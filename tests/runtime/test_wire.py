"""Wire format: round trip, and every malformed sample rejected with its reason."""

import math
import struct

import pytest
from hypothesis import given, strategies as st

from uavbridge.runtime import wire
from uavbridge.runtime.wire import Flags, SequenceGate, StateSample, WireError, decode, encode

finite = st.floats(allow_nan=False, allow_infinity=False, width=32)


def sample(**kw) -> StateSample:
    base = dict(sender_id=3, seq=7, stamp_ms=1200, sent_us=1_700_000_000_000_000, pos_ned_m=(101.25, -3.5),
                vel_ned_m_s=(4.0, -2.0), heading_rad=1.25, speed_m_s=4.5, clearance_m=12.5,
                flags=Flags.ARMED | Flags.OFFBOARD)
    base.update(kw)
    return StateSample(**base)


@given(sender=st.integers(1, 65535), seq=st.integers(0, 2**32 - 1), stamp=st.integers(0, 2**63),
       pn=st.floats(-1e6, 1e6), pe=st.floats(-1e6, 1e6), vn=finite, ve=finite, hdg=finite, spd=finite,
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
