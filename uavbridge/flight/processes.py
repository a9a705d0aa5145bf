"""Deployment 2, ``--processes``: one ``uavbridge agent`` process per vehicle, each with
its own MAVLink link and Zenoh session (a mesh over loopback TCP); this process only
watches the bus. The ``kill``/``restart`` chaos actions act on these processes; an agent
that leaves no result (killed) has its log recovered from its ``agent_<i>.jsonl``."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

from uavbridge.config import UNICYCLE
from uavbridge.flight.chaos import ChaosEvent
from uavbridge.flight.logs import log_from_jsonl
from uavbridge.flight.sitl import terminate
from uavbridge.flight.state import Flight
from uavbridge.mavlink.ports import free_tcp_port
from uavbridge.runtime.agents import AgentConfig, AgentResult, FlightLog
from uavbridge.runtime.bus import Bus
from uavbridge.runtime.cores import LEADER

log = logging.getLogger(__name__)

#: after a stop (Ctrl-C / SIGTERM to each agent), how long the agents have to land
STOP_LAND_TIMEOUT_S = 90.0


def agent_argv(flight: Flight, ac: AgentConfig, url: str, sc_file: Path, hub: int, agent_ports: list[int],
               k: int) -> list[str]:
    """The `uavbridge agent` command of agent ``ac`` (the ``k``-th started)."""
    plan = flight.plan
    out_dir = plan.out_dir
    i = ac.uav_id
    cmd = [sys.executable, "-m", "uavbridge", "agent", "--id", str(i), "--role", ac.role,
           "--mavlink", url, "--scenario", str(sc_file),
           "--swarm", plan.bus_cfg.swarm, "--result", str(out_dir / f"agent_{i}.json"),
           "--tlog", str(out_dir / f"vehicle_{i}.tlog"), "--jsonl", str(out_dir / f"agent_{i}.jsonl"),
           "--expected", ",".join(str(a.uav_id) for a in flight.acs),
           "--zenoh-listen", f"tcp/127.0.0.1:{agent_ports[k]}",
           "--zenoh-connect", f"tcp/127.0.0.1:{hub}", *ac.faults.to_argv()]
    for p in agent_ports[:k]:  # a mesh: each agent dials the ones started before it
        cmd += ["--zenoh-connect", f"tcp/127.0.0.1:{p}"]
    if plan.lockstep:
        cmd.append("--lockstep")
    if not ac.use_kf:
        cmd.append("--no-kf")
    if ac.role == LEADER:
        cmd += plan.controller_spec.to_argv()
    if plan.bus_cfg.zenoh_config_file:
        cmd += ["--zenoh-config", str(plan.bus_cfg.zenoh_config_file)]
    if plan.signing_key_file:
        cmd += ["--signing-key", plan.signing_key_file]
    if plan.cfg.kin.airframe != UNICYCLE:  # the setpoint mapping of the vehicle's airframe
        cmd += ["--airframe", plan.cfg.kin.airframe]
    o = ac.origin
    cmd += ["--origin", f"{o.lat_deg!r},{o.lon_deg!r},{o.alt_m!r}", "--epoch-ms", str(ac.epoch_unix_ms)]
    return cmd


async def _quiet(aw) -> None:
    """A lockstep attachment command: a failure is logged (the SITL's watchdog remains)."""
    try:
        await aw
    except Exception as exc:  # noqa: BLE001
        log.warning("lockstep attachment command: %s", exc)


def signame(sig: int) -> str:
    try:
        return signal.Signals(sig).name
    except ValueError:
        return f"signal {sig}"


class ProcessSwarm:
    """The agent processes of one flight: started, watched, stopped, killed/restarted by
    the drill, and their results read back."""

    def __init__(self, flight: Flight):
        self.flight = flight
        self.procs: dict[int, asyncio.subprocess.Process] = {}
        self.argv: dict[int, list[str]] = {}
        self.exits: dict[int, list[int]] = {}  # every exit code of each agent process
        self.restarted: set[int] = set()
        self._detached: set[int] = set()  # pids whose vehicle a kill already detached (lockstep)
        self._bg: list[asyncio.Future] = []

    def chaos_actions(self) -> dict:
        return {"kill": self._kill, "restart": self._restart}

    async def _kill(self, e: ChaosEvent) -> str:
        p = self.procs.get(e.uav)
        if p is None or p.returncode is not None:
            raise RuntimeError(f"agent {e.uav} is not running")
        gcs = self.flight.gcs
        if not (self.flight.plan.lockstep and gcs is not None):
            p.kill()
            return f"SIGKILL agent {e.uav} (pid {p.pid})"
        # lockstep: the world holds at the event's step (ChaosDrill hold): the agent goes
        # and its vehicle is detached before that step's telemetry
        self._detached.add(p.pid)
        p.kill()
        await p.wait()
        res = await gcs.lockstep_detach(e.uav)
        return f"SIGKILL agent {e.uav} (pid {p.pid}); vehicle detached: {res}"

    async def _restart(self, e: ChaosEvent) -> str:
        old = self.procs.get(e.uav)
        if old is not None and old.returncode is None:
            await asyncio.wait_for(old.wait(), 10.0)
        if self.flight.plan.lockstep and self.flight.gcs is not None:
            await _quiet(self.flight.gcs.lockstep_expect(e.uav))  # the world waits for the new agent
        p = await self._spawn(e.uav)
        self.restarted.add(e.uav)
        return f"agent {e.uav} started again (pid {p.pid})"

    async def _spawn(self, i: int) -> asyncio.subprocess.Process:
        with open(self.flight.plan.out_dir / f"agent_{i}.log", "ab") as errf:
            p = await asyncio.create_subprocess_exec(*self.argv[i], stdout=errf, stderr=errf, stdin=subprocess.DEVNULL)
        self.procs[i] = p
        return p

    def kill_all(self) -> None:
        for p in self.procs.values():
            with contextlib.suppress(ProcessLookupError):
                if p.returncode is None:
                    p.kill()

    async def fly(self, urls: dict[int, str], sc_file: Path) -> float:
        """Start every agent (vehicle i's MAVLink link ``urls[i]``, the mission in ``sc_file``),
        wait for all to exit; returns the wall time."""
        flight = self.flight
        plan = flight.plan
        t0 = time.monotonic()
        hub = free_tcp_port()
        agent_ports = [free_tcp_port() for _ in flight.acs]
        bus_cfg = replace(plan.bus_cfg, listen=(f"tcp/127.0.0.1:{hub}",))
        flight.intr.on_abort.append(self.kill_all)
        async with Bus(bus_cfg) as bus:
            flight.bus_drops = bus.drops
            bus.add_state_listener(flight.monitor.on_sample)
            flight.start_drill(bus, self.chaos_actions())
            try:
                for k, ac in enumerate(flight.acs):
                    # the argv is kept: a --chaos restart starts the agent again with it
                    self.argv[ac.uav_id] = agent_argv(flight, ac, urls[ac.uav_id], sc_file, hub, agent_ports, k)
                    await self._spawn(ac.uav_id)
                await self._watch()
            finally:
                for p in self.procs.values():
                    await terminate(p, 30.0)
                flight.monitor.close()
        flight.results = self.read_results()
        return time.monotonic() - t0

    async def _watch(self) -> None:
        """Until every agent exited (and no restart is under way); a stop SIGTERMs each
        (it lands), and kills those not down within :data:`STOP_LAND_TIMEOUT_S`."""
        flight = self.flight
        stop_sent = None
        seen_exit: dict[int, int] = {}
        while True:
            for i, p in self.procs.items():
                if p.returncode is not None and seen_exit.get(i) != p.pid:
                    seen_exit[i] = p.pid
                    self.exits.setdefault(i, []).append(p.returncode)
                    if flight.clock.k0_ms is None and not flight.stop.is_set():
                        # the others wait (lockstep: without a wall-clock limit) for every
                        # agent to start: one gone before the flight began ends the flight
                        log.error("agent %d exited (code %s) before the flight started: stopping the swarm", i,
                                  p.returncode)
                        flight.stop.set()
                    if flight.plan.lockstep and flight.gcs is not None and p.pid not in self._detached:
                        # the SITL stops waiting for a vehicle whose agent is gone
                        self._bg.append(asyncio.ensure_future(_quiet(flight.gcs.lockstep_detach(i))))
            running = [i for i, p in self.procs.items() if p.returncode is None]
            if not running and not (flight.drill is not None and flight.drill.restart_in_flight):
                break  # (a restart not reached yet never will be: nobody publishes)
            if flight.stop.is_set() and stop_sent is None:
                stop_sent = time.monotonic()
                for i in running:  # each agent lands on SIGTERM
                    with contextlib.suppress(ProcessLookupError):
                        self.procs[i].send_signal(signal.SIGTERM)
                if flight.drill is not None:
                    flight.drill.pending.clear()
            if stop_sent is not None and time.monotonic() - stop_sent > STOP_LAND_TIMEOUT_S:
                log.error("agents did not land within %.0f s of the stop: killing them", STOP_LAND_TIMEOUT_S)
                self.kill_all()
            await asyncio.sleep(0.05)

    def read_results(self) -> dict[int, AgentResult]:
        """Each agent's agent_<i>.json; for one that left none (killed) or was restarted,
        its log rebuilt from its agent_<i>.jsonl."""
        out_dir = self.flight.plan.out_dir
        results = {}
        for ac in self.flight.acs:
            i = ac.uav_id
            f = out_dir / f"agent_{i}.json"
            codes = self.exits.get(i) or ([self.procs[i].returncode] if i in self.procs else [])
            crashed = [c for c in codes if c is not None and c < 0]
            try:
                r = AgentResult.from_json(json.loads(f.read_text()))
            except (OSError, ValueError, KeyError) as exc:
                why = (f"killed by {signame(-crashed[-1])}" if crashed else
                       f"exit code {codes[-1]}" if codes else "never started")
                r = AgentResult(i, ac.role, "no_result", 0, FlightLog(), {}, {}, [], 0, False,
                                f"agent process left no result ({why}; {exc.__class__.__name__})")
            if crashed and r.error is None:
                r.error = f"agent process killed by {signame(-crashed[0])}" + \
                    (" and restarted" if i in self.restarted else "")
            if not r.log.stamp_ms or i in self.restarted:
                lg, last_step = log_from_jsonl(out_dir / f"agent_{i}.jsonl")
                if lg.stamp_ms:
                    r.log = lg
                    r.steps = max(r.steps, last_step)
            results[i] = r
        return results

    def fallback_results(self) -> dict[int, AgentResult]:
        return self.read_results() if self.procs else {}
