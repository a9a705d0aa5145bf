"""Hostile Zenoh input (issue 7, deliverable 2): whatever another session puts under the
swarm's keys, the receiver counts a drop, never hands it to a listener, never raises, and
its state of the targeted vehicle is unchanged; the vehicle's next real sample still passes.

The attacker is a second Zenoh session on loopback TCP (the real network path: a 4 MiB
payload arrives in fragments), not the receiver's own session."""

from __future__ import annotations

import math
import struct
import time

import pytest
import zenoh
from hypothesis import given, settings, strategies as st

from uavbridge.runtime import wire
from uavbridge.runtime.bus import Bus, BusConfig
from uavbridge.runtime.wire import DROP_REASONS, StateSample, WireError, encode

from zenoh_helpers import publish_until, quiet, raw_session, receiver, state, swarm_name, until, vehicle_key
from uavbridge.mavlink.ports import free_tcp_port

VICTIM = 3  # the vehicle whose state the attacker tries to corrupt
FIRST = state(VICTIM, 10, 1000)
NOW_US = time.time_ns() // 1000
_POS_OFF = struct.calcsize("<2sBBHHIQQ")


def _with_pos(buf: bytes, value: float) -> bytes:
    return buf[:_POS_OFF] + struct.pack("<d", value) + buf[_POS_OFF + 8:]


# (case id, key under the swarm (None: the victim's state key), payload, counter, reason,
#  receiver clock (now_ms) while it arrives or None)
CASES = [
    ("garbage", None, b"not a uavbridge sample", "bus", "malformed", None),
    ("empty", None, b"", "bus", "malformed", None),
    ("truncated", None, encode(state(VICTIM, 11, 1100))[:-1], "bus", "malformed", None),
    ("padded", None, encode(state(VICTIM, 11, 1100)) + b"\0", "bus", "malformed", None),
    ("nan-position", None, _with_pos(encode(state(VICTIM, 11, 1100)), math.nan), "bus", "malformed", None),
    ("inf-position", None, _with_pos(encode(state(VICTIM, 11, 1100)), -math.inf), "bus", "malformed", None),
    ("zero-sender", None, encode(state(VICTIM, 11, 1100))[:4] + b"\0\0" + encode(state(VICTIM, 11, 1100))[6:],
     "bus", "malformed", None),
    ("oversized-4MiB", None, encode(state(VICTIM, 11, 1100)) + bytes(4 << 20), "bus", "oversized", None),
    ("oversized-1KiB+1", None, b"UB\x01" + bytes(wire.MAX_PAYLOAD_BYTES - 2), "bus", "oversized", None),
    ("wrong-version", None, b"UB\x02" + encode(state(VICTIM, 11, 1100))[3:], "bus", "unknown_version", None),
    ("version-0", None, b"UB\x00" + encode(state(VICTIM, 11, 1100))[3:], "bus", "unknown_version", None),
    ("replay", None, encode(FIRST), "bus", "out_of_order", None),
    ("old-seq", None, encode(state(VICTIM, 9, 1100)), "bus", "out_of_order", None),
    ("seq-jump", None, encode(state(VICTIM, 2**32 - 1, 1100)), "bus", "implausible", None),
    ("far-position", None, encode(state(VICTIM, 11, 1100, pos_ned_m=(2e6, 0.0))), "bus", "implausible", None),
    ("supersonic", None, encode(state(VICTIM, 11, 1100, speed_m_s=5000.0)), "bus", "implausible", None),
    ("fast-velocity", None, encode(state(VICTIM, 11, 1100, vel_ned_m_s=(0.0, -1e4))), "bus", "implausible", None),
    ("crazy-heading", None, encode(state(VICTIM, 11, 1100, heading_rad=1e9)), "bus", "implausible", None),
    ("sent-tomorrow", None, encode(state(VICTIM, 11, 1100, sent_us=NOW_US + 86_400_000_000)), "bus",
     "implausible", None),
    ("stamp-future", None, encode(state(VICTIM, 11, 1000 + 3_600_000)), "agent", "implausible", 1000),
    ("stamp-stale", None, encode(state(VICTIM, 11, 1100)), "agent", "stale", 5000),
    ("stamp-backwards", None, encode(state(VICTIM, 11, 900)), "agent", "out_of_order", None),
    ("other-vehicles-key", 4, encode(state(VICTIM, 11, 1100)), "bus", "spoofed", None),
    ("victims-key-other-sender", None, encode(state(2, 11, 1100)), "bus", "spoofed", None),
    ("non-integer-id", "x", encode(state(VICTIM, 11, 1100)), "bus", "bad_key", None),
    ("zero-padded-id", "03", encode(state(VICTIM, 11, 1100)), "bus", "bad_key", None),
    ("float-id", "3.0", encode(state(VICTIM, 11, 1100)), "bus", "bad_key", None),
    ("huge-id", "70000", encode(state(VICTIM, 11, 1100)), "bus", "bad_key", None),
    ("outside-schema-leaf", "uav/3/cmd", encode(state(VICTIM, 11, 1100)), "bus", "bad_key", None),
    ("outside-schema-deeper", "uav/3/state/x", encode(state(VICTIM, 11, 1100)), "bus", "bad_key", None),
    ("outside-schema-top", "alive/3", encode(state(VICTIM, 11, 1100)), "bus", "bad_key", None),
]


def _key(swarm: str, where) -> str:
    if where is None:
        return vehicle_key(swarm, VICTIM)
    if isinstance(where, int) or "/" not in where:
        return vehicle_key(swarm, where)
    return f"uavbridge/{swarm}/{where}"


@pytest.mark.parametrize("name, where, payload, counter, reason, now_ms", CASES, ids=[c[0] for c in CASES])
async def test_hostile_sample_is_a_counted_drop_and_changes_nothing(request, name, where, payload, counter,
                                                                    reason, now_ms):
    assert reason in DROP_REASONS
    swarm = swarm_name(request.node.nodeid)
    port = free_tcp_port()
    async with receiver(swarm, port=port) as r:
        net = raw_session(port)
        try:
            net.put(vehicle_key(swarm, VICTIM), encode(FIRST))  # the victim's real sample
            await until(lambda: VICTIM in r.agent.latest_heard, what="the victim's first sample")
            before = r.agent.latest_heard[VICTIM]
            est = r.agent.estimators[VICTIM]
            est_before = repr(vars(est))
            n_heard, n_drops = len(r.heard), r.drops_total()
            if now_ms is not None:  # the receiver is flying: its vehicle clock checks stamps
                r.agent.flying, r.agent.now_ms = True, now_ms

            # BLOCK: the attacker's publisher waits for room in its own transmit queue rather
            # than dropping the sample there (the default for a put): a 4 MiB payload is
            # hundreds of fragments, and on a loaded box the queue can fill (the likely cause of
            # one CI failure, one CPU hog beside three workers: 'not reached in 10 s'; not
            # reproduced). What is tested is what
            # the receiver does with a sample that reaches it; the bound is only a liveness cap.
            net.put(_key(swarm, where), payload, congestion_control=zenoh.CongestionControl.BLOCK)
            await until(lambda: r.drops_total() > n_drops, timeout_s=60.0, what=f"{name} dropped")
            await quiet(0.1)
            counts = r.bus.drops if counter == "bus" else r.agent.drops
            assert counts[reason] == 1, (dict(r.bus.drops), dict(r.agent.drops))
            assert r.drops_total() == n_drops + 1
            if counter == "bus":
                assert len(r.heard) == n_heard  # no listener saw it
            assert r.agent.latest_heard[VICTIM] is before
            assert repr(vars(r.agent.estimators[VICTIM])) == est_before
            assert set(r.agent.latest_heard) == {VICTIM} and set(r.agent.estimators) == {VICTIM}
            assert not r.loop_errors and r.bus.listener_errors == 0

            # the victim's next real sample still gets through
            r.agent.now_ms = 1200
            nxt = state(VICTIM, 12, 1200)
            net.put(vehicle_key(swarm, VICTIM), encode(nxt))
            await until(lambda: r.agent.latest_heard[VICTIM].seq == 12, what="the next real sample")
        finally:
            net.close()


async def publish_until_heard(net, swarm: str, r, first_seq: int) -> int:
    """After a burst: the victim's samples from ``first_seq`` on, at 10 Hz, until the
    receiver hears one (:func:`publish_until`); the last seq sent."""
    key = vehicle_key(swarm, VICTIM)
    n = await publish_until(lambda k: net.put(key, encode(state(VICTIM, first_seq + k - 1, 100 * (first_seq + k - 1)))),
                            lambda: r.agent.latest_heard[VICTIM].seq >= first_seq, period_s=0.1,
                            what="a real sample after the burst")
    await quiet(0.3)  # whatever else was in flight
    return first_seq + n - 1


async def test_presence_on_a_bad_alive_key_is_counted_and_ignored(request):
    swarm = swarm_name(request.node.nodeid)
    port = free_tcp_port()
    async with receiver(swarm, port=port) as r:
        net = raw_session(port)
        try:
            tokens = [net.liveliness().declare_token(f"uavbridge/{swarm}/alive/{bad}") for bad in ("x", "03", "0")]
            good = net.liveliness().declare_token(f"uavbridge/{swarm}/alive/2")
            await until(lambda: 2 in r.bus.present, what="uav 2 present")
            await until(lambda: r.bus.drops["bad_key"] == 3, what="three bad alive keys counted")
            assert r.bus.present == {2}
            for t in tokens + [good]:
                t.undeclare()
        finally:
            net.close()


async def test_a_burst_of_garbage_does_not_starve_real_samples(request):
    """1000 garbage puts interleaved with real ones: the real ones still arrive, every drop
    is counted (keep-latest per key may coalesce a burst; nothing invalid gets through)."""
    swarm = swarm_name(request.node.nodeid)
    port = free_tcp_port()
    async with receiver(swarm, port=port) as r:
        net = raw_session(port)
        try:
            net.put(vehicle_key(swarm, VICTIM), encode(FIRST))
            await until(lambda: VICTIM in r.agent.latest_heard)
            for k in range(1000):
                net.put(f"uavbridge/{swarm}/uav/{k % 7 + 1}/state", bytes([k % 256]) * (k % 80))
            last = await publish_until_heard(net, swarm, r, first_seq=20)
            assert all(s.sender_id == VICTIM and (s.seq == 10 or 20 <= s.seq <= last) for s in r.heard)
            assert r.bus.drops["malformed"] >= 1 and not r.loop_errors
        finally:
            net.close()


@settings(max_examples=300, deadline=None)
@given(key_id=st.one_of(st.integers(0, 70000).map(str), st.text(max_size=6)),
       payload=st.one_of(st.binary(max_size=80), st.binary(min_size=64, max_size=64).map(lambda b: b"UB\x01" + b[3:])))
def test_check_never_raises_anything_but_a_listed_drop(key_id, payload):
    bus = Bus(BusConfig(swarm="fuzz"))
    try:
        s = bus.check(f"uavbridge/fuzz/uav/{key_id}/state", payload, time.time_ns())
    except WireError as exc:
        assert exc.reason in DROP_REASONS
    else:
        assert isinstance(s, StateSample) and str(s.sender_id) == key_id
        assert max(abs(s.pos_ned_m[0]), abs(s.pos_ned_m[1])) <= wire.MAX_POS_M


async def test_a_giant_message_is_refused_by_zenoh_and_the_link_survives(request):
    """Beyond MAX_ZENOH_MESSAGE_BYTES Zenoh itself discards the message before reassembly
    (no memory spent on it, not counted here); the sender's link and real samples go on.

    While the giant's fragments fill the sender's queue, the next sample may be dropped at
    the sender (see :func:`publish_until_heard`)."""
    from uavbridge.runtime.bus import MAX_ZENOH_MESSAGE_BYTES

    swarm = swarm_name(request.node.nodeid)
    port = free_tcp_port()
    async with receiver(swarm, port=port) as r:
        net = raw_session(port)
        try:
            net.put(vehicle_key(swarm, VICTIM), encode(FIRST))
            await until(lambda: VICTIM in r.agent.latest_heard)
            received = r.bus.received
            net.put(vehicle_key(swarm, VICTIM), encode(state(VICTIM, 11, 1100)) + bytes(2 * MAX_ZENOH_MESSAGE_BYTES))
            last = await publish_until_heard(net, swarm, r, first_seq=12)
            heard = [s.seq for s in r.heard]
            assert heard[0] == FIRST.seq and 11 not in heard and all(12 <= k <= last for k in heard[1:])
            assert heard == sorted(heard)
            assert r.bus.received == received + len(heard) - 1  # the giant one never reached the bus
            assert not r.bus.drops and not r.loop_errors
        finally:
            net.close()
