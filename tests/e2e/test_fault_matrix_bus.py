"""Fault matrix, bus rows: each a full lockstep flight of the built-in `several` through
`uavbridge fly` with one Zenoh fault injected at every receiver. Expectations (issue 7):
a defined end state, every vehicle landed, no inter-vehicle collision up to 30 % loss /
300 ms delay, no follower step flown on a stale leader state; and each fault visibly
applied (the injector's own counts and the leader-state ages in the per-step logs)."""

import pytest

from matrix_helpers import assert_row_basics, fly_row, follower_steps

pytestmark = [pytest.mark.expensive, pytest.mark.timeout(600)]


def injected(agents, key):
    return sum(a.get("faults", {}).get(key, 0) for a in agents.values())


@pytest.mark.xdist_group("several-flight")  # with xdist: one worker flies the shared reference flight
def test_baseline_arrives(several_flight):
    res, summary, agents = several_flight
    assert_row_basics(res, summary, agents)
    assert summary["outcome"] == "success" and all(o in ("success", "leader_done") for o in summary["outcomes"].values())
    assert all(age == 0 for _i, age, _h in follower_steps(agents))  # lockstep: the leader's state of this very step
    assert injected(agents, "offered") == 0


@pytest.mark.parametrize("name,p", [("loss10", 0.1), ("loss30", 0.3), ("loss50", 0.5)])
def test_loss(tmp_path, name, p):
    res, summary, agents = fly_row(name, tmp_path)
    assert_row_basics(res, summary, agents, collisions_allowed=p > 0.3)
    offered, lost = injected(agents, "offered"), injected(agents, "lost")
    assert offered > 5000 and abs(lost / offered - p) < 0.03
    assert sum(a["drops"].get("injected_loss", 0) for a in agents.values()) == lost
    ages = [age for _i, age, hold in follower_steps(agents) if not hold]
    assert max(ages) > 0  # followers did fly on older (KF-predicted) leader states, within stale_ms


@pytest.mark.parametrize("name,delay_ms", [("delay100", 100), ("delay300", 300)])
def test_delay(tmp_path, name, delay_ms):
    res, summary, agents = fly_row(name, tmp_path)
    assert_row_basics(res, summary, agents)
    ages = {age for _i, age, _h in follower_steps(agents)}
    # delivered at the first control step at or after stamp + delay (steps of 100 ms)
    assert ages == {-(-delay_ms // 100) * 100}


def test_jitter(tmp_path):
    res, summary, agents = fly_row("jitter", tmp_path)
    assert_row_basics(res, summary, agents)
    ages = [age for _i, age, _h in follower_steps(agents)]
    assert set(ages) <= {0, 100, 200, 300} and len(set(ages)) >= 3
    assert injected(agents, "jittered") > 0.9 * injected(agents, "offered")
    assert sum(a["drops"].get("out_of_order", 0) for a in agents.values()) > 0  # overtaken samples dropped


def test_reorder(tmp_path):
    res, summary, agents = fly_row("reorder", tmp_path)
    assert_row_basics(res, summary, agents)
    held = injected(agents, "held_back")
    assert abs(held / injected(agents, "offered") - 0.2) < 0.03
    ooo = sum(a["drops"].get("out_of_order", 0) for a in agents.values())
    assert 0.5 * held < ooo <= held  # arrives after its successor: dropped by the sequence gate


def test_duplicate(tmp_path):
    res, summary, agents = fly_row("duplicate", tmp_path)
    assert_row_basics(res, summary, agents)
    for a in agents.values():  # every second copy dropped by the sequence gate, nothing else
        assert a["drops"].get("out_of_order", 0) == a["faults"].get("duplicated", 0) > 0
    assert summary["outcome"] == "success"
