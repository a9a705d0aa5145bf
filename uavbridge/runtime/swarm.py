"""Swarm lifecycle: every agent of the formation in one process, one Zenoh session.

``run_swarm`` sets up in order (Zenoh bus, one MAVLink link per vehicle, the agents) and
tears down in reverse (``AsyncExitStack``); the agents fly under one ``TaskGroup`` (a
crash in one cancels the others, and every cancelled agent still lands in its
``finally``). ``stop`` (Ctrl-C / SIGTERM) ends the flight: every agent holds, lands and
disarms. :func:`flight_summary` turns the agents' per-step logs into the final summary
and the offline simulator's ``Trace`` so the plots are the same as ``uavbridge plot``.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Awaitable, Callable

import numpy as np

from uavbridge.config import Config
from uavbridge.leader import LeaderController
from uavbridge.models.metrics import OUTCOME_NAMES, formation_rmse
from uavbridge.models.consensus import Topology
from uavbridge.runtime.agents import LEADER, Agent, AgentConfig, AgentResult, Mission
from uavbridge.runtime.bus import Bus, BusConfig
from uavbridge.runtime.wire import Flags, StateSample
from uavbridge.sim import EpisodeResults, Trace

OpenLink = Callable[[int], Awaitable[object]]


class StatusMonitor:
    """Listens to the bus: latest state of every vehicle -> a live status line on stderr."""

    def __init__(self, mission: Mission, cfg: Config, stream=None, period_s: float = 0.25, enabled: bool = True):
        self.mission = mission
        self.cfg = cfg
        self.topo = Topology.from_config(mission.consensus)
        self.latest: dict[int, StateSample] = {}
        self.stream = stream if stream is not None else sys.stderr
        self.period_s = period_s
        self.enabled = enabled
        self._last_print = 0.0
        self.k0_ms: int | None = None
        self.min_clearance_m = math.inf
        self.lines = 0

    def on_sample(self, s: StateSample, recv_ns: int) -> None:
        self.latest[s.sender_id] = s
        leader = self.mission.consensus.leader_id
        if s.sender_id != leader:
            return
        if s.flags & Flags.OFFBOARD and self.k0_ms is None:
            self.k0_ms = s.stamp_ms
        if self.k0_ms is not None:
            self.min_clearance_m = min(self.min_clearance_m, s.clearance_m)
        now = time.monotonic()
        if self.enabled and now - self._last_print >= self.period_s:
            self._last_print = now
            self.stream.write("\r" + self.line() + "\x1b[K")
            self.stream.flush()
            self.lines += 1

    def line(self) -> str:
        leader = self.mission.consensus.leader_id
        ls = self.latest.get(leader)
        if ls is None:
            return "waiting for the leader"
        step = 0 if self.k0_ms is None else (ls.stamp_ms - self.k0_ms) // int(self.cfg.kin.dt_s * 1000)
        dgoal = math.dist(ls.pos_ned_m, self.mission.goal_m)
        n = self.mission.consensus.n_uav
        rmse = "  -"
        if all(i in self.latest for i in range(1, n + 1)):
            pos = np.array([self.latest[i].pos_ned_m for i in range(1, n + 1)])
            rmse = f"{float(formation_rmse(pos, self.topo.offsets_m, self.topo.edges)):5.1f} m"
        clr = "inf" if math.isinf(self.min_clearance_m) else f"{self.min_clearance_m:.1f} m"
        return (f"step {step:4d}  t {ls.stamp_ms / 1000.0:6.1f} s  goal {dgoal:6.1f} m  "
                f"rmse {rmse}  min clearance {clr}  uavs {len(self.latest)}")

    def close(self) -> None:
        if self.enabled and self.lines:
            self.stream.write("\n")
            self.stream.flush()


@dataclass
class SwarmResult:
    results: dict[int, AgentResult]
    wall_s: float
    bus_drops: dict[str, int] = field(default_factory=dict)
    bus_latency_us: list[float] = field(default_factory=list)


async def run_swarm(
    mission: Mission,
    agent_configs: list[AgentConfig],
    controller: LeaderController,
    open_link: OpenLink,
    bus_cfg: BusConfig = BusConfig(),
    stop: asyncio.Event | None = None,
    monitor: StatusMonitor | None = None,
    bus: Bus | None = None,
    on_agent: Callable[[Agent], None] | None = None,
) -> SwarmResult:
    """Fly every agent of ``agent_configs`` in this process; returns their results.

    ``bus``: an open bus to reuse (a soak keeps one Zenoh session over many flights);
    ``on_agent``: called with each agent before it flies (attach log writers)."""
    t0 = time.monotonic()
    stop = stop or asyncio.Event()
    async with contextlib.AsyncExitStack() as stack:
        if bus is None:
            bus = await stack.enter_async_context(Bus(bus_cfg))
        if monitor is not None:
            bus.add_state_listener(monitor.on_sample)
            stack.callback(bus.remove_state_listener, monitor.on_sample)
            stack.callback(monitor.close)
        agents = []
        for ac in agent_configs:
            link = await open_link(ac.uav_id)
            stack.push_async_callback(link.close)
            agents.append(Agent(ac, link, bus, controller if ac.role == LEADER else None))
            if on_agent is not None:
                on_agent(agents[-1])
        async with asyncio.TaskGroup() as tg:
            tasks = {a.ac.uav_id: tg.create_task(a.run(stop)) for a in agents}
        results = {i: t.result() for i, t in tasks.items()}
        lat = [x for a in agents for x in a.bus_latency_us]
        drops = dict(bus.drops)
    return SwarmResult(results, time.monotonic() - t0, drops, lat)


# ---------------------------------------------------------------------------- summary
def aligned_positions(results: dict[int, AgentResult], mission: Mission) -> tuple[np.ndarray, list[int]]:
    """(T, N, 2) positions of vehicles 1..N at the leader's control stamps (last known
    position carried forward for a vehicle without a row at that stamp)."""
    leader = results[mission.consensus.leader_id]
    stamps = leader.log.stamp_ms
    n = mission.consensus.n_uav
    pos = np.full((len(stamps), n, 2), np.nan)
    for i in range(1, n + 1):
        r = results.get(i)
        if r is None or not r.log.stamp_ms:
            continue
        by = dict(zip(r.log.stamp_ms, r.log.pos_m))
        last = r.log.pos_m[0]
        for t, s in enumerate(stamps):
            last = by.get(s, last)
            pos[t, i - 1] = last
    return pos, stamps


def in_flight(results: dict[int, AgentResult], stamps: list[int], n: int, gap_ms: int = 1000) -> np.ndarray:
    """(T, N) bool: vehicle i logged a control step no more than ``gap_ms`` before stamp t."""
    out = np.zeros((len(stamps), n), bool)
    for i in range(1, n + 1):
        r = results.get(i)
        if r is None or not r.log.stamp_ms:
            continue
        own = np.asarray(sorted(r.log.stamp_ms))
        st = np.asarray(stamps)
        k = np.searchsorted(own, st, side="right") - 1
        ok = k >= 0
        out[:, i - 1] = ok & (st - own[np.maximum(k, 0)] <= gap_ms)
    return out


def flight_summary(results: dict[int, AgentResult], mission: Mission, cfg: Config) -> tuple[dict, EpisodeResults]:
    """The JSON summary of a flight and an ``EpisodeResults`` (with trace) for plotting."""
    cc = mission.consensus
    topo = Topology.from_config(cc)
    lead = results[cc.leader_id]
    pos, stamps = aligned_positions(results, mission)
    t_n = len(stamps)
    rmse = formation_rmse(np.nan_to_num(pos), topo.offsets_m, topo.edges) if t_n else np.zeros(0)
    # eq 32 over the vehicles still in the flight: one whose agent logged no step for
    # longer than a stale state (killed, rebooted, landed early) leaves the formation's
    # edges until it logs again (the others "keep formation around the gap")
    present = in_flight(results, stamps, cc.n_uav)
    for t in np.flatnonzero(~present.all(axis=1)):
        keep = [e for e in range(len(topo.edges)) if present[t, topo.edges[e, 0]] and present[t, topo.edges[e, 1]]]
        rmse[t] = formation_rmse(np.nan_to_num(pos[t]), topo.offsets_m, topo.edges[keep]) if keep else 0.0
    # inter-vehicle collisions: pairs whose discs start touching (as the offline simulator counts)
    iv = 0
    touching = np.zeros((cc.n_uav, cc.n_uav), bool)
    for t in range(t_n):
        d = np.linalg.norm(pos[t, :, None] - pos[t, None, :], axis=-1)
        np.fill_diagonal(d, np.inf)
        now = d <= 2 * cfg.kin.vehicle_radius_m
        iv += int(np.sum(np.triu(now & ~touching, 1)))
        touching = now
    follower_hits = sum(1 for i, r in results.items() if r.role != LEADER
                        and any(c < 0 for c in r.log.clearance_m))
    clear = [c for c in lead.log.clearance_m[1:]] if lead.log.clearance_m else []
    summary = {
        "outcome": lead.outcome,
        "steps": lead.steps,
        "sim_time_s": lead.steps * cfg.kin.dt_s,
        "min_clearance_m": (min(clear) if clear else None),
        "max_rmse_m": float(np.max(rmse[50:])) if t_n > 50 else (float(np.max(rmse)) if t_n else None),
        "final_rmse_m": float(rmse[-1]) if t_n else None,
        "inter_vehicle_collisions": iv,
        "follower_obstacle_collisions": follower_hits,
        "landed": {str(i): r.landed for i, r in sorted(results.items())},
        "outcomes": {str(i): r.outcome for i, r in sorted(results.items())},
        "errors": {str(i): r.error for i, r in sorted(results.items()) if r.error},
        "drops": {str(i): r.drops for i, r in sorted(results.items()) if r.drops},
        "sync_timeouts": sum(r.sync_timeouts for r in results.values()),
        "link_stats": {str(i): r.link_stats for i, r in sorted(results.items())},
    }
    ticks = np.array([x for r in results.values() for x in r.tick_latency_us])
    bus_lat = np.array([x for r in results.values() for x in r.bus_latency_us])
    summary["tick_latency_us"] = ({"p50": float(np.percentile(ticks, 50)), "p99": float(np.percentile(ticks, 99)),
                                   "max": float(ticks.max()), "n": int(ticks.size)} if ticks.size else None)
    summary["bus_latency_us"] = ({"p50": float(np.percentile(bus_lat, 50)), "p99": float(np.percentile(bus_lat, 99)),
                                  "n": int(bus_lat.size)} if bus_lat.size else None)
    summary["fly_wall_s"] = lead.fly_wall_s
    summary["steps_per_s"] = (lead.steps / lead.fly_wall_s) if lead.fly_wall_s > 0 else None
    if summary["min_clearance_m"] is not None and math.isinf(summary["min_clearance_m"]):
        summary["min_clearance_m"] = None
    code = {v: k for k, v in OUTCOME_NAMES.items()}.get(lead.outcome, 0)
    tr = Trace()
    n = cc.n_uav
    index = {i: {st: k for k, st in enumerate(r.log.stamp_ms)} for i, r in results.items()}
    for t, s in enumerate(stamps):
        tr.pos.append(np.nan_to_num(pos[t])[None])
        cmd = np.zeros((n, 2))
        spd = np.zeros(n)
        for i, r in results.items():
            k = index[i].get(s)
            if k is not None and 1 <= i <= n:
                cmd[i - 1] = r.log.cmd[k]
                spd[i - 1] = r.log.speed_m_s[k]
        tr.cmd.append(cmd[None])
        tr.speed.append(spd[None])
        tr.rmse.append(np.array([rmse[t]]))
        tr.gains.append(np.array([lead.log.gains[t]]))
        tr.obstacles.append(np.zeros((1, 0, 2)))
    res = EpisodeResults([mission_name(mission)], np.array([code]), np.array([lead.steps]),
                         np.array([summary["min_clearance_m"] or np.inf]), trace=tr,
                         leader_path=pos[:, cc.leader_id - 1][:, None] if t_n else None)
    return summary, res


def mission_name(mission: Mission) -> str:
    return "flight"
