"""`uavbridge agent --id N --role leader|follower --mavlink URL`: one onboard agent.

Runs on the vehicle's companion computer (or as one process of ``uavbridge fly
--processes``): its own MAVLink link, its own Zenoh session. Agents on separate machines
find each other through Zenoh endpoints (``--zenoh-connect tcp/HOST:7447`` to a
``uavbridge router`` (deploy/zenoh) or a peer) or a full ``--zenoh-config FILE``. SIGTERM / Ctrl-C lands.

Crash-safe logs: ``--tlog FILE`` records the MAVLink link in both directions, ``--jsonl
FILE`` the per-step rows and lifecycle events; both are appended one record per write
(an agent killed with SIGKILL leaves complete records; a restarted one appends).
``--signing-key FILE`` signs the MAVLink link (the vehicle must have the same key).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import signal
from pathlib import Path

from uavbridge.cli import args as A
from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.flight.plan import DEFAULT_SCENARIO
from uavbridge.mavlink.link import LinkError, MavlinkLink, parse_url
from uavbridge.mavlink.protocol import signing_key_from_flag
from uavbridge.runtime.agents import Agent, AgentConfig, AgentResult
from uavbridge.runtime.bus import Bus, BusConfig, BusError
from uavbridge.runtime.cores import LEADER, Mission
from uavbridge.runtime.tlog import JsonlWriter, TlogWriter, attach_agent_log

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", type=int, required=True, help="UAV id = MAVLink system id (1..N)")
    p.add_argument("--role", choices=("leader", "follower"), default=None,
                   help="checked against the mission's leader id (default: from the mission)")
    p.add_argument("--mavlink", required=True, metavar="URL",
                   help="udpin:127.0.0.1:14540 (listen on PX4 vehicle 1's API port; 14540+k for instance k), "
                        "udpout:HOST:PORT (connect out, e.g. to PX4's 14580+k) or tcp:HOST:PORT (ArduPilot SITL's "
                        "5760+10k)")
    A.add_scenario_arguments(p, DEFAULT_SCENARIO)
    A.add_controller_arguments(p)
    A.add_fault_arguments(p)
    A.add_swarm_arguments(p)
    p.add_argument("--lockstep", action="store_true", help="the SITL runs lockstep: wait for every neighbour each step")
    p.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh listen endpoint (repeatable; default tcp/127.0.0.1:0)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable), e.g. a `uavbridge router`")
    p.add_argument("--expected", default=None, metavar="IDS", help="comma-separated ids to wait for before offboard")
    p.add_argument("--result", metavar="FILE", help="write the agent's result (JSON) here")
    p.add_argument("--tlog", metavar="FILE", help="MAVLink log of this link, both directions (appended)")
    p.add_argument("--jsonl", metavar="FILE", help="per-step rows and events, one JSON line each (appended)")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key file (32 raw bytes, 64 hex digits or a passphrase)")
    A.add_airframe_argument(p)


def run(args: argparse.Namespace) -> int:
    cfg = A.config_with_airframe(Config(), args.airframe)
    sc = A.load_one_scenario(args.scenario)
    mission = Mission.from_scenario(sc, cfg)
    n = mission.consensus.n_uav
    if not 1 <= args.id <= n:
        raise UserError(f"--id {args.id}: the mission has UAVs 1..{n}")
    role = mission.role_of(args.id)
    if args.role is not None and args.role != role:
        raise UserError(f"--role {args.role}: UAV {args.id} is the mission's {role}")
    try:
        parse_url(args.mavlink)
    except ValueError as exc:
        raise UserError(f"--mavlink: {exc}") from None
    expected = ()
    if args.expected:
        try:
            expected = tuple(int(x) for x in args.expected.split(","))
        except ValueError:
            raise UserError("--expected: comma-separated integers") from None
    controller = None
    if role == LEADER:
        controller = A.make_onboard_controller(A.controller_name(args), args.k_att, args.k_rep, args.policy, cfg)
    ac = AgentConfig(args.id, mission, cfg, use_kf=not args.no_kf, faults=A.fault_config(args),
                     lockstep=args.lockstep, expected_ids=expected)
    # this session's {id} identity: the agent's UAV id
    bus_cfg = A.bus_config(args.zenoh_config, args.swarm or "default",
                           tuple(args.zenoh_listen or ("tcp/127.0.0.1:0",)), tuple(args.zenoh_connect),
                           identity=str(args.id))
    key = signing_key_from_flag(args.signing_key, "--signing-key") if args.signing_key else None
    with contextlib.ExitStack() as files:
        try:
            tlog = files.enter_context(TlogWriter(args.tlog)) if args.tlog else None
            jsonl = files.enter_context(JsonlWriter(args.jsonl)) if args.jsonl else None
        except OSError as exc:
            raise UserError(f"cannot write a log: {exc.filename}: {exc.strerror}") from None
        try:
            result = asyncio.run(fly_agent(ac, controller, bus_cfg, args.mavlink, key, tlog, jsonl))
        except BusError as exc:
            raise UserError(str(exc)) from None
    if args.result:
        Path(args.result).write_text(json.dumps(result.to_json()))
    log.info("uav %d: %s after %d steps, landed %s", args.id, result.outcome, result.steps, result.landed)
    if result.error:
        return 1
    return 0 if result.landed and (role != LEADER or result.outcome == "success") else 1


async def fly_agent(ac: AgentConfig, controller, bus_cfg: BusConfig, url: str, key: bytes | None = None,
                    tlog: TlogWriter | None = None, jsonl: JsonlWriter | None = None) -> AgentResult:
    """One agent on its own Zenoh session and MAVLink link ``url`` until it is done;
    SIGINT/SIGTERM make it land."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    async with Bus(bus_cfg) as bus:
        try:
            link = await MavlinkLink.open(url, target_system=ac.uav_id, signing_key=key,
                                          tap=tlog.tap if tlog is not None else None)
        except (OSError, LinkError, ValueError) as exc:
            raise UserError(f"--mavlink {url}: {exc}") from None
        agent = Agent(ac, link, bus, controller)
        if jsonl is not None:
            attach_agent_log(agent, jsonl)
        try:
            return await agent.run(stop)
        finally:
            await link.close()
