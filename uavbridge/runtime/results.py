"""What an onboard agent's flight leaves behind: the per-step :class:`FlightLog` and the
:class:`AgentResult` (both round-trip through JSON: ``agent_<i>.json``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field


@dataclass
class FlightLog:
    """Per-step record of one vehicle (lists of equal length, one row per control step)."""

    stamp_ms: list[int] = field(default_factory=list)
    pos_m: list[tuple[float, float]] = field(default_factory=list)
    heading_rad: list[float] = field(default_factory=list)
    speed_m_s: list[float] = field(default_factory=list)
    cmd: list[tuple[float, float]] = field(default_factory=list)
    gains: list[tuple[float, float, float]] = field(default_factory=list)
    clearance_m: list[float] = field(default_factory=list)
    heard: list[dict[int, tuple[float, float]]] = field(default_factory=list)  # neighbour estimates
    #: follower: age of the leader state at the step (ms, vehicle clock; None: none held)
    leader_age_ms: list[int | None] = field(default_factory=list)
    #: the step was a zero-velocity hold (no usable leader state), not a control decision
    holding: list[bool] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"stamp_ms": self.stamp_ms, "pos_m": self.pos_m, "heading_rad": self.heading_rad,
                "speed_m_s": self.speed_m_s, "cmd": self.cmd,
                "gains": [[None if math.isnan(x) else x for x in g] for g in self.gains],
                "clearance_m": [None if math.isinf(c) else c for c in self.clearance_m],
                "leader_age_ms": self.leader_age_ms, "holding": self.holding}

    @classmethod
    def from_json(cls, d: dict) -> "FlightLog":
        f = cls()
        f.stamp_ms = list(d["stamp_ms"])
        f.pos_m = [tuple(p) for p in d["pos_m"]]
        f.heading_rad = list(d["heading_rad"])
        f.speed_m_s = list(d["speed_m_s"])
        f.cmd = [tuple(c) for c in d["cmd"]]
        f.gains = [tuple(math.nan if x is None else x for x in g) for g in d["gains"]]
        f.clearance_m = [math.inf if c is None else c for c in d["clearance_m"]]
        f.leader_age_ms = list(d.get("leader_age_ms", [None] * len(f.stamp_ms)))
        f.holding = [bool(h) for h in d.get("holding", [False] * len(f.stamp_ms))]
        return f


@dataclass
class AgentResult:
    uav_id: int
    role: str
    outcome: str  # leader: success|collision|out_of_bounds|timeout|stopped; follower: its end
    steps: int
    log: FlightLog
    drops: dict[str, int]
    link_stats: dict[str, int]
    tick_latency_us: list[float]
    sync_timeouts: int
    landed: bool
    error: str | None = None
    fly_wall_s: float = 0.0  # wall time from the first to the last control step
    bus_latency_us: list[float] = field(default_factory=list)  # receive - send wall clock, per sample
    #: [[stamp_ms (vehicle clock), event, detail], ...] as emitted through Agent._event
    events: list[list] = field(default_factory=list)
    faults: dict[str, int] = field(default_factory=dict)  # FaultInjector.counts (offered, lost, jittered, ...)
    #: the leader, after its arrival: the settling as it heard its formation (steps,
    #: slot_error_m, settled, rmse_arrival_m, rmse_settled_m); None otherwise
    settle: dict | None = None

    def to_json(self) -> dict:
        return {"uav_id": self.uav_id, "role": self.role, "outcome": self.outcome, "steps": self.steps,
                "drops": self.drops, "link_stats": self.link_stats, "sync_timeouts": self.sync_timeouts,
                "landed": self.landed, "error": self.error, "log": self.log.to_json(),
                "tick_latency_us": self.tick_latency_us, "fly_wall_s": self.fly_wall_s,
                "bus_latency_us": self.bus_latency_us, "events": self.events, "faults": self.faults,
                "settle": self.settle}

    @classmethod
    def from_json(cls, d: dict) -> "AgentResult":
        return cls(d["uav_id"], d["role"], d["outcome"], d["steps"], FlightLog.from_json(d["log"]),
                   d["drops"], d["link_stats"], d.get("tick_latency_us", []), d["sync_timeouts"],
                   d["landed"], d.get("error"), d.get("fly_wall_s", 0.0), d.get("bus_latency_us", []),
                   [list(e) for e in d.get("events", [])], dict(d.get("faults", {})), d.get("settle"))
