"""`uavbridge fly --sitl`: the SITL vehicles in their own process, the agents over real UDP
MAVLink and Zenoh, the whole flight (heartbeats, arm, takeoff, offboard, formation flight
to the goal, land, disarm); exit 0 when the leader reached the goal and every vehicle
landed. Arguments -> :class:`FlightPlan` -> :func:`uavbridge.flight.fly` -> the summary.

``--sitl`` (the default) selects the bundled SITL, started and stopped by this command.
``--connect URL[,URL...]`` flies vehicles something else started (a PX4 or ArduPilot SITL
swarm, ``uavbridge sitl`` on its own, real vehicles): the same agents, arming and mode logic
per autopilot (from each vehicle's HEARTBEAT), logs and summary, in real time; no SITL.

Without flags: the built-in ``symmetric-trap`` in lockstep with the shipped policy (or
apf-escape while no policy ships). Outputs (``--log DIR``, default
``flight-logs/<UTC time>``), written so that nothing is lost when the flight fails, an
agent crashes or the flight is interrupted:

* ``vehicle_<i>.tlog`` — agent i's MAVLink link, both directions (telemetry in, setpoints
  and commands out), one record per message, each written (``os.write``) as it passes;
* ``gcs.tlog`` — the ground-station stream of every vehicle, and what this process sends
  from the GCS port (``--chaos`` reboots, the final landing);
* ``agent_<i>.jsonl`` — agent i's per-step rows and lifecycle events, one line each;
* ``summary.json`` — written in a ``finally``: also after a failure, an agent crash, or
  Ctrl-C/SIGTERM (once: every vehicle lands, ``"stopped": true``; twice: abort now,
  ``"aborted": true``); ``agent_<i>.json`` (results), ``sitl.log``, the flight PNG.

``--signing-key FILE`` signs every MAVLink link (SITL, agents, the GCS port): unsigned
and replayed messages are rejected and counted by the vehicles. ``--chaos EVENTS`` runs
a fault drill on the swarm clock (see :func:`uavbridge.flight.chaos.parse_chaos`). At
the end, every vehicle still armed (an agent that was killed and not restarted, a vehicle whose agent gave up)
is landed from the GCS port (MAV_CMD_NAV_LAND, then wait for disarm).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from uavbridge.cli import args as A
from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.flight import (DEFAULT_SCENARIO, ControllerSpec, FlightPlan, fly, fresh_swarm_name, plan_flight,
                              print_summary, succeeded)
from uavbridge.flight.plan import AUTOPILOTS, with_vehicles


def add_arguments(p: argparse.ArgumentParser) -> None:
    target = p.add_mutually_exclusive_group()
    target.add_argument("--sitl", action="store_true",
                        help="target: the bundled SITL (sim_sitl, started and stopped by this command); the default")
    target.add_argument("--connect", metavar="URL[,URL...]", default=None,
                        help="target: vehicles something else started (a PX4 or ArduPilot SITL swarm, `uavbridge sitl`, "
                             "real vehicles): one MAVLink URL per vehicle in system-id order, e.g. "
                             "udpin:127.0.0.1:14540,udpin:127.0.0.1:14541 (PX4 API ports) or tcp:127.0.0.1:5760 "
                             "(ArduPilot), or the ports file of `uavbridge sitl --ports-file`; real time (--lockstep: the far end "
                             "runs `uavbridge sitl --lockstep --lockstep-expect N`); no SITL is started")
    p.add_argument("--goal-from-mission", action="store_true",
                   help="with --connect: the goal is the last NAV_WAYPOINT of the mission a ground station uploaded "
                        "to the leader's vehicle (downloaded before the flight, latitude/longitude put into the "
                        "mission frame about --origin); refused with one line when there is none")
    p.add_argument("--gcs-port", type=int, default=None, metavar="PORT",
                   help="with --connect: listen as the swarm's ground station on this UDP port (e.g. 14550) to land "
                        "any vehicle still armed at the end; default none")
    A.add_scenario_arguments(p, DEFAULT_SCENARIO)
    A.add_controller_arguments(p)
    A.add_fault_arguments(p)
    A.add_swarm_arguments(p)
    p.add_argument("--lockstep", action="store_true", help="lockstep clock: deterministic, as fast as the agents (the default)")
    p.add_argument("--speed", type=float, default=None, metavar="X",
                   help="real time x X (without --lockstep); with --lockstep, the speed of takeoff/landing")
    p.add_argument("--vehicles", type=int, default=None, metavar="N",
                   help="fly the scenario with N vehicles (2..250): a wedge, leader 1 at its apex, every follower "
                        "observing it, follower edges chained 2-3-..-N (default: the scenario's own formation). Measured "
                        "offline (`uavbridge eval -s several --vehicles N`): the shipped td3-apf leader arrives with "
                        "12, 24 and 48, no contact (README)")
    p.add_argument("--plot", metavar="FILE", help="flight PNG (default LOG/flight.png)")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG")
    p.add_argument("--log", metavar="DIR", help="output folder (default flight-logs/<UTC time>)")
    p.add_argument("--processes", action="store_true", help="one agent per process (`uavbridge agent`), each with its own Zenoh session")
    p.add_argument("--autopilot", choices=AUTOPILOTS, default="px4", help="SITL personality (default px4)")
    A.add_airframe_argument(p)
    p.add_argument("--no-status", action="store_true", help="no live status line")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line on stdout")
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key file (32 raw bytes, 64 hex digits or a passphrase) for every link")
    A.add_origin_argument(p)
    p.add_argument("--realistic-frames", action="store_true",
                   help="the SITL gives each vehicle its own EKF origin (its spawn point) and boot clock, as on a real "
                        "swarm; the agents convert to the mission frame and swarm clock (default: one shared origin "
                        "and clock, bit-exact with the offline simulator; measured difference: docs/models.md)")
    p.add_argument("--chaos", metavar="EVENTS", default=None,
                   help="fault drill, comma-separated ACTION:UAV@STEP[:ARG]: kill:3@80, restart:3@130 "
                        "(--processes), silence:2@100:2.0 (one process), reboot:4@120; STEP = controlled-flight step")


def free_starts_or_exit(sc, cfg: Config):
    """``sc`` spawned in free space (:func:`uavbridge.spawn.free_starts`), each moved start
    slot reported on stderr; overlapping explicit starts are a one-line UserError."""
    from uavbridge.scenario import ScenarioError
    from uavbridge.spawn import free_starts, moved_line
    try:
        sc, moved = free_starts(sc, cfg)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None
    if moved:
        print(moved_line(sc.name, moved, most=len(moved)), file=sys.stderr)
    return sc


def plan_from_args(args: argparse.Namespace) -> FlightPlan:
    """The flight of `uavbridge fly` ARGS, every flag checked (a bad one: UserError)."""
    cfg = A.config_with_airframe(Config(), args.airframe)
    sc = with_vehicles(A.load_one_scenario(args.scenario), args.vehicles)
    urls = connect_urls(args.connect) if args.connect is not None else ()
    origin = A.origin_from_args(args)
    if args.goal_from_mission:
        sc = goal_from_leader_mission(sc, cfg, urls, origin, args.signing_key)
    sc = free_starts_or_exit(sc, cfg)
    faults = A.fault_config(args)
    name = A.controller_name(args)
    # built now: a bad policy is refused before anything starts
    controller = A.make_onboard_controller(name, args.k_att, args.k_rep, args.policy, cfg)
    bus_cfg = A.bus_config(args.zenoh_config, args.swarm or fresh_swarm_name(), identity="monitor" if args.processes else None)
    return plan_flight(sc, controller, ControllerSpec(name, args.policy, args.k_att, args.k_rep), cfg=cfg,
                       faults=faults, use_kf=not args.no_kf, lockstep=args.lockstep, speed=args.speed,
                       log_dir=args.log, processes=args.processes, autopilot=args.autopilot,
                       status=not args.no_status, plot=False if args.no_plot else (args.plot or True),
                       signing_key_file=args.signing_key, chaos=args.chaos, bus_cfg=bus_cfg,
                       target="connect" if args.connect is not None else "sitl",
                       connect=urls, gcs_port=args.gcs_port, origin=origin,
                       realistic_frames=args.realistic_frames)


def goal_from_leader_mission(sc, cfg: Config, urls: tuple[str, ...], origin, signing_key_file: str | None):
    """``--goal-from-mission``: ``sc`` flying to the last NAV_WAYPOINT of the leader
    vehicle's mission (:mod:`uavbridge.flight.mission_goal`)."""
    from uavbridge.flight.mission_goal import goal_from_mission
    from uavbridge.flight.plan import check_connect_urls
    from uavbridge.mavlink.protocol import signing_key_from_flag
    if not urls:
        raise UserError("--goal-from-mission needs --connect: a SITL this command starts has no mission yet (start "
                        "`uavbridge sitl`, upload the mission to the leader's vehicle, then fly --connect)")
    leader = sc.consensus(cfg.consensus).leader_id
    urls = check_connect_urls(urls, sc.consensus(cfg.consensus).n_uav)
    key = signing_key_from_flag(signing_key_file, "--signing-key") if signing_key_file else None
    new = goal_from_mission(sc, urls[leader - 1], leader, origin, key)
    print(f"--goal-from-mission: goal {new.goal_m[0]:.1f}, {new.goal_m[1]:.1f} m (vehicle {leader}'s last "
          f"NAV_WAYPOINT)", file=sys.stderr)
    return new


def connect_urls(spec: str) -> tuple[str, ...]:
    """``--connect``: comma-separated MAVLink URLs, or the JSON ports file a SITL wrote
    (``uavbridge sitl --ports-file``): each vehicle's API stream, in system-id order."""
    path = Path(spec)
    if not spec.endswith(".json") and not path.is_file():
        return tuple(spec.split(","))
    try:
        doc = json.loads(path.read_text())
        host = doc.get("host", "127.0.0.1")
        # agent_url: where the vehicle's own agent connects (PX4 instances >= 10 share the
        # API port: their agents connect out to the vehicle's bound socket)
        by_id = {int(v["sysid"]): str(v.get("agent_url") or f"udpin:{host}:{int(v['api_port'])}")
                 for v in doc["vehicles"]}
    except OSError as exc:
        raise UserError(f"--connect {spec}: {exc.strerror or exc}") from None
    except (ValueError, KeyError, TypeError, AttributeError):
        raise UserError(f"--connect {spec}: not a SITL ports file (a JSON object with vehicles[].sysid/api_port)") from None
    return tuple(by_id.get(i, "") for i in range(1, max(by_id, default=0) + 1))


def run(args: argparse.Namespace) -> int:
    summary = fly(plan_from_args(args))
    print_summary(summary, sys.stderr)
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    if summary.get("aborted"):
        return 130
    return 0 if succeeded(summary) else 1
