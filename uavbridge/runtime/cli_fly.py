"""`uavbridge fly --sitl`: the SITL vehicles in their own process, the agents over real UDP
MAVLink and Zenoh, the whole flight (heartbeats, arm, takeoff, offboard, formation flight
to the goal, land, disarm); exit 0 when the leader reached the goal and every vehicle
landed.

Without flags: the built-in ``symmetric-trap`` in lockstep with the shipped policy (or
apf-escape while no policy ships). Outputs (``--log DIR``, default
``flight-logs/<UTC time>``): ``vehicle_<i>.tlog`` (the GCS stream, mavlogdump-readable),
``summary.json``, ``agent_<i>.json`` (per-step logs) and the flight PNG (``--plot FILE``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.mavlink import ports
from uavbridge.runtime import cli_common as cc
from uavbridge.runtime.agents import AgentConfig, AgentResult, FlightLog, Mission
from uavbridge.runtime.bus import Bus, BusError
from uavbridge.runtime.swarm import StatusMonitor, flight_summary, run_swarm
from uavbridge.runtime.tlog import TlogRecorder

log = logging.getLogger(__name__)

DEFAULT_SCENARIO = "symmetric-trap"
LOCKSTEP_FREE_SPEED = 20.0  # lockstep: sim speed while no vehicle is under setpoint control


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sitl", action="store_true", help="fly the bundled SITL (the only target so far; implied)")
    cc.add_mission_arguments(p, DEFAULT_SCENARIO)
    p.add_argument("--lockstep", action="store_true", help="lockstep clock: deterministic, as fast as the agents (the default)")
    p.add_argument("--speed", type=float, default=None, metavar="X",
                   help="real time x X (without --lockstep); with --lockstep, the speed of takeoff/landing")
    p.add_argument("--plot", metavar="FILE", help="flight PNG (default LOG/flight.png)")
    p.add_argument("--no-plot", action="store_true", help="skip the PNG")
    p.add_argument("--log", metavar="DIR", help="output folder (default flight-logs/<UTC time>)")
    p.add_argument("--processes", action="store_true", help="one agent per process (`uavbridge agent`), each with its own Zenoh session")
    p.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4", help="SITL personality (default px4)")
    p.add_argument("--no-status", action="store_true", help="no live status line")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON line on stdout")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_block(n: int) -> int:
    """A base B such that UDP ports B+1..B+n are free on 127.0.0.1."""
    try:
        return ports.free_port_block(n)
    except OSError as exc:
        raise UserError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    summary = execute(args)
    ok = summary["outcome"] == "success" and all(summary["landed"].values()) and not summary["errors"]
    _print_summary(summary, sys.stderr)
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    return 0 if ok else 1


def parse(flags: list[str]) -> argparse.Namespace:
    """The arguments of `uavbridge fly FLAGS...` (benchmarks and tests fly through this)."""
    from uavbridge.cli import _Parser

    p = _Parser(prog="uavbridge fly")
    add_arguments(p)
    return p.parse_args(flags)


def execute(args: argparse.Namespace) -> dict:
    """Fly once; returns the summary (also written to LOG/summary.json)."""
    cfg = Config()
    sc = cc.load_one_scenario(args.scenario)
    faults = cc.fault_config(args)
    name = cc.resolve_controller_name(args)
    controller = cc.build_controller(name, args, cfg, sc)  # checks the policy before anything starts
    if args.speed is not None and not (0 < args.speed <= 1000):
        raise UserError("--speed must be in (0, 1000]")
    lockstep = args.lockstep or args.speed is None
    out_dir = Path(args.log) if args.log else Path("flight-logs") / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--log {out_dir}: {exc.strerror}") from None
    swarm = args.swarm or f"fly{os.getpid()}x{random.randrange(1 << 30)}"
    bus_cfg = cc.bus_config(args, swarm)
    mission = Mission.from_scenario(sc, cfg)
    try:
        summary = asyncio.run(_fly(args, cfg, sc, mission, controller, name, faults, lockstep, out_dir, bus_cfg))
    except BusError as exc:
        raise UserError(str(exc)) from None
    return summary


def _print_summary(s: dict, f) -> None:
    def num(x, unit="m"):
        return "-" if x is None else f"{x:.1f} {unit}"

    f.write(f"flight: {s['outcome']} after {s['steps']} steps ({s['sim_time_s']:.1f} s simulated, "
            f"{s['wall_s']:.1f} s wall), controller {s['controller']}\n"
            f"  min clearance {num(s['min_clearance_m'])}, max RMSE {num(s['max_rmse_m'])}, "
            f"final RMSE {num(s['final_rmse_m'])}, inter-vehicle collisions {s['inter_vehicle_collisions']}, "
            f"follower obstacle collisions {s['follower_obstacle_collisions']}\n"
            f"  landed {sum(s['landed'].values())}/{len(s['landed'])}; logs in {s['log_dir']}\n")
    for i, e in s["errors"].items():
        f.write(f"  uav {i}: {e}\n")
    f.flush()


def _cpu_s() -> float:
    """CPU seconds of this process and its waited-for children (the SITL, agent processes)."""
    import resource

    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def sitl_command(sc_spec: str, n: int, base: int, gcs_port: int, lockstep: bool, speed: float,
                 autopilot: str, ports_file: Path) -> list[str]:
    cmd = [sys.executable, "-m", "sim_sitl", "--scenario", sc_spec, "-n", str(n), "--api-port-base", str(base),
           "--gcs-port", str(gcs_port), "--speed", str(speed), "--autopilot", autopilot,
           "--ports-file", str(ports_file)]
    return cmd + (["--lockstep"] if lockstep else [])


@contextlib.asynccontextmanager
async def sitl_process(cmd: list[str], log_path: Path):
    """The SITL as a child process; SIGTERM (then SIGKILL) on the way out."""
    with open(log_path, "ab") as errf:
        proc = await asyncio.create_subprocess_exec(*cmd, stdout=errf, stderr=errf, stdin=subprocess.DEVNULL)
        try:
            yield proc
        finally:
            await _terminate(proc)


async def _terminate(proc, timeout_s: float = 5.0) -> None:
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(proc.wait(), timeout_s)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()


def _install_signals(stop: asyncio.Event) -> list[int]:
    loop = asyncio.get_running_loop()
    installed = []
    main = asyncio.current_task()
    hits = {"n": 0}

    def handler() -> None:
        hits["n"] += 1
        if hits["n"] == 1:
            log.warning("interrupted: landing the swarm (again to abort)")
            stop.set()
        elif main is not None:
            main.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, handler)
            installed.append(sig)
    return installed


async def _fly(args, cfg: Config, sc, mission: Mission, controller, name: str, faults, lockstep: bool,
               out_dir: Path, bus_cfg) -> dict:
    t0 = time.monotonic()
    cpu0 = _cpu_s()
    n = mission.consensus.n_uav
    stop = asyncio.Event()
    sigs = _install_signals(stop)
    speed = args.speed if args.speed is not None else (LOCKSTEP_FREE_SPEED if lockstep else 1.0)
    base = free_port_block(n)
    gcs_port = free_port()
    ids = tuple(range(1, n + 1))
    acs = [AgentConfig(i, mission, cfg, use_kf=not args.no_kf, faults=faults, lockstep=lockstep, expected_ids=ids)
           for i in ids]
    monitor = StatusMonitor(mission, cfg, enabled=not args.no_status)
    sc_file = out_dir / "scenario.json"
    sc_file.write_text(json.dumps(sc.to_json(), indent=1))
    try:
        async with contextlib.AsyncExitStack() as stack:
            rec = await stack.enter_async_context(TlogRecorder(out_dir, gcs_port))
            ports_file = out_dir / "sitl_ports.json"
            await stack.enter_async_context(sitl_process(
                sitl_command(str(sc_file), n, base, gcs_port, lockstep, speed, args.autopilot, ports_file),
                out_dir / "sitl.log"))
            if args.processes:
                results, wall = await _fly_processes(args, mission, acs, name, base, out_dir, bus_cfg, stop, monitor,
                                                     lockstep, sc_file)
            else:
                from uavbridge.mavlink.link import MavlinkLink

                async def open_link(i: int):
                    return await MavlinkLink.open(f"udpin:127.0.0.1:{base + i}", target_system=i)

                res = await run_swarm(mission, acs, controller, open_link, bus_cfg, stop, monitor)
                results, wall = res.results, res.wall_s
            tlogs = {str(i): str(p) for i, p in rec.paths().items()}
    finally:
        loop = asyncio.get_running_loop()
        for s in sigs:
            loop.remove_signal_handler(s)
    summary, er = flight_summary(results, mission, cfg)
    summary.update({"scenario": sc.name, "controller": name, "lockstep": lockstep, "speed": speed,
                    "kf": not args.no_kf, "inject_loss": faults.loss, "inject_delay_s": faults.delay_s,
                    "wall_s": time.monotonic() - t0, "flight_wall_s": wall, "log_dir": str(out_dir),
                    "tlogs": tlogs, "deployment": "processes" if args.processes else "one-process",
                    "stopped": stop.is_set(), "cpu_s": _cpu_s() - cpu0})
    summary["cpu_fraction_of_one_core"] = summary["cpu_s"] / summary["wall_s"]
    for i, r in results.items():
        (out_dir / f"agent_{i}.json").write_text(json.dumps(r.to_json()))
    plot = Path(args.plot) if args.plot else out_dir / "flight.png"
    if er.trace is not None and er.trace.pos and not args.no_plot:
        from uavbridge.plotting import plot_flight

        summary["plots"] = plot_flight(sc, er, cfg, plot, title=f"{sc.name} (SITL, {name})")
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True))
    return summary


async def _fly_processes(args, mission: Mission, acs: list[AgentConfig], name: str, base: int, out_dir: Path,
                         bus_cfg, stop: asyncio.Event, monitor: StatusMonitor, lockstep: bool, sc_file: Path):
    """One `uavbridge agent` process per vehicle; this process only watches the bus."""
    t0 = time.monotonic()
    hub = free_tcp_port()
    agent_ports = [free_tcp_port() for _ in acs]
    from dataclasses import replace

    bus_cfg = replace(bus_cfg, listen=(f"tcp/127.0.0.1:{hub}",))
    procs = []
    async with Bus(bus_cfg) as bus:
        bus.add_state_listener(monitor.on_sample)
        try:
            for k, ac in enumerate(acs):
                i = ac.uav_id
                cmd = [sys.executable, "-m", "uavbridge", "agent", "--id", str(i), "--role", ac.role,
                       "--mavlink", f"udpin:127.0.0.1:{base + i}", "--scenario", str(sc_file),
                       "--swarm", bus_cfg.swarm, "--result", str(out_dir / f"agent_{i}.json"),
                       "--expected", ",".join(str(a.uav_id) for a in acs),
                       "--inject-loss", str(ac.faults.loss), "--inject-delay", str(ac.faults.delay_s),
                       "--fault-seed", str(ac.faults.seed),
                       "--zenoh-listen", f"tcp/127.0.0.1:{agent_ports[k]}",
                       "--zenoh-connect", f"tcp/127.0.0.1:{hub}"]
                for p in agent_ports[:k]:
                    cmd += ["--zenoh-connect", f"tcp/127.0.0.1:{p}"]
                if lockstep:
                    cmd.append("--lockstep")
                if not ac.use_kf:
                    cmd.append("--no-kf")
                if ac.role == "leader":
                    cmd += ["--controller", name]
                    for flag, val in (("--policy", args.policy), ("--k-att", args.k_att), ("--k-rep", args.k_rep)):
                        if val is not None:
                            cmd += [flag, str(val)]
                if args.zenoh_config:
                    cmd += ["--zenoh-config", args.zenoh_config]
                errf = open(out_dir / f"agent_{i}.log", "ab")
                procs.append(await asyncio.create_subprocess_exec(*cmd, stdout=errf, stderr=errf,
                                                                  stdin=subprocess.DEVNULL))
                errf.close()
            waiter = asyncio.ensure_future(asyncio.gather(*(p.wait() for p in procs)))
            stopper = asyncio.ensure_future(stop.wait())
            await asyncio.wait([waiter, stopper], return_when=asyncio.FIRST_COMPLETED)
            if stop.is_set():
                for p in procs:  # each agent lands on SIGTERM
                    with contextlib.suppress(ProcessLookupError):
                        p.send_signal(signal.SIGTERM)
                await asyncio.wait_for(waiter, 90.0)
            stopper.cancel()
        finally:
            for p in procs:
                await _terminate(p, 30.0)
            monitor.close()
    results = {}
    for ac in acs:
        f = out_dir / f"agent_{ac.uav_id}.json"
        try:
            results[ac.uav_id] = AgentResult.from_json(json.loads(f.read_text()))
        except (OSError, ValueError, KeyError) as exc:
            results[ac.uav_id] = AgentResult(ac.uav_id, ac.role, "no_result", 0, FlightLog(), {}, {}, [], 0, False,
                                             f"agent process left no result ({exc.__class__.__name__})")
    return results, time.monotonic() - t0
