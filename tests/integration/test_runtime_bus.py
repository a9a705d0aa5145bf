"""The Zenoh bus on loopback: state exchange, drops counted, liveliness join/leave."""

import asyncio
import json

import pytest

from uavbridge.mavlink.ports import free_tcp_port
from uavbridge.runtime.bus import Bus, BusConfig, BusError
from uavbridge.runtime.wire import StateSample, encode


def sample(uid, seq):
    return StateSample(uid, seq, seq * 100, 0, (float(seq), 0.0), (1.0, 0.0), 0.0, 1.0)


async def until(pred, timeout_s=5.0):
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not pred():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError("condition not reached")
        await asyncio.sleep(0.01)


async def test_state_exchange_and_malformed_counted(bus):
    got = []
    bus.add_state_listener(lambda s, ns: got.append(s))
    pub = bus.declare_vehicle(4)
    pub.put(sample(4, pub.next_seq()))
    await until(lambda: got)
    assert got[0].sender_id == 4 and got[0].seq == 1
    # one at a time: the bus keeps only the latest sample per key
    bus.put_raw(4, b"garbage")
    await until(lambda: bus.drops["malformed"] == 1)
    bus.put_raw(4, b"UB\x09" + bytes(61))
    await until(lambda: bus.drops["unknown_version"] == 1)
    bus.put_raw(2, encode(sample(4, 9)))  # key says 2, sample says 4: spoofed
    await until(lambda: bus.drops["spoofed"] == 1)
    bus.put_raw(4, encode(sample(4, 1)))  # a replay of the first sample
    await until(lambda: bus.drops["out_of_order"] == 1)
    assert len(got) == 1
    pub.close()


async def test_two_sessions_see_each_other_join_and_leave(bus_config):
    # session A listens on a known port; B connects to it (what `fly --processes` does)
    port = free_tcp_port()
    a_cfg = BusConfig(swarm=bus_config.swarm, listen=(f"tcp/127.0.0.1:{port}",))
    b_cfg = BusConfig(swarm=bus_config.swarm, connect=(f"tcp/127.0.0.1:{port}",))
    async with Bus(a_cfg) as a, Bus(b_cfg) as b:
        events = []
        a.add_presence_listener(lambda uid, present: events.append((uid, present)))
        heard = []
        a.add_state_listener(lambda s, ns: heard.append(s.sender_id))
        follower = b.declare_vehicle(3)
        await until(lambda: 3 in a.present)
        for k in range(1, 4):
            follower.put(sample(3, k))
        await until(lambda: heard)
        follower.close()  # the follower leaves
        await until(lambda: 3 not in a.present)
        assert events == [(3, True), (3, False)]


async def test_bad_zenoh_config_is_one_line(tmp_path):
    bad = tmp_path / "z.json5"
    bad.write_text("{ mode: 'peer', listen: { endpoints: 12 } ")
    with pytest.raises(BusError) as ei:
        async with Bus(BusConfig(zenoh_config_file=str(bad))):
            pass
    assert "\n" not in str(ei.value)
    with pytest.raises(BusError):
        async with Bus(BusConfig(zenoh_config_file=str(tmp_path / "missing.json5"))):
            pass


async def test_zenoh_config_file_is_used(tmp_path, bus_config):
    # the file listens on a port of its own choosing, which the defaults (and the BusConfig's
    # own listen endpoint, ignored when a file is given) never would: a second session that
    # connects only to that port hears the file's session only if the file was applied
    port = free_tcp_port()
    f = tmp_path / "z.json5"
    f.write_text(json.dumps({"mode": "peer", "scouting": {"multicast": {"enabled": False}},
                             "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]}}))
    cfg = BusConfig(swarm=bus_config.swarm, zenoh_config_file=str(f), listen=("tcp/127.0.0.1:0",))
    async with Bus(cfg) as a, Bus(BusConfig(swarm=bus_config.swarm, connect=(f"tcp/127.0.0.1:{port}",))) as b:
        got = []
        a.add_state_listener(lambda s, ns: got.append(s.sender_id))
        p = b.declare_vehicle(1)
        await until(lambda: 1 in a.present)  # b reached a through the file's endpoint
        for k in range(1, 50):  # until heard: the first put can race the subscription's propagation
            p.put(sample(1, k))
            if got:
                break
            await asyncio.sleep(0.1)
        assert got and got[0] == 1
        p.close()


async def test_keep_latest_per_key(bus):
    """A consumer blocked through a burst reads only the newest sample of each key, once."""
    import threading
    import time

    from uavbridge.runtime.bus import state_key
    from uavbridge.runtime.wire import decode

    got: dict[int, list[int]] = {2: [], 3: []}
    bus.add_state_listener(lambda s, ns: got[s.sender_id].append(s.seq))
    pubs = {uid: bus.declare_vehicle(uid) for uid in got}
    # a raw subscriber of our own, called in Zenoh's thread, tells when the whole burst has
    # reached this session while the event loop (the bus's consumer) is still blocked
    last_seen: dict[int, int] = {}
    all_in = threading.Event()

    def raw(smp):
        s = decode(smp.payload.to_bytes())
        last_seen[s.sender_id] = s.seq
        if all(last_seen.get(uid) == 200 for uid in got):
            all_in.set()

    sub = bus.session.declare_subscriber(f"{state_key(bus.cfg.swarm, '*')}", raw)
    try:
        for k in range(1, 201):  # no await: the loop cannot drain during the burst
            for uid, pub in pubs.items():
                pub.put(sample(uid, k))
        assert all_in.wait(10.0), last_seen  # blocks the loop on purpose
        # the bus's own callback may run after ours for the last sample: wait (the loop still
        # blocked) until the bus holds the newest sample of each key
        def bus_holds_the_newest() -> bool:
            with bus._lock:
                held = [decode(raw) for raw, _t in bus._pending.values()]
            return all(any(h.sender_id == uid and h.seq == 200 for h in held) for uid in got)

        deadline = time.monotonic() + 30.0
        while not bus_holds_the_newest():
            assert time.monotonic() < deadline, "the bus never held the burst's last samples"
            time.sleep(0.01)
        await until(lambda: all(got[uid] for uid in got))
        await asyncio.sleep(0.3)  # anything more would be a queued backlog arriving
    finally:
        sub.undeclare()
    # keep-latest: one sample per key, the newest; a FIFO would deliver all 200 of each
    assert got == {2: [200], 3: [200]}, {uid: (len(v), v[:3]) for uid, v in got.items()}
    for pub in pubs.values():
        pub.close()


async def test_identity_expands_in_the_file_name_and_text(tmp_path, bus_config):
    conf = {"mode": "peer", "scouting": {"multicast": {"enabled": False}},
            "listen": {"endpoints": ["tcp/127.0.0.1:0"]}, "metadata": {"name": "agent-{id}"}}
    (tmp_path / "agent_7.json5").write_text(json.dumps(conf))
    bc = BusConfig(swarm=bus_config.swarm, zenoh_config_file=str(tmp_path / "agent_{id}.json5"), identity="7")
    assert bc.config_path() == tmp_path / "agent_7.json5"
    async with Bus(bc) as b:
        assert b.session.info.zid is not None
    with pytest.raises(BusError, match="identity"):  # {id} without one: one line, not a missing file
        async with Bus(BusConfig(swarm=bus_config.swarm, zenoh_config_file=str(tmp_path / "agent_{id}.json5"))):
            pass
    (tmp_path / "one.json5").write_text(json.dumps(conf))
    with pytest.raises(BusError, match="identity"):  # {id} in the text
        async with Bus(BusConfig(swarm=bus_config.swarm, zenoh_config_file=str(tmp_path / "one.json5"))):
            pass
    with pytest.raises(ValueError):
        BusConfig(identity="../x")


def test_key_ids_are_plain_integers():
    from uavbridge.runtime.bus import _id_from_key
    sw = "s"
    assert _id_from_key("uavbridge/s/uav/3/state", sw, "state") == 3
    assert _id_from_key("uavbridge/s/alive/65535", sw, "alive") == 65535
    for bad in ("03", "+3", "3_0", "x", "", "0", "65536", "\u0663", " 3", "3.0"):
        assert _id_from_key(f"uavbridge/s/uav/{bad}/state", sw, "state") is None, bad
    assert _id_from_key("uavbridge/other/uav/3/state", sw, "state") is None
    assert _id_from_key("uavbridge/s/uav/3/state/x", sw, "state") is None


async def test_a_late_join_does_not_reopen_the_replay_gate(bus, monkeypatch):
    # Zenoh does not order a liveliness join against the sender's samples: hold the join
    # back until after the first sample, then replay that sample
    held = []
    real = bus._presence
    monkeypatch.setattr(bus, "_presence", lambda key, present: held.append((key, present)))
    got = []
    bus.add_state_listener(lambda s, ns: got.append(s))
    pub = bus.declare_vehicle(4)
    pub.put(sample(4, pub.next_seq()))
    await until(lambda: got and held)
    for key, present in held:
        real(key, present)
    assert 4 in bus.present
    bus.put_raw(4, encode(sample(4, 1)))
    await until(lambda: bus.drops["out_of_order"] == 1)
    assert len(got) == 1
    # a leave does reset it: the sender may come back counting from 1
    real(held[0][0], False)
    bus.put_raw(4, encode(sample(4, 1)))
    await until(lambda: len(got) == 2)
    pub.close()
