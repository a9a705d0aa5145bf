"""Helpers of the agent-fault tests (test_faults_agent*.py) and the fault-matrix tests
(test_faults_matrix*.py): a scriptable fake MAVLink link and a fake bus (the parts of the
contracts an ``Agent`` uses, no sockets), sample/telemetry builders, and the fault matrix
run once per test session."""

from __future__ import annotations

import asyncio
import collections
import math
from dataclasses import dataclass, field, replace

import numpy as np

from uavbridge.config import UINT16_MAX, Config
from uavbridge.runtime.agents import Agent, AgentConfig, Mission
from uavbridge.runtime.faults import FaultConfig
from uavbridge.runtime.wire import Flags, StateSample
from uavbridge.scenario import builtin

STEP_MS = 100


@dataclass(frozen=True)
class Tel:
    """A telemetry snapshot (the link contract's Telemetry fields)."""

    time_boot_ms: int
    pos_ned_m: tuple[float, float] = (100.0, 100.0)
    down_m: float = -10.0
    vel_ned_m_s: tuple[float, float] = (0.0, 0.0)
    heading_rad: float = 0.0
    speed_m_s: float = 0.0
    armed: bool = True
    mode: str = "offboard"


@dataclass(frozen=True)
class Scan:
    time_usec: int = 0
    distances_cm: np.ndarray = field(default_factory=lambda: np.full(72, UINT16_MAX, np.uint16))  # nothing in range
    increment_deg: float = 5.0
    angle_offset_deg: float = 0.0
    min_distance_cm: int = 1
    max_distance_cm: int = 6000
    frame: int = 1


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


class FakeLink:
    """A scriptable MavlinkLink: records every call; the test feeds telemetry with
    :meth:`feed` (or calls the agent's step directly) and sets ``mode``/``armed``/
    ``system_status``/``down_m`` as the vehicle would."""

    def __init__(self, armed: bool = False, mode: str = "hold", down_m: float = 0.0):
        self.armed = armed
        self.mode = mode
        self.system_status = 3  # MAV_STATE_STANDBY
        self.down_m = down_m
        self.latest: Tel | None = None
        self.latest_scan = Scan()
        self.stats: dict[str, int] = {"rx_packets": 0}
        self.status_texts: collections.deque = collections.deque(maxlen=64)
        self.calls: list[str] = []
        self.setpoints: list[tuple[tuple[float, float], float, int | None]] = []
        self.mode_on_request: str | None = None  # what a HEARTBEAT request reveals
        self.offboard_failures = 0  # start_offboard raises this many times first
        self._queue: asyncio.Queue = asyncio.Queue()
        self.closed = False

    # -- telemetry ------------------------------------------------------------------
    def tel(self, stamp_ms: int, **kw) -> Tel:
        t = Tel(stamp_ms, armed=self.armed, mode=self.mode, down_m=self.down_m, **kw)
        self.latest = t
        return t

    def feed(self, stamp_ms: int, **kw) -> None:
        self._queue.put_nowait(self.tel(stamp_ms, **kw))

    async def telemetry_stream(self):
        while not self.closed:
            t = await self._queue.get()
            if t is None:
                return
            yield t

    # -- commands -------------------------------------------------------------------
    async def wait_heartbeat(self, timeout_s: float = 10.0) -> int:
        self.calls.append("wait_heartbeat")
        return 1

    async def arm(self, timeout_s: float = 5.0) -> None:
        self.calls.append("arm")
        self.armed = True

    async def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        self.calls.append("disarm")
        self.armed = False

    async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None:
        self.calls.append("takeoff")
        self.down_m = -alt_m
        self.mode = "hold"

    async def start_offboard(self, timeout_s: float = 5.0) -> None:
        self.calls.append("start_offboard")
        if self.offboard_failures > 0:
            self.offboard_failures -= 1
            raise RuntimeError("mode offboard refused: TEMPORARILY_REJECTED")
        self.mode = "offboard"

    async def hold(self) -> None:
        self.calls.append("hold")
        self.mode = "hold"

    async def land(self, timeout_s: float = 60.0) -> None:
        self.calls.append("land")
        self.mode = "land"
        self.down_m = 0.0
        self.armed = False

    async def command_long(self, command: int, params=(), *, timeout_s: float = 5.0, retry_s: float = 0.5) -> int:
        self.calls.append(f"command_long:{command}")
        if self.mode_on_request is not None:
            self.mode = self.mode_on_request
        return 0

    def set_velocity_setpoint(self, vel_ned_m_s, yaw_rate_rad_s, time_boot_ms=None) -> None:
        self.setpoints.append((tuple(vel_ned_m_s), float(yaw_rate_rad_s), time_boot_ms))

    async def send_velocity_setpoint(self, vel_ned_m_s, yaw_rate_rad_s, time_boot_ms: int) -> None:
        self.setpoints.append((tuple(vel_ned_m_s), float(yaw_rate_rad_s), int(time_boot_ms)))

    async def close(self) -> None:
        self.closed = True
        self._queue.put_nowait(None)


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
