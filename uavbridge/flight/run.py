"""One flight: the SITL in its own process, the agents (in this process or one process
each) over real UDP MAVLink and Zenoh, the ground station on the GCS port; the summary
written in a ``finally`` whatever ends the flight."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time

from uavbridge.errors import UserError
from uavbridge.flight.chaos import SwarmClock
from uavbridge.flight.ground_station import GroundStation
from uavbridge.flight.in_process import InProcessSwarm
from uavbridge.flight.monitor import StatusMonitor
from uavbridge.flight.plan import FlightPlan
from uavbridge.flight.processes import ProcessSwarm
from uavbridge.flight.signals import Interrupts
from uavbridge.flight.sitl import sitl_command, sitl_process
from uavbridge.flight.state import Flight
from uavbridge.flight.summary import build_summary, cpu_s, minimal_summary
from uavbridge.mavlink.ports import free_port_plan
from uavbridge.runtime.agents import AgentConfig
from uavbridge.runtime.bus import BusError
from uavbridge.runtime.tlog import TlogRecorder

log = logging.getLogger(__name__)


def fly(plan: FlightPlan) -> dict:
    """Fly ``plan`` once; returns the summary (also written to LOG/summary.json).

    A Zenoh bus that cannot start is a :class:`UserError`; anything else that goes wrong
    is in the summary (``error``, ``errors``, ``outcome``). Ctrl-C/SIGTERM once lands the
    swarm (``stopped``), twice aborts (``aborted``)."""
    try:
        return asyncio.run(_fly(plan))
    except BusError as exc:
        raise UserError(str(exc)) from None


async def _fly(plan: FlightPlan) -> dict:
    cfg, mission, out_dir = plan.cfg, plan.mission, plan.out_dir
    t0 = time.monotonic()
    cpu0 = cpu_s()
    n = mission.consensus.n_uav
    stop = asyncio.Event()
    intr = Interrupts(stop).install()
    ids = tuple(range(1, n + 1))
    frame = {"origin": plan.origin} if plan.origin is not None else {}
    acs = [AgentConfig(i, mission, cfg, use_kf=plan.use_kf, faults=plan.faults, lockstep=plan.lockstep,
                       expected_ids=ids, **frame) for i in ids]
    monitor = StatusMonitor(mission, cfg, enabled=plan.status, realtime_speed=None if plan.lockstep else plan.speed)
    clock = SwarmClock(mission.consensus.leader_id, int(round(cfg.kin.dt_s * 1000)))
    flight = Flight(plan, acs, monitor, clock, stop, intr)
    error = None
    wall = 0.0
    try:
        sc_file = out_dir / "scenario.json"
        sc_file.write_text(json.dumps(plan.sc.to_json(), indent=1))
        ports_file = out_dir / "sitl_ports.json"
        async with contextlib.AsyncExitStack() as stack:
            if plan.target == "connect":
                # vehicles something else started: their links as given; a ground station
                # only where asked for (the port their GCS stream reaches)
                urls = {i: plan.connect[i - 1] for i in ids}
                if plan.gcs_port is not None:
                    try:
                        rec = await stack.enter_async_context(TlogRecorder(out_dir, plan.gcs_port))
                    except OSError as exc:
                        raise UserError(f"--gcs-port {plan.gcs_port}: {exc.strerror}") from None
                    flight.gcs = GroundStation(rec, plan.signing_key, ports_file)
            else:
                try:
                    ports = free_port_plan(plan.autopilot, n)
                except OSError as exc:
                    raise UserError(str(exc)) from None
                urls = {i: ports.agent_url(i) for i in ids}
                rec = await stack.enter_async_context(TlogRecorder(out_dir, ports.gcs_port))
                flight.gcs = GroundStation(rec, plan.signing_key, ports_file)
                await stack.enter_async_context(sitl_process(
                    sitl_command(str(sc_file), ports, plan.lockstep, plan.speed, ports_file, plan.signing_key_file,
                                 cfg.kin.airframe, plan.realistic_frames,
                                 None if plan.origin is None else f"{plan.origin.lat_deg},{plan.origin.lon_deg},"
                                                                  f"{plan.origin.alt_m}"),
                    out_dir / "sitl.log", ready_file=ports_file))
            if plan.processes:
                swarm = flight.deployment = ProcessSwarm(flight)
                wall = await swarm.fly(urls, sc_file)
            else:
                one = flight.deployment = InProcessSwarm(flight)
                wall = await one.fly(urls)
            if not intr.aborted and flight.gcs is not None:
                flight.gcs_landing = await flight.gcs.land_armed(list(ids))
    except asyncio.CancelledError:
        if not intr.aborted:
            raise
        log.warning("flight aborted")
    except Exception as exc:  # the summary below is written whatever happened
        error = f"{type(exc).__name__}: {exc}"
        log.error("flight failed: %s", error)
        if isinstance(exc, (UserError, BusError)):
            raise
    finally:
        if flight.drill is not None:
            flight.chaos_records = await _uncancelled(flight.drill.close(), [])
        for w in flight.writers.values():
            w.close()
        intr.remove()
        try:
            summary = build_summary(flight, t0, cpu0, wall, error)
        except Exception as exc:  # a summary bug must not cost the record of the flight
            log.exception("building the summary failed")
            summary = minimal_summary(flight, error or f"summary: {type(exc).__name__}: {exc}")
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True, default=str))
    return summary


async def _uncancelled(aw, default):
    try:
        return await aw
    except asyncio.CancelledError:
        return default
