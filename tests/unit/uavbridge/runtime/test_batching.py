"""Followers decided together (cores.decide_followers, runtime.batching) decide exactly what
each decides alone: every output and every memory bit for bit, whatever the batch mixes
(neighbour sets of different sizes, vehicles heard or not, memories forgotten after a
hold, the escape's stagnation window, the leader's trail, either airframe)."""

from __future__ import annotations

import asyncio
import copy
from dataclasses import replace

import numpy as np
import pytest

from uavbridge.cli import args as A
from uavbridge.config import Config
from uavbridge.flight.plan import with_vehicles
from uavbridge.models import memory_rows
from uavbridge.models.kinematics import velocity_ned
from uavbridge.models.sensor import scan_cm
from uavbridge.runtime import cores as C
from uavbridge.runtime.batching import DecisionBatcher
from uavbridge.runtime.cores import FollowerCore, FollowerInput, Mission, decide_followers
from uavbridge.scenario import builtin


def _bits(dec) -> list[int]:
    """The decision's floats as their bit patterns (-0.0 != 0.0, NaN == NaN)."""
    return np.array([*dec.vel_ned_m_s, dec.yaw_rate_rad_s, *dec.cmd]).view(np.int64).tolist()


def _memory_bits(core: FollowerCore) -> list[bytes]:
    om, acc, esc, trail, tracks = core.memories()
    out = [] if om._prev is None else [a.tobytes() for a in om._prev]
    out += [] if tracks._prev is None else [a.tobytes() for a in tracks._prev]
    out += [] if acc._prev is None else [acc._prev.tobytes()]
    if trail.shape is not None:  # the trail's points up to its count (a stacked row is padded past it)
        out += [trail.pts[0, :int(trail.n[0])].tobytes(), str(trail.k).encode()]
        out += [getattr(trail, name).tobytes() for name in memory_rows._TRAIL_ROWS]
    return out + [a.tobytes() for a in memory_rows._esc_row(esc)]  # a never-run escape = a fresh one


def _flight(airframe: str, vehicles: int, escape: bool):
    cfg = A.config_with_airframe(Config(), airframe)
    sc = with_vehicles(builtin("several"), vehicles)
    m = Mission.from_scenario(sc, cfg)
    if escape:  # it fires among these steps: a short window, any progress is none, any pull;
        # the leader's trail is taken whenever the line to the slot is blocked, and kept (not
        # ended at its point nearest the slot: these random steps' trails would end at once)
        m = replace(m, consensus=replace(m.consensus, escape=True, escape_window_steps=3, escape_min_progress_m=1e6,
                                         escape_pull_m_s2=0.0, trail_engage_m=0.0, trail_min_closing_m=1e6,
                                         trail_closing_steps=2, trail_spacing_m=0.1, trail_release_steps=1000,
                                         trail_release_m=0.0, trail_end_at_slot=False))
    return cfg, sc, m


def _steps(cfg, sc, m, rng, n_steps):
    """Random steps of the swarm among two obstacles (in range, some vehicles inside one,
    vehicles close): per step the follower inputs, some followers holding (their memories
    forgotten)."""
    n = m.consensus.n_uav
    st = np.zeros((n, 4))
    st[:, :2] = np.mean(sc.world().centers_m[0, 1:3], axis=0) + rng.normal(size=(n, 2)) * 15
    st[:, 2] = rng.uniform(0, 2 * np.pi, n)
    st[:, 3] = rng.uniform(0, 8, n)
    world = sc.world()
    for k in range(n_steps):
        moving = rng.random(n) < 0.7  # the others stand still: the escape's window sees no progress
        st[moving, :2] += velocity_ned(st[moving]) * cfg.kin.dt_s
        st[:, 2] = np.mod(st[:, 2] + rng.normal(size=n) * 0.1, 2 * np.pi)
        st[:, 3] = np.clip(st[:, 3] + rng.normal(size=n), 0, 15)
        if k % 7 == 3:
            st[:, 3] = 0.0  # at rest: zero velocities, signed zeros
        scan = scan_cm(st[None, :, :2], world, cfg.sensor)[0]
        vel = velocity_ned(st)
        step = {}
        for i in m.consensus.follower_ids:
            if rng.random() < 0.15:
                step[i] = None  # holding: forgets
                continue
            heard = {j + 1: (st[j, :2].copy(), vel[j].copy()) for j in range(n) if rng.random() < 0.8}
            if rng.random() < 0.8:  # every vehicle still in the way, only some of them fresh
                others = {j + 1: (st[j, :2] + rng.normal(size=2), vel[j].copy()) for j in range(n)}
                others.update(heard)
            else:
                others = dict(heard)
            kw = {}
            if airframe_of(cfg) == "multicopter":
                kw = {"vel_ned": (float(vel[i - 1, 0]), float(vel[i - 1, 1])), "yaw_rad": float(st[i - 1, 2])}
            step[i] = FollowerInput(st[i - 1].copy(), scan[i - 1], heard, others, **kw)
        yield step


def airframe_of(cfg) -> str:
    return cfg.kin.airframe


@pytest.mark.parametrize("airframe,vehicles,escape", [("unicycle", 6, False), ("unicycle", 12, True),
                                                      ("multicopter", 6, True), ("multicopter", 12, False)])
def test_followers_decided_together_decide_as_each_alone(airframe, vehicles, escape, monkeypatch):
    cfg, sc, m = _flight(airframe, vehicles, escape)
    ids = list(m.consensus.follower_ids)
    alone = {i: FollowerCore(cfg, m, i) for i in ids}
    together = {i: FollowerCore(cfg, m, i) for i in ids}
    seen = {"rows": 0, "padded": 0, "fired": 0}
    group = C._decide_group

    def spy(cores, inputs, others):
        if len(cores) > 1:
            seen["rows"] += len(cores)
            sizes = {sum((j + 1) in x.heard for j, _w in c.neighbours) for c, x in zip(cores, inputs)}
            seen["padded"] += len(sizes) > 1
        return group(cores, inputs, others)

    monkeypatch.setattr(C, "_decide_group", spy)
    for step in _steps(cfg, sc, m, np.random.default_rng(vehicles), 40):
        deciding = [i for i in ids if step[i] is not None]
        for i in ids:
            if step[i] is None:
                alone[i].forget()
                together[i].forget()
        got = decide_followers([together[i] for i in deciding], [step[i] for i in deciding])
        for i, dec in zip(deciding, got):
            x = step[i]
            kw = {} if x.vel_ned is None else {"vel_ned": x.vel_ned, "yaw_rad": x.yaw_rad}
            want = alone[i].decide(x.state, x.dist_cm, x.heard, x.others, **kw)
            assert _bits(dec) == _bits(want), (i, dec, want)
            assert _memory_bits(together[i]) == _memory_bits(alone[i]), i
            seen["fired"] += int(together[i].escape.hold[0] > 0) if together[i].escape.hold.shape == (1,) else 0
            seen["trail"] = seen.get("trail", 0) + int(together[i].trail.shape is not None
                                                        and bool(together[i].trail.on[0]))
    # the batches mixed what they should: several rows, neighbour lists of different sizes
    assert seen["rows"] > 3 * len(ids) and seen["padded"] > 5, seen
    if escape:  # the escape's and the trail's memories were exercised, not only carried
        assert seen["fired"] > 0, seen
        assert all(together[i].trail.shape is not None and together[i].trail.n[0] > 3 for i in ids)
        if vehicles > 6:  # a follower flew the trail (among 6 none is blocked on these draws)
            assert seen.get("trail", 0) > 0, seen


def test_the_neighbour_padding_changes_no_sum_by_a_bit():
    """consensus_accel's sum over the neighbours (axis -2) of a row padded to a wider batch
    is the row's own sum, bit for bit (zero real terms included)."""
    rng = np.random.default_rng(0)
    pad_error = np.zeros(2) - C._PAD_NBR_M  # a pad's error: positive
    for real_j in (1, 2, 3, 8):
        for width in (real_j + 1, 9, 17):
            terms = rng.normal(size=(real_j, 2)) * rng.choice([0.0, 1e-3, 1.0, 1e3], size=(real_j, 1))
            pads = np.stack([-0.0 * pad_error] * (width - real_j))
            own = np.sum(terms[None], axis=-2)
            padded = np.sum(np.concatenate([terms, pads])[None], axis=-2)
            assert own.tobytes() == padded.tobytes(), (real_j, width)


async def test_one_batch_per_turn_and_each_its_own_error():
    cfg, sc, m = _flight("unicycle", 6, False)
    ids = list(m.consensus.follower_ids)
    step = next(_steps(cfg, sc, m, np.random.default_rng(3), 1))
    step = {i: x or FollowerInput(np.array([0.0, 0.0, 0.0, 1.0]), step[ids[0]].dist_cm, {}) for i, x in step.items()}
    cores = {i: FollowerCore(cfg, m, i) for i in ids}
    want = {i: _bits(copy.deepcopy(cores[i]).decide(step[i].state, step[i].dist_cm, step[i].heard, step[i].others))
            for i in ids}
    batcher = DecisionBatcher.of_running_loop()
    assert DecisionBatcher.of_running_loop() is batcher  # one per loop

    async def agent(i, delay_turns):
        for _ in range(delay_turns):
            await asyncio.sleep(0)
        return await batcher.decide(cores[i], step[i])

    got = await asyncio.gather(*(agent(i, k % 2) for k, i in enumerate(ids)))  # submitted in two turns
    assert batcher.calls == 1 and batcher.rows == len(ids)
    assert [_bits(d) for d in got] == [want[i] for i in ids]
    # a follower whose input is broken gets its error; the others their decisions
    bad = replace(step[ids[0]], dist_cm=np.zeros(5))
    res = await asyncio.gather(batcher.decide(cores[ids[0]], bad),
                               *(batcher.decide(cores[i], step[i]) for i in ids[1:]), return_exceptions=True)
    assert isinstance(res[0], ValueError) and batcher.calls == 2
    assert all(not isinstance(r, Exception) for r in res[1:])
    # one whose neighbours cannot even be read (before the batch's arrays are made): the same
    odd = replace(step[ids[1]], others={1: (np.zeros(3), np.zeros(2)), 4: (np.zeros(2), np.zeros(2))})
    async with asyncio.timeout(60):  # a batch that never answers fails here, not by hanging
        res = await asyncio.gather(batcher.decide(cores[ids[1]], odd),
                                   *(batcher.decide(cores[i], step[i]) for i in ids if i != ids[1]),
                                   return_exceptions=True)
    assert isinstance(res[0], ValueError) and batcher.calls == 3
    assert all(not isinstance(r, Exception) for r in res[1:])
