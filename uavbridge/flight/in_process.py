"""Deployment 1, the default: every agent of the formation in this process, one Zenoh session.

``run_swarm`` sets up in order (Zenoh bus, one MAVLink link per vehicle, the agents) and
tears down in reverse (``AsyncExitStack``); the agents fly under one ``TaskGroup`` (a
crash in one cancels the others, and every cancelled agent still lands in its
``finally``). ``stop`` (Ctrl-C / SIGTERM) ends the flight: every agent holds, lands and
disarms. :class:`InProcessSwarm` is this deployment inside ``uavbridge fly`` (log writers
per agent, the ``silence`` chaos action on the links this process owns).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from dataclasses import dataclass, field
from typing import Awaitable, Callable

from uavbridge.flight.chaos import ChaosEvent
from uavbridge.flight.monitor import StatusMonitor
from uavbridge.flight.state import Flight
from uavbridge.leader import LeaderController
from uavbridge.mavlink.link import MavlinkLink
from uavbridge.runtime.agents import Agent, AgentConfig, AgentResult
from uavbridge.runtime.bus import Bus, BusConfig
from uavbridge.runtime.cores import LEADER, Mission
from uavbridge.runtime.tlog import JsonlWriter, TlogWriter, attach_agent_log

log = logging.getLogger(__name__)

OpenLink = Callable[[int], Awaitable[object]]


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


class InProcessSwarm:
    """``uavbridge fly`` (without ``--processes``): :func:`run_swarm` on UDP links to the
    SITL, each link's .tlog and each agent's .jsonl written as it goes."""

    def __init__(self, flight: Flight):
        self.flight = flight
        self.agents: dict[int, Agent] = {}
        self.links: dict[int, MavlinkLink] = {}

    def chaos_actions(self) -> dict:
        return {"silence": self._silence}

    async def _silence(self, e: ChaosEvent) -> str:
        if self.flight.plan.lockstep:
            return await self._silence_steps(e)
        link = self.links.get(e.uav)
        if link is None:
            raise RuntimeError(f"the link of vehicle {e.uav} is not open")
        link.silence(float(e.arg_s))
        return f"link of vehicle {e.uav} silent for {e.arg_s:g} s"

    async def _silence_steps(self, e: ChaosEvent) -> str:
        """Lockstep: the SITL silences the vehicle's API link for the outage's steps from
        the event's step of the swarm clock (scheduled ahead: see ChaosDrill ``ahead``);
        the other agents here do not wait for its samples over those steps."""
        flight = self.flight
        clock = flight.clock
        if flight.gcs is None or clock.k0_ms is None:
            raise RuntimeError("no ground station or no swarm clock yet")
        dt_s = flight.plan.cfg.kin.dt_s
        n = max(1, int(round(float(e.arg_s) / dt_s)))
        first = clock.k0_ms // clock.dt_ms + e.step
        first_ms, end_ms = first * clock.dt_ms, (first + n) * clock.dt_ms
        others = [a for i, a in self.agents.items() if i != e.uav]
        for a in others:  # before the SITL may start it
            a.neighbour_outage(e.uav, first_ms, end_ms)
        res = await flight.gcs.lockstep_silence(e.uav, first, n)
        if res != "MAV_RESULT_ACCEPTED":
            for a in others:
                a.neighbour_outage(e.uav, 0, 0)
            raise RuntimeError(f"the SITL refused the silence of vehicle {e.uav} from step {first}: {res}")
        return f"link of vehicle {e.uav} silent for {n} steps from vehicle step {first} ({e.arg_s:g} s)"

    async def fly(self, urls: dict[int, str]) -> float:
        """Fly every agent here; vehicle i's link is ``urls[i]``. Returns the flight's wall
        time."""
        flight = self.flight
        plan = flight.plan
        out_dir = plan.out_dir

        async def open_link(i: int) -> MavlinkLink:
            w = flight.writers[f"tlog{i}"] = TlogWriter(out_dir / f"vehicle_{i}.tlog")
            link = await MavlinkLink.open(urls[i], target_system=i,
                                          signing_key=plan.signing_key, tap=w.tap)
            self.links[i] = link
            return link

        def on_agent(agent: Agent) -> None:
            i = agent.ac.uav_id
            self.agents[i] = agent
            w = flight.writers[f"jsonl{i}"] = JsonlWriter(out_dir / f"agent_{i}.jsonl")
            attach_agent_log(agent, w)

        async with Bus(plan.bus_cfg) as bus:
            flight.bus_drops = bus.drops
            flight.start_drill(bus, self.chaos_actions())
            res = await run_swarm(plan.mission, flight.acs, plan.controller, open_link, plan.bus_cfg, flight.stop,
                                  flight.monitor, bus=bus, on_agent=on_agent)
        if plan.lockstep and flight.gcs is not None:
            # every agent is gone: the SITL no longer waits for any (one still armed is
            # landed from the GCS port next)
            for i in self.agents:
                try:
                    await flight.gcs.lockstep_detach(i)
                except Exception as exc:  # noqa: BLE001 - the SITL's watchdog remains
                    log.warning("lockstep detach of vehicle %d: %s", i, exc)
        flight.results = res.results
        for i, r in flight.results.items():
            (out_dir / f"agent_{i}.json").write_text(json.dumps(r.to_json()))
        return res.wall_s

    def fallback_results(self) -> dict[int, AgentResult]:
        """Agents cut short (abort): what their state holds."""
        out = {}
        for i, a in self.agents.items():
            fly_wall = (a.last_tick_s - a.first_tick_s) if a.first_tick_s is not None else 0.0
            out[i] = AgentResult(i, a.role, "aborted" if a.outcome == "running" else a.outcome, a.steps, a.log,
                                 dict(a.drops), dict(getattr(a.link, "stats", {}) or {}), a.tick_latency_us,
                                 a.sync_timeouts, False, a.error, fly_wall, a.bus_latency_us[-2000:])
        return out
