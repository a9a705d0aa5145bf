"""The slot-error classifier (uavbridge/tools/slot_failures.py) on a synthetic settling:
each rule can fail — a follower still on its way (late), one that sat in its slot and was
driven out (pushed), two that hold each other's slots (crossing), one in its slot (not a
failure), and episodes that are not slot-error-only failures are left out."""

import numpy as np

from uavbridge.config import DEFAULT
from uavbridge.models.metrics import COLLISION, SUCCESS
from uavbridge.scenario import Scenario
from uavbridge.sim import EpisodeResults, Trace
from uavbridge.tools import slot_failures as sf

T, ARRIVAL, SETTLE = 120, 9, 100  # steps recorded; the leader's last flying step; the settling


def scenario(name: str) -> Scenario:
    return Scenario(name=name, arena_m=(600.0, 600.0), start_m=(100.0, 300.0), goal_m=(500.0, 300.0))


def flight(sc: Scenario) -> np.ndarray:
    """(T, V, 2): the leader at its goal; UAV 1 late, UAV 2 pushed out, UAVs 3 and 6 on each
    other's slots, UAV 4 in its slot."""
    cc = sc.consensus(DEFAULT.consensus)
    off = np.asarray(cc.offsets_ned_m, float)
    lead = cc.leader_id - 1
    slots = np.asarray(sc.goal_m) + off - off[lead]
    pos = np.repeat(slots[None], T, axis=0)
    t = np.arange(T)
    back = np.array([-1.0, 0.0])
    pos[:, 0] = slots[0] + back * np.clip(40.0 - 0.15 * (t - ARRIVAL), 25.0, 40.0)[:, None]  # 40 m -> 25 m
    pos[:, 1] = slots[1] + back * np.where(t < 50, 0.5, 12.0)[:, None]  # in its slot, then 12 m out
    pos[:, 2], pos[:, 5] = slots[5] + 1.0, slots[2] + 1.0  # each on the other's slot
    return pos


def results(scs: list[Scenario], outcome: list[int], follower_hits: list[int]) -> EpisodeResults:
    tr = Trace()
    flights = [flight(sc) for sc in scs]
    for k in range(T):
        tr.pos.append(np.stack([f[k] for f in flights]))
        tr.speed.append(np.zeros((len(scs), 6)))
        tr.obstacles.append(np.zeros((len(scs), 0, 2)))
    b = len(scs)
    res = EpisodeResults([sc.name for sc in scs], np.array(outcome), np.full(b, ARRIVAL + 1), np.full(b, 9.0), trace=tr)
    res.follower_collisions = np.array(follower_hits)
    res.inter_vehicle_collisions = np.zeros(b, int)
    res.settle_steps = np.full(b, SETTLE)
    res.slot_error_m = np.full(b, 30.0)
    res.swarm_success = np.zeros(b, bool)
    return res


def test_each_failing_follower_gets_its_class():
    scs = [scenario("a"), scenario("hit"), scenario("crashed")]
    rows = sf.classify(scs, results(scs, [SUCCESS, SUCCESS, COLLISION], [0, 1, 0]), DEFAULT)
    assert [r["name"] for r in rows] == ["a"]  # a contact or a leader failure is not a slot error
    got = {i: f["cls"] for i, f in rows[0]["followers"].items()}
    assert got == {1: "late", 2: "pushed", 3: "crossing", 6: "crossing"}
    assert rows[0]["primary"] == "late"  # the follower farthest out at the end
    assert rows[0]["assignment"] == [1, 2, 6, 4, 3]


def test_best_assignment_is_the_least_summed_distance():
    slots = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    pos = np.array([[19.0, 0.0], [1.0, 0.0], [11.0, 0.0]])
    assert sf.best_assignment(pos, slots) == (2, 0, 1)
    assert sf.best_assignment(slots, slots) == (0, 1, 2)
