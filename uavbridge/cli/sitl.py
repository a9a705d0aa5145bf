"""`uavbridge sitl` (also ``python -m sim_sitl``): run the bundled MAVLink SITL swarm.

Ports are the personality's own (:mod:`uavbridge.mavlink.endpoints`): PX4 instance k
(sysid k+1) streams to UDP 14540+k (14549 from k = 10 on; a stock MAVSDK program on
``udpin://0.0.0.0:14540`` sees the first vehicle), is bound to 14580+k (API) and 18570+k
(GCS); ArduPilot instance k streams to 14551+10k and serves TCP 5760+10k; both send to
the GCS port 14550 (QGroundControl, MAVProxy).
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
from uavbridge.cli import airframe_flag as A
from uavbridge.config import Config, ConfigError
from uavbridge.errors import UserError
from uavbridge.mavlink.endpoints import AUTO, PortPlanError
from uavbridge.mavlink.protocol import ARDUPILOT, PX4, signing_key_from_flag
from uavbridge.models.geodesy import DEFAULT_ORIGIN
from uavbridge.scenario import ScenarioError, resolve_one

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", default="several", help="built-in name or JSON file (default: several)")
    p.add_argument("-n", "--vehicles", type=int, default=6, help="number of vehicles (default 6)")
    p.add_argument("--autopilot", choices=(PX4, ARDUPILOT), default=PX4, help="personality (default px4)")
    A.add_airframe_argument(p)
    p.add_argument("--host", default="127.0.0.1", help="address to bind and send to (default 127.0.0.1)")
    p.add_argument("--api-port-base", type=int, default=AUTO, metavar="PORT",
                   help="API stream port of instance 0 (sysid 1); instance k: +k (PX4; 14549+ shared from k = 10) "
                        "or +10k (ArduPilot) (default: PX4 14540, ArduPilot 14551)")
    p.add_argument("--gcs-port", type=int, default=14550, help="GCS port every vehicle sends to; 0 = none (default 14550)")
    p.add_argument("--api-local-port-base", type=int, default=AUTO, metavar="PORT",
                   help="port instance 0's API socket is bound to, +k per instance; 0 = ephemeral "
                        "(default: PX4 14580, ArduPilot ephemeral)")
    p.add_argument("--gcs-local-port-base", type=int, default=AUTO, metavar="PORT",
                   help="port instance 0's GCS socket is bound to, +k per instance; 0 = ephemeral "
                        "(default: PX4 18570, ArduPilot ephemeral)")
    p.add_argument("--tcp-port-base", type=int, default=AUTO, metavar="PORT",
                   help="MAVLink TCP server of instance 0, +10k per instance; 0 = none "
                        "(default: ArduPilot 5760, PX4 none)")
    p.add_argument("--lockstep", action="store_true", help="lockstep clock (deterministic; see docs)")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second (default 1)")
    p.add_argument("--lockstep-grace", type=float, default=30.0, metavar="S",
                   help="lockstep watchdog: wall seconds a step may wait for an attached vehicle's answer before "
                        "that vehicle is detached and an error reported (default 30; a hung agent, not pacing)")
    p.add_argument("--lockstep-expect", type=int, default=0, metavar="N",
                   help="lockstep: vehicles 1..N are attached from power-on (the world waits for their agents' "
                        "first answers before its first step; default 0: attach with the first stamped setpoint)")
    p.add_argument("--home", default=",".join(str(x) for x in DEFAULT_ORIGIN), metavar="LAT,LON,ALT",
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
    p.add_argument("--ports-file", metavar="FILE", help="write every endpoint of every vehicle as JSON once up")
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
                          api_local_port_base=args.api_local_port_base or None,
                          gcs_local_port_base=args.gcs_local_port_base or None, tcp_port_base=args.tcp_port_base or None,
                          clock=LOCKSTEP if args.lockstep else REALTIME, speed=args.speed,
                          lockstep_grace_s=args.lockstep_grace, lockstep_expect=args.lockstep_expect, home_lat_deg=lat, home_lon_deg=lon,
                          home_alt_m=alt, signing_key=key, model=A.config_with_airframe(Config(), args.airframe),
                          separate_origins=args.separate_origins, stagger_boot=args.stagger_boot)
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
        try:
            Path(args.ports_file).write_text(json.dumps(ports_json(server)))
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


def ports_json(server: SitlServer) -> dict:
    """The plan (``uavbridge.mavlink.endpoints.PortPlan.to_json``) with the ports actually
    bound (ephemeral ones included): per vehicle ``sysid``, ``instance``, ``api_port`` (its
    API stream goes there), ``api_local_port``, ``gcs_port``, ``gcs_local_port``,
    ``tcp_port``, ``api_shared`` and ``agent_url`` (where its own agent connects)."""
    out = server.plan.to_json()
    tcp = {t.link.vehicle.sysid: t.port for t in server.tcp_servers}
    for row, (api, gcs) in zip(out["vehicles"], server.links):
        row["api_local_port"] = api.local_port
        row["gcs_local_port"] = gcs.local_port if gcs is not None else None
        row["tcp_port"] = tcp.get(row["sysid"])
        try:
            row["agent_url"] = server.plan.agent_url(row["sysid"])
        except PortPlanError:  # a shared API port and an ephemeral API socket: the one bound
            row["agent_url"] = f"udpout:{server.plan.host}:{api.local_port}"
    return out


async def _watch_parent(pid: int, stop, period_s: float = 0.5) -> None:
    """``stop()`` once this process was re-parented (its starter died, even by SIGKILL)."""
    while os.getppid() == pid:
        await asyncio.sleep(period_s)
    log.warning("parent process %d is gone: stopping the SITL", pid)
    stop()
