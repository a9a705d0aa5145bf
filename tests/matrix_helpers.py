"""Helpers of the agent-fault tests (unit/uavbridge/runtime/test_agents.py) and the fault-matrix tests
(e2e/test_fault_matrix*.py): a fake bus (the part of the Bus an ``Agent`` uses, no sockets),
sample builders, a follower agent on the tests' one FakeLink (tests/fakes.py), and the
fault matrix run once per test session."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from uavbridge.config import Config
from uavbridge.runtime.agents import Agent, AgentConfig, Mission
from uavbridge.runtime.faults import FaultConfig
from uavbridge.runtime.wire import Flags, StateSample
from uavbridge.scenario import builtin

from fakes import FakeLink

STEP_MS = 100


def sample(sender: int, stamp_ms: int, seq: int | None = None, pos=(100.0, 130.0), vel=(0.0, 0.0),
           flags: Flags = Flags(0)) -> StateSample:
    """A neighbour's state; seq defaults to one per step (stamp / 100 + 1)."""
    return StateSample(sender, stamp_ms // STEP_MS + 1 if seq is None else seq, stamp_ms, 0, tuple(pos), tuple(vel),
                       0.0, math.hypot(*vel), math.inf, flags)


class FakePublisher:
    def __init__(self, uav_id: int):
        self.uav_id = uav_id
        self.seq = 0
        self.sent: list[StateSample] = []
        self.closed = False

    def put(self, s: StateSample) -> None:
        self.sent.append(s)

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def close(self) -> None:
        self.closed = True


class FakeBus:
    """The Bus API an agent uses; ``present`` is set by the test."""

    def __init__(self, present=()):
        self.present: set[int] = set(present)
        self.state_listeners: list = []
        self.presence_listeners: list = []
        self.publishers: list[FakePublisher] = []

    def declare_vehicle(self, uav_id: int) -> FakePublisher:
        p = FakePublisher(uav_id)
        self.publishers.append(p)
        return p

    def add_state_listener(self, fn) -> None:
        self.state_listeners.append(fn)

    def remove_state_listener(self, fn) -> None:
        if fn in self.state_listeners:
            self.state_listeners.remove(fn)

    def add_presence_listener(self, fn) -> None:
        self.presence_listeners.append(fn)

    def remove_presence_listener(self, fn) -> None:
        if fn in self.presence_listeners:
            self.presence_listeners.remove(fn)

    def leave(self, uav_id: int) -> None:
        self.present.discard(uav_id)
        for fn in list(self.presence_listeners):
            fn(uav_id, False)


def mission(name: str = "open") -> tuple[Config, Mission]:
    cfg = Config()
    return cfg, Mission.from_scenario(builtin(name), cfg)


def follower(uav_id: int = 1, present=None, link: FakeLink | None = None, **ac_kw) -> tuple[Agent, FakeLink, FakeBus]:
    """A follower agent already flying (as after start_offboard), on fakes."""
    cfg, m = mission()
    ids = range(1, m.consensus.n_uav + 1)
    bus = FakeBus(set(ids) if present is None else present)
    link = link or FakeLink(armed=True, mode="offboard", down_m=-10.0)
    a = Agent(AgentConfig(uav_id, m, cfg, **ac_kw), link, bus)
    bus.add_presence_listener(a.on_presence)  # (run() registers it)
    a.flying = True
    return a, link, bus


def hear_all(agent: Agent, stamp_ms: int, skip=(), **kw) -> None:
    """Every other vehicle's sample stamped ``stamp_ms`` arrives (formation slots)."""
    m = agent.mission
    off = np.asarray(m.consensus.offsets_ned_m)
    lead = np.array([100.0, 130.0])
    for i in range(1, m.consensus.n_uav + 1):
        if i == agent.ac.uav_id or i in skip:
            continue
        p = lead + off[i - 1] - off[m.consensus.leader_id - 1]
        fl = Flags.LEADER if i == m.consensus.leader_id else Flags(0)
        agent.on_sample(sample(i, stamp_ms, pos=tuple(p), flags=fl | Flags.OFFBOARD | Flags.ARMED), 0)


def faults(**kw) -> FaultConfig:
    return replace(FaultConfig(), **kw)


# ---------------------------------------------------------------------------- matrix rows
def fly_row(name: str, tmp_path):
    """Fly one row of the fault matrix (the real entry point) -> (RowResult, summary,
    {uav: agent_<i>.json})."""
    import json
    from pathlib import Path

    from uavbridge.tools import fault_matrix as fm

    row = fm.parse_rows(name)[0]
    res = fm.run_rows([row], tmp_path)[0]
    log_dir = Path(res.log_dir)
    summary = json.loads((log_dir / "summary.json").read_text())
    return res, summary, fm.agent_results(log_dir, len(summary["landed"]))


def follower_steps(agents: dict, leader_id: int = 5):
    """(uav, leader_age_ms, holding) of every follower step logged."""
    for i, a in agents.items():
        if i == leader_id:
            continue
        lg = a["log"]
        for age, hold in zip(lg["leader_age_ms"], lg["holding"]):
            yield i, age, hold


def assert_row_basics(res, summary, agents, collisions_allowed: bool = False) -> None:
    """The issue's expectations of every row, read from the flight's own files."""
    from uavbridge.tools.fault_matrix import defined

    assert res.passed, [c for c in res.checks if not c[1]]
    assert not summary["stopped"] and not summary.get("aborted")
    for i, a in agents.items():
        assert defined(a["outcome"]) or a["outcome"] == "no_result", (i, a["outcome"])
    gcs = summary.get("gcs_landing") or {}
    assert all(v or gcs.get(i) == "landed" for i, v in summary["landed"].items()), (summary["landed"], gcs)
    if not collisions_allowed:
        assert summary["inter_vehicle_collisions"] == 0
        crashed_into = [e for ev in summary["events"].values() for e in ev
                        if e[1] == "vehicle_crashed" and "with vehicle" in e[2]]
        assert crashed_into == []
    flown_stale = [(i, age) for i, age, hold in follower_steps(agents) if not hold and (age is None or age > 1000)]
    assert flown_stale == []
