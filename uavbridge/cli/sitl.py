"""`uavbridge sitl` (also ``python -m sim_sitl``): run the bundled MAVLink SITL swarm.

Vehicle i (sysid i) sends to 127.0.0.1:<api-port-base + i> (connect an agent with
``udpin:127.0.0.1:14541``) and to the GCS port 14550 (QGroundControl, MAVProxy).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import os
import signal
import sys
from pathlib import Path

from sim_sitl.config import LOCKSTEP, REALTIME, SitlConfig
from sim_sitl.server import SitlServer
from uavbridge.config import ConfigError
from uavbridge.errors import UserError
from uavbridge.mavlink.protocol import ARDUPILOT, PX4, signing_key_from_flag
from uavbridge.scenario import ScenarioError, resolve_one

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="several", help="built-in name or JSON file (default: several)")
    p.add_argument("-n", "--vehicles", type=int, default=6, help="number of vehicles (default 6)")
    p.add_argument("--autopilot", choices=(PX4, ARDUPILOT), default=PX4, help="personality (default px4)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind and send to (default 127.0.0.1)")
    p.add_argument("--api-port-base", type=int, default=14540, help="vehicle i sends to this + i (default 14540)")
    p.add_argument("--gcs-port", type=int, default=14550, help="GCS port every vehicle sends to; 0 = none (default 14550)")
    p.add_argument("--lockstep", action="store_true", help="lockstep clock (deterministic; see docs)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second (default 1)")
    p.add_argument("--lockstep-grace", type=float, default=30.0, metavar="S",
                   help="lockstep watchdog: wall seconds a step may wait for an attached vehicle's answer before "
                        "that vehicle is detached and an error reported (default 30; a hung agent, not pacing)")
    p.add_argument("--lockstep-expect", type=int, default=0, metavar="N",
                   help="lockstep: vehicles 1..N are attached from power-on (the world waits for their agents' "
                        "first answers before its first step; default 0: attach with the first stamped setpoint)")
    p.add_argument("--home", default="47.397742,8.545594,488.0", metavar="LAT,LON,ALT",
                   help="geodetic position of the world's NED origin (default PX4 SITL's Zurich home)")
    frames = p.add_mutually_exclusive_group()
    frames.add_argument("--separate-origins", dest="separate_origins", action="store_true", default=True,
                        help="each vehicle's LOCAL_POSITION_NED about its own EKF origin, its spawn point, announced "
                             "by GPS_GLOBAL_ORIGIN (the default, as on a real swarm)")
    frames.add_argument("--shared-origin", dest="separate_origins", action="store_false",
                        help="every vehicle's LOCAL_POSITION_NED about the one --home origin")
    clocks = p.add_mutually_exclusive_group()
    clocks.add_argument("--stagger-boot", dest="stagger_boot", action="store_true", default=True,
                        help="each vehicle its own boot time: time_boot_ms differs per vehicle and restarts at a "
                             "reboot; SYSTEM_TIME carries the common simulated UTC (the default)")
    clocks.add_argument("--no-stagger-boot", dest="stagger_boot", action="store_false",
                        help="one clock: every vehicle's time_boot_ms is the simulated time")
    p.add_argument("--signing-key-file", metavar="FILE",
                   help="MAVLink 2 signing key (32 raw bytes, 64 hex digits or a passphrase)")
    p.add_argument("--stats-interval", type=float, default=0.0, metavar="S",
                   help="print a JSON stats line to stderr every S seconds (0 = only at exit)")
    p.add_argument("--duration", type=float, default=0.0, metavar="S", help="exit after S wall seconds (0 = run until Ctrl-C)")
    p.add_argument("--ports-file", metavar="FILE", help="write the vehicles' ports as JSON once up")
    p.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                   help="stop once process PID is no longer this one's parent "
                        "(uavbridge fly passes its own: a killed fly leaves no orphan SITL)")


def config_from_args(args: argparse.Namespace) -> SitlConfig:
    try:
        lat, lon, alt = (float(x) for x in args.home.split(","))
    except ValueError:
        raise UserError(f"--home: expected LAT,LON,ALT, got {args.home!r}") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise UserError("--home: latitude/longitude out of range")
    key = signing_key_from_flag(args.signing_key_file, "--signing-key-file") if args.signing_key_file else None
    try:
        return SitlConfig(n_vehicles=args.vehicles, autopilot=args.autopilot, host=args.host,
                          api_port_base=args.api_port_base, gcs_port=args.gcs_port or None,
                          clock=LOCKSTEP if args.lockstep else REALTIME, speed=args.speed,
                          lockstep_grace_s=args.lockstep_grace, lockstep_expect=args.lockstep_expect, home_lat_deg=lat, home_lon_deg=lon,
                          home_alt_m=alt, signing_key=key, separate_origins=args.separate_origins,
                          stagger_boot=args.stagger_boot)
    except ConfigError as exc:
        raise UserError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    try:
        scenario = resolve_one(args.scenario, "the SITL")
    except ScenarioError as exc:
        raise UserError(str(exc)) from None
    try:
        return asyncio.run(_serve(cfg, scenario, args))
    except OSError as exc:
        raise UserError(f"cannot open a SITL socket: {exc.strerror or exc}") from None


async def _serve(cfg: SitlConfig, scenario, args: argparse.Namespace) -> int:
    server = SitlServer(cfg, scenario)
    await server.start()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, server.stop)
        except (NotImplementedError, RuntimeError):
            pass
    if args.ports_file:
        ports = {"vehicles": [{"sysid": v.sysid, "api_port": server.api_port(v.sysid),
                               "api_local_port": api.local_port,
                               "gcs_local_port": gcs.local_port if gcs else None}
                              for v, (api, gcs) in zip(server.vehicles, server.links)],
                 "gcs_port": cfg.gcs_port}
        try:
            Path(args.ports_file).write_text(json.dumps(ports))
        except OSError as exc:
            await server.close()
            raise UserError(f"--ports-file: cannot write {args.ports_file}: {exc.strerror or exc}") from None
    tasks = []
    if args.stats_interval > 0:
        async def stats_loop() -> None:
            while True:
                await asyncio.sleep(args.stats_interval)
                print("sitl stats " + json.dumps(server.stats(), sort_keys=True), file=sys.stderr, flush=True)
        tasks.append(asyncio.create_task(stats_loop()))
    if args.parent_pid is not None:
        tasks.append(asyncio.create_task(_watch_parent(args.parent_pid, server.stop)))
    if args.duration > 0:
        loop.call_later(args.duration, server.stop)
    try:
        await server.run()
    finally:
        for t in tasks:
            t.cancel()
        print("sitl stats " + json.dumps(server.stats(), sort_keys=True), file=sys.stderr, flush=True)
    return 0


async def _watch_parent(pid: int, stop, period_s: float = 0.5) -> None:
    """``stop()`` once this process was re-parented (its starter died, even by SIGKILL)."""
    while os.getppid() == pid:
        await asyncio.sleep(period_s)
    log.warning("parent process %d is gone: stopping the SITL", pid)
    stop()
