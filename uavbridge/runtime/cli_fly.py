"""`uavbridge fly --sitl`: the SITL vehicles in their own process, the agents over real UDP
MAVLink and Zenoh, the whole flight (heartbeats, arm, takeoff, offboard, formation flight
to the goal, land, disarm); exit 0 when the leader reached the goal and every vehicle
landed.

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
a fault drill on the swarm clock (see :func:`parse_chaos`). At the end, every vehicle
still armed (an agent that was killed and not restarted, a vehicle whose agent gave up)
is landed from the GCS port (MAV_CMD_NAV_LAND, then wait for disarm).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import logging
import math
import os
import random
import re
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Awaitable, Callable

from pymavlink.dialects.v20 import common as mavlink2

from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.mavlink import ports
from uavbridge.mavlink import protocol as P
from uavbridge.runtime import cli_common as cc
from uavbridge.runtime.agents import AgentConfig, AgentResult, FlightLog, Mission
from uavbridge.runtime.bus import Bus, BusError
from uavbridge.runtime.cli_agent import bus_config_for
from uavbridge.runtime.swarm import StatusMonitor, flight_summary, run_swarm
from uavbridge.runtime.tlog import JsonlWriter, TlogRecorder, TlogWriter, attach_agent_log, read_jsonl
from uavbridge.runtime.wire import Flags

log = logging.getLogger(__name__)

DEFAULT_SCENARIO = "symmetric-trap"
LOCKSTEP_FREE_SPEED = 20.0  # lockstep: sim speed while no vehicle is under setpoint control
GCS_SYSID, GCS_COMPID = 255, 190  # the fly process's ground station (QGC/MAVProxy's sysid)
#: MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN param6 that forces a reboot while armed (ArduPilot's
#: magic number, also this SITL's)
REBOOT_FORCE_MAGIC = 20190226.0
FINAL_LAND_TIMEOUT_S = 60.0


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
    p.add_argument("--signing-key", metavar="FILE",
                   help="MAVLink 2 signing key file (32 raw bytes, 64 hex digits or a passphrase) for every link")
    p.add_argument("--chaos", metavar="EVENTS", default=None,
                   help="fault drill, comma-separated ACTION:UAV@STEP[:ARG]: kill:3@80, restart:3@130 "
                        "(--processes), silence:2@100:2.0 (one process), reboot:4@120; STEP = controlled-flight step")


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


# ---------------------------------------------------------------------------- chaos spec
CHAOS_ACTIONS = ("kill", "restart", "silence", "reboot")
_CHAOS_RE = re.compile(r"^(?P<action>[a-z]+):(?P<uav>\d+)@(?P<step>\d+)(?::(?P<arg>[^:,]+))?$")
SILENCE_DEFAULT_S = 2.0


@dataclass(frozen=True)
class ChaosEvent:
    """One drill event: ``action`` on vehicle/agent ``uav`` at controlled step ``step``."""

    spec: str
    action: str
    uav: int
    step: int
    arg_s: float | None = None  # silence: duration, wall s


def parse_chaos(text: str | None, n_uav: int, processes: bool) -> list[ChaosEvent]:
    """``ACTION:UAV@STEP[:ARG],...`` -> events sorted by step; bad specs: one-line UserError.

    kill/restart need ``--processes`` (an agent process to kill); silence needs the
    one-process deployment (the fly process owns the links); restart needs an earlier
    kill of the same agent."""
    if text is None:
        return []
    events: list[ChaosEvent] = []
    for raw in text.split(","):
        spec = raw.strip()
        m = _CHAOS_RE.match(spec)
        if m is None:
            raise UserError(f"--chaos {spec!r}: expected ACTION:UAV@STEP[:ARG], e.g. kill:3@80 or silence:2@100:2.0")
        action, uav, step, arg = m["action"], int(m["uav"]), int(m["step"]), m["arg"]
        if action not in CHAOS_ACTIONS:
            raise UserError(f"--chaos {spec!r}: unknown action {action!r} (one of {', '.join(CHAOS_ACTIONS)})")
        if not 1 <= uav <= n_uav:
            raise UserError(f"--chaos {spec!r}: the mission has UAVs 1..{n_uav}")
        arg_s = None
        if action == "silence":
            try:
                arg_s = SILENCE_DEFAULT_S if arg is None else float(arg)
            except ValueError:
                raise UserError(f"--chaos {spec!r}: silence duration {arg!r} is not a number") from None
            if not (0 < arg_s <= 60) or math.isnan(arg_s):
                raise UserError(f"--chaos {spec!r}: silence duration must be in (0, 60] s")
            if processes:
                raise UserError(f"--chaos {spec!r}: silence needs the one-process deployment (not --processes)")
        elif arg is not None:
            raise UserError(f"--chaos {spec!r}: {action} takes no argument")
        if action in ("kill", "restart") and not processes:
            raise UserError(f"--chaos {spec!r}: {action} needs --processes (one agent per process)")
        events.append(ChaosEvent(spec, action, uav, step, arg_s))
    events.sort(key=lambda e: e.step)
    killed: set[int] = set()
    for e in events:
        if e.action == "kill":
            killed.add(e.uav)
        elif e.action == "restart":
            if e.uav not in killed:
                raise UserError(f"--chaos {e.spec!r}: restart needs an earlier kill of agent {e.uav}")
            killed.discard(e.uav)
    return events


class SwarmClock:
    """The swarm's controlled-flight step as heard on the bus: highest vehicle stamp minus
    the leader's first stamp under setpoint control, in control steps."""

    def __init__(self, leader_id: int, dt_ms: int):
        self.leader_id = leader_id
        self.dt_ms = dt_ms
        self.k0_ms: int | None = None
        self.max_ms = -1

    def on_sample(self, s, recv_ns: int = 0) -> int | None:
        self.max_ms = max(self.max_ms, int(s.stamp_ms))
        if self.k0_ms is None and s.sender_id == self.leader_id and s.flags & Flags.OFFBOARD:
            self.k0_ms = int(s.stamp_ms)
        return self.step

    @property
    def step(self) -> int | None:
        return None if self.k0_ms is None else (self.max_ms - self.k0_ms) // self.dt_ms


class ChaosDrill:
    """Runs :class:`ChaosEvent` actions when the swarm clock reaches their step.

    ``actions[name](event) -> detail`` (async); the record of each event is
    ``{"spec", "at_step", "done", "detail"}`` (``done`` False: never reached, or failed)."""

    def __init__(self, events: list[ChaosEvent], clock: SwarmClock,
                 actions: dict[str, Callable[[ChaosEvent], Awaitable[str]]]):
        self.clock = clock
        self.actions = actions
        self.pending = list(events)
        self.records = {e.spec: {"spec": e.spec, "at_step": None, "done": False, "detail": "not reached"}
                        for e in events}
        self.tasks: list[asyncio.Task] = []
        self._busy: set[int] = set()  # an action on this uav is in flight: keep order per uav

    def on_sample(self, s, recv_ns: int = 0) -> None:
        step = self.clock.on_sample(s, recv_ns)
        if step is None:
            return
        while self.pending and self.pending[0].step <= step and self.pending[0].uav not in self._busy:
            e = self.pending.pop(0)
            self.records[e.spec].update(at_step=step, detail="running")
            self._busy.add(e.uav)
            self.tasks.append(asyncio.ensure_future(self._run(e)))

    async def _run(self, e: ChaosEvent) -> None:
        rec = self.records[e.spec]
        try:
            rec["detail"] = await self.actions[e.action](e)
            rec["done"] = True
            log.warning("chaos %s at step %s: %s", e.spec, rec["at_step"], rec["detail"])
        except Exception as exc:  # a drill that could not be carried out is reported, not raised
            rec["detail"] = f"failed: {type(exc).__name__}: {exc}"
            log.error("chaos %s: %s", e.spec, rec["detail"])
        finally:
            self._busy.discard(e.uav)

    @property
    def restart_in_flight(self) -> bool:
        """A restart is being carried out (its agent is about to run again)."""
        return any(r["detail"] == "running" and r["spec"].startswith("restart:") for r in self.records.values())

    async def close(self) -> list[dict]:
        for t in self.tasks:
            if not t.done():
                t.cancel()
        if self.tasks:
            await asyncio.wait(self.tasks, timeout=5.0)
        return list(self.records.values())


# ---------------------------------------------------------------------------- ground station
class GroundStation:
    """The fly process's ground station on the GCS port (sysid 255): COMMAND_LONG to one
    vehicle with retransmission until its COMMAND_ACK, signed when the swarm is."""

    def __init__(self, rec: TlogRecorder, signing_key: bytes | None, ports_file: Path):
        self.rec = rec
        self.ports_file = ports_file
        self._dest: tuple[str, int] | None = None
        self._mav = P.new_codec(self._write, GCS_SYSID, GCS_COMPID)
        if signing_key is not None:
            P.setup_signing(self._mav, signing_key, sign_outgoing=True, link_id=3)
        self._acks: dict[tuple[int, int], asyncio.Future] = {}
        rec.on_message.append(self._on_message)

    def _write(self, buf: bytes) -> None:
        if self._dest is not None:
            self.rec.send(bytes(buf), self._dest)

    def _on_message(self, m, addr) -> None:
        if m.get_type() != "COMMAND_ACK":
            return
        fut = self._acks.get((m.get_srcSystem(), m.command))
        if fut is not None and not fut.done() and m.result != mavlink2.MAV_RESULT_IN_PROGRESS:
            fut.set_result(int(m.result))

    def address(self, sysid: int) -> tuple[str, int] | None:
        """The vehicle's GCS socket (from its heartbeats, else the SITL's ports file)."""
        a = self.rec.addr_of.get(sysid)
        if a is not None:
            return a
        try:
            for v in json.loads(self.ports_file.read_text())["vehicles"]:
                if v["sysid"] == sysid and v.get("gcs_local_port"):
                    return ("127.0.0.1", int(v["gcs_local_port"]))
        except (OSError, ValueError, KeyError, TypeError):
            pass
        return None

    async def command(self, sysid: int, command: int, params: tuple[float, ...] = (), timeout_s: float = 5.0,
                      retry_s: float = 0.5) -> int:
        """MAV_RESULT of ``command`` to vehicle ``sysid``; TimeoutError without an ACK."""
        dest = self.address(sysid)
        if dest is None:
            raise TimeoutError(f"vehicle {sysid} was never heard on the GCS port")
        p = (list(params) + [0.0] * 7)[:7]
        fut = asyncio.get_running_loop().create_future()
        key = (sysid, command)
        self._acks[key] = fut

        def send(confirmation: int) -> None:
            self._dest = dest
            self._mav.command_long_send(sysid, 1, command, confirmation, *p)

        try:
            return await P.command_until_ack(
                send, fut, timeout_s, retry_s,
                lambda: TimeoutError(f"no COMMAND_ACK from vehicle {sysid} for command {command} in {timeout_s} s"))
        finally:
            if self._acks.get(key) is fut:
                del self._acks[key]

    async def reboot(self, sysid: int) -> str:
        res = await self.command(sysid, mavlink2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,
                                 (1.0, 0.0, 0.0, 0.0, 0.0, REBOOT_FORCE_MAGIC, 0.0))
        name = _result_name(res)
        if res != mavlink2.MAV_RESULT_ACCEPTED:
            raise RuntimeError(f"reboot refused: {name}")
        return f"forced reboot of vehicle {sysid}: {name}"

    async def land_armed(self, sysids: list[int], timeout_s: float = FINAL_LAND_TIMEOUT_S) -> dict[str, str]:
        """MAV_CMD_NAV_LAND to each vehicle of ``sysids`` still armed, then wait for every
        one to disarm; returns {sysid: "landed"|"not_landed"|"refused:..."|"no_ack"}."""
        out: dict[str, str] = {}
        if any(self.rec.armed.get(i) for i in sysids):
            await asyncio.sleep(0.3)  # a disarm an agent just commanded is heard before we judge
        armed = [i for i in sysids if self.rec.armed.get(i)]
        for i in armed:
            try:
                res = await self.command(i, mavlink2.MAV_CMD_NAV_LAND,
                                         (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan))
                out[str(i)] = "landing" if res == mavlink2.MAV_RESULT_ACCEPTED else f"refused:{_result_name(res)}"
            except TimeoutError:
                out[str(i)] = "no_ack"
        deadline = time.monotonic() + timeout_s
        while any(self.rec.armed.get(i) for i in armed) and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        for i in armed:
            if out[str(i)] == "landing":
                out[str(i)] = "not_landed" if self.rec.armed.get(i) else "landed"
        return out


def _result_name(res: int) -> str:
    e = mavlink2.enums["MAV_RESULT"]
    return e[res].name if res in e else str(res)


# ---------------------------------------------------------------------------- entry points
def run(args: argparse.Namespace) -> int:
    summary = execute(args)
    ok = summary["outcome"] == "success" and all(summary["landed"].values()) and not summary["errors"] \
        and not summary.get("error")
    try:
        _print_summary(summary, sys.stderr)
    except KeyError:  # the minimal summary of a failed summary
        sys.stderr.write(f"flight: {summary['outcome']}: {summary.get('error')}; logs in {summary['log_dir']}\n")
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    if summary.get("aborted"):
        return 130
    return 0 if ok else 1


def parse(flags: list[str]) -> argparse.Namespace:
    """The arguments of `uavbridge fly FLAGS...` (benchmarks and tests fly through this)."""
    from uavbridge.cli import _Parser

    p = _Parser(prog="uavbridge fly")
    add_arguments(p)
    return p.parse_args(flags)


@dataclass
class FlightPlan:
    """Everything checked and built before anything starts."""

    args: argparse.Namespace
    cfg: Config
    sc: object
    mission: Mission
    controller: object
    name: str
    faults: object
    lockstep: bool
    out_dir: Path
    bus_cfg: object
    signing_key: bytes | None
    chaos: list[ChaosEvent] = field(default_factory=list)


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
    key = P.signing_key_from_flag(args.signing_key, "--signing-key") if args.signing_key else None
    mission = Mission.from_scenario(sc, cfg)
    chaos = parse_chaos(args.chaos, mission.consensus.n_uav, args.processes)
    swarm = args.swarm or f"fly{os.getpid()}x{random.randrange(1 << 30)}"
    # the ground station's {id} identity in --processes; one process hosts every agent,
    # which no per-vehicle identity describes
    bus_cfg = bus_config_for(args, swarm, "monitor" if args.processes else None)
    # every flag is checked: only now is anything written
    out_dir = Path(args.log) if args.log else Path("flight-logs") / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--log {out_dir}: {exc.strerror}") from None
    plan = FlightPlan(args, cfg, sc, mission, controller, name, faults, lockstep, out_dir, bus_cfg, key, chaos)
    try:
        summary = asyncio.run(_fly(plan))
    except BusError as exc:
        raise UserError(str(exc)) from None
    return summary


def _print_summary(s: dict, f) -> None:
    def num(x, unit="m"):
        return "-" if x is None else f"{x:.1f} {unit}"

    head = "ABORTED " if s.get("aborted") else ""
    f.write(f"flight: {head}{s['outcome']} after {s['steps']} steps ({s['sim_time_s']:.1f} s simulated, "
            f"{s['wall_s']:.1f} s wall), controller {s['controller']}\n"
            f"  min clearance {num(s['min_clearance_m'])}, max RMSE {num(s['max_rmse_m'])}, "
            f"final RMSE {num(s['final_rmse_m'])}, inter-vehicle collisions {s['inter_vehicle_collisions']}, "
            f"follower obstacle collisions {s['follower_obstacle_collisions']}\n"
            f"  landed {sum(s['landed'].values())}/{len(s['landed'])}; logs in {s['log_dir']}\n")
    for c in s.get("chaos", []):
        f.write(f"  chaos {c['spec']} at step {c['at_step']}: {c['detail']}\n")
    for i, st in (s.get("gcs_landing") or {}).items():
        f.write(f"  uav {i}: landed from the GCS port: {st}\n")
    for i, e in s["errors"].items():
        f.write(f"  uav {i}: {e}\n")
    if s.get("error"):
        f.write(f"  flight error: {s['error']}\n")
    f.flush()


def _cpu_s() -> float:
    """CPU seconds of this process and its waited-for children (the SITL, agent processes)."""
    import resource

    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def sitl_command(sc_spec: str, n: int, base: int, gcs_port: int, lockstep: bool, speed: float,
                 autopilot: str, ports_file: Path, signing_key_file: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "sim_sitl", "--scenario", sc_spec, "-n", str(n), "--api-port-base", str(base),
           "--gcs-port", str(gcs_port), "--speed", str(speed), "--autopilot", autopilot,
           "--ports-file", str(ports_file), "--parent-pid", str(os.getpid())]
    if signing_key_file:
        cmd += ["--signing-key-file", str(signing_key_file)]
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


class Interrupts:
    """Ctrl-C / SIGTERM: the first sets ``stop`` (the swarm lands), the second aborts
    (cancels the flight now: nothing waits for a landing; the summary is still written)."""

    def __init__(self, stop: asyncio.Event):
        self.stop = stop
        self.hits = 0
        self.aborted = False
        self.main = asyncio.current_task()
        self.on_abort: list[Callable[[], None]] = []
        self._installed: list[int] = []

    def install(self) -> "Interrupts":
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, self.handle)
                self._installed.append(sig)
        return self

    def handle(self) -> None:
        self.hits += 1
        if self.hits == 1:
            log.warning("interrupted: landing the swarm (again to abort)")
            self.stop.set()
            return
        if self.aborted:
            return
        log.warning("interrupted twice: aborting")
        self.aborted = True
        for fn in self.on_abort:
            with contextlib.suppress(Exception):
                fn()
        # the agents' own landings are cancelled too: abort means now
        for t in asyncio.all_tasks():
            if t is not self.main:
                t.cancel()
        if self.main is not None:
            self.main.cancel()

    def remove(self) -> None:
        loop = asyncio.get_running_loop()
        for s in self._installed:
            loop.remove_signal_handler(s)
        self._installed = []


async def _fly(plan: FlightPlan) -> dict:
    args, cfg, mission = plan.args, plan.cfg, plan.mission
    out_dir = plan.out_dir
    t0 = time.monotonic()
    cpu0 = _cpu_s()
    n = mission.consensus.n_uav
    stop = asyncio.Event()
    intr = Interrupts(stop).install()
    speed = args.speed if args.speed is not None else (LOCKSTEP_FREE_SPEED if plan.lockstep else 1.0)
    ids = tuple(range(1, n + 1))
    acs = [AgentConfig(i, mission, cfg, use_kf=not args.no_kf, faults=plan.faults, lockstep=plan.lockstep,
                       expected_ids=ids) for i in ids]
    monitor = StatusMonitor(mission, cfg, enabled=not args.no_status)
    clock = SwarmClock(mission.consensus.leader_id, int(round(cfg.kin.dt_s * 1000)))
    flight = _Flight(plan, acs, monitor, clock, stop, intr)
    error = None
    wall = 0.0
    try:
        base = free_port_block(n)
        gcs_port = free_port()
        sc_file = out_dir / "scenario.json"
        sc_file.write_text(json.dumps(plan.sc.to_json(), indent=1))
        async with contextlib.AsyncExitStack() as stack:
            rec = await stack.enter_async_context(TlogRecorder(out_dir, gcs_port))
            ports_file = out_dir / "sitl_ports.json"
            flight.gcs = GroundStation(rec, plan.signing_key, ports_file)
            await stack.enter_async_context(sitl_process(
                sitl_command(str(sc_file), n, base, gcs_port, plan.lockstep, speed, args.autopilot, ports_file,
                             args.signing_key),
                out_dir / "sitl.log"))
            if args.processes:
                wall = await flight.fly_processes(base, sc_file)
            else:
                wall = await flight.fly_one_process(base)
            if not intr.aborted:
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
            summary = _summary(plan, flight, t0, cpu0, wall, speed, error, stop, intr)
        except Exception as exc:  # a summary bug must not cost the record of the flight
            log.exception("building the summary failed")
            summary = {"outcome": "unknown", "steps": 0, "error": error or f"summary: {type(exc).__name__}: {exc}",
                       "stopped": stop.is_set(), "aborted": intr.aborted, "log_dir": str(out_dir),
                       "chaos": flight.chaos_records, "landed": {}, "errors": {}}
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True, default=str))
    return summary


async def _uncancelled(aw, default):
    try:
        return await aw
    except asyncio.CancelledError:
        return default


class _Flight:
    """The mutable state of one flight (what the summary is built from, whatever ends it)."""

    def __init__(self, plan: FlightPlan, acs, monitor, clock: SwarmClock, stop: asyncio.Event, intr: Interrupts):
        self.plan = plan
        self.acs = acs
        self.monitor = monitor
        self.clock = clock
        self.stop = stop
        self.intr = intr
        self.results: dict[int, AgentResult] = {}
        self.agents: dict[int, object] = {}  # one-process mode: the Agent objects
        self.links: dict[int, object] = {}
        self.writers: dict[str, object] = {}
        self.procs: dict[int, asyncio.subprocess.Process] = {}
        self.argv: dict[int, list[str]] = {}
        self.exits: dict[int, list[int]] = {}  # every exit code of each agent process
        self.restarted: set[int] = set()
        self.gcs: GroundStation | None = None
        self.gcs_landing: dict[str, str] = {}
        self.bus_drops: dict[str, int] = {}  # this process's Zenoh session (drop reason -> count)
        self.drill: ChaosDrill | None = None
        self.chaos_records: list[dict] = []

    # -- chaos ------------------------------------------------------------------------
    def start_drill(self, bus: Bus) -> None:
        if self.plan.chaos:
            self.drill = ChaosDrill(self.plan.chaos, self.clock, {
                "kill": self._kill, "restart": self._restart, "silence": self._silence, "reboot": self._reboot})
            bus.add_state_listener(self.drill.on_sample)
        else:
            bus.add_state_listener(self.clock.on_sample)

    async def _kill(self, e: ChaosEvent) -> str:
        p = self.procs.get(e.uav)
        if p is None or p.returncode is not None:
            raise RuntimeError(f"agent {e.uav} is not running")
        p.kill()
        return f"SIGKILL agent {e.uav} (pid {p.pid})"

    async def _restart(self, e: ChaosEvent) -> str:
        old = self.procs.get(e.uav)
        if old is not None and old.returncode is None:
            await asyncio.wait_for(old.wait(), 10.0)
        p = await self._spawn(e.uav)
        self.restarted.add(e.uav)
        return f"agent {e.uav} started again (pid {p.pid})"

    async def _silence(self, e: ChaosEvent) -> str:
        link = self.links.get(e.uav)
        fn = getattr(link, "silence", None)
        if fn is None:
            raise RuntimeError("this MavlinkLink has no silence()")
        fn(float(e.arg_s))
        return f"link of vehicle {e.uav} silent for {e.arg_s:g} s"

    async def _reboot(self, e: ChaosEvent) -> str:
        assert self.gcs is not None
        return await self.gcs.reboot(e.uav)

    # -- one process ------------------------------------------------------------------
    async def fly_one_process(self, base: int) -> float:
        from uavbridge.mavlink.link import MavlinkLink

        plan = self.plan
        out_dir = plan.out_dir

        async def open_link(i: int):
            w = self.writers[f"tlog{i}"] = TlogWriter(out_dir / f"vehicle_{i}.tlog")
            link = await MavlinkLink.open(f"udpin:127.0.0.1:{base + i}", target_system=i,
                                          signing_key=plan.signing_key, tap=w.tap)
            self.links[i] = link
            return link

        def on_agent(agent) -> None:
            i = agent.ac.uav_id
            self.agents[i] = agent
            w = self.writers[f"jsonl{i}"] = JsonlWriter(out_dir / f"agent_{i}.jsonl")
            attach_agent_log(agent, w)

        async with Bus(plan.bus_cfg) as bus:
            self.bus_drops = bus.drops
            self.start_drill(bus)
            res = await run_swarm(plan.mission, self.acs, plan.controller, open_link, plan.bus_cfg, self.stop,
                                  self.monitor, bus=bus, on_agent=on_agent)
        self.results = res.results
        for i, r in self.results.items():
            (out_dir / f"agent_{i}.json").write_text(json.dumps(r.to_json()))
        return res.wall_s

    def partial_results(self) -> dict[int, AgentResult]:
        """One-process agents cut short (abort): what their state holds."""
        out = {}
        for i, a in self.agents.items():
            fly_wall = (a.last_tick_s - a.first_tick_s) if a.first_tick_s is not None else 0.0
            out[i] = AgentResult(i, a.role, "aborted" if a.outcome == "running" else a.outcome, a.steps, a.log,
                                 dict(a.drops), dict(getattr(a.link, "stats", {}) or {}), a.tick_latency_us,
                                 a.sync_timeouts, False, a.error, fly_wall, a.bus_latency_us[-2000:])
        return out

    # -- processes --------------------------------------------------------------------
    def _agent_argv(self, ac: AgentConfig, base: int, sc_file: Path, hub: int, agent_ports: list[int], k: int) -> list[str]:
        plan, args = self.plan, self.plan.args
        out_dir = plan.out_dir
        i = ac.uav_id
        cmd = [sys.executable, "-m", "uavbridge", "agent", "--id", str(i), "--role", ac.role,
               "--mavlink", f"udpin:127.0.0.1:{base + i}", "--scenario", str(sc_file),
               "--swarm", plan.bus_cfg.swarm, "--result", str(out_dir / f"agent_{i}.json"),
               "--tlog", str(out_dir / f"vehicle_{i}.tlog"), "--jsonl", str(out_dir / f"agent_{i}.jsonl"),
               "--expected", ",".join(str(a.uav_id) for a in self.acs),
               "--zenoh-listen", f"tcp/127.0.0.1:{agent_ports[k]}",
               "--zenoh-connect", f"tcp/127.0.0.1:{hub}"]
        to_argv = getattr(ac.faults, "to_argv", None)
        if to_argv is not None:
            cmd += list(to_argv())
        else:
            cmd += ["--inject-loss", str(ac.faults.loss), "--inject-delay", str(ac.faults.delay_s),
                    "--fault-seed", str(ac.faults.seed)]
        for p in agent_ports[:k]:  # a mesh: each agent dials the ones started before it
            cmd += ["--zenoh-connect", f"tcp/127.0.0.1:{p}"]
        if plan.lockstep:
            cmd.append("--lockstep")
        if not ac.use_kf:
            cmd.append("--no-kf")
        if ac.role == "leader":
            cmd += ["--controller", plan.name]
            for flag, val in (("--policy", args.policy), ("--k-att", args.k_att), ("--k-rep", args.k_rep)):
                if val is not None:
                    cmd += [flag, str(val)]
        if args.zenoh_config:
            cmd += ["--zenoh-config", args.zenoh_config]
        if args.signing_key:
            cmd += ["--signing-key", args.signing_key]
        return cmd

    async def _spawn(self, i: int):
        with open(self.plan.out_dir / f"agent_{i}.log", "ab") as errf:
            p = await asyncio.create_subprocess_exec(*self.argv[i], stdout=errf, stderr=errf, stdin=subprocess.DEVNULL)
        self.procs[i] = p
        return p

    async def fly_processes(self, base: int, sc_file: Path) -> float:
        """One `uavbridge agent` process per vehicle; this process only watches the bus."""
        plan = self.plan
        t0 = time.monotonic()
        hub = free_tcp_port()
        agent_ports = [free_tcp_port() for _ in self.acs]
        bus_cfg = replace(plan.bus_cfg, listen=(f"tcp/127.0.0.1:{hub}",))

        def kill_all() -> None:
            for p in self.procs.values():
                with contextlib.suppress(ProcessLookupError):
                    if p.returncode is None:
                        p.kill()

        self.intr.on_abort.append(kill_all)
        async with Bus(bus_cfg) as bus:
            self.bus_drops = bus.drops
            bus.add_state_listener(self.monitor.on_sample)
            self.start_drill(bus)
            try:
                for k, ac in enumerate(self.acs):
                    # the argv is kept: a --chaos restart starts the agent again with it
                    self.argv[ac.uav_id] = self._agent_argv(ac, base, sc_file, hub, agent_ports, k)
                    await self._spawn(ac.uav_id)
                stop_sent = None
                seen_exit: dict[int, int] = {}
                while True:
                    for i, p in self.procs.items():
                        if p.returncode is not None and seen_exit.get(i) != p.pid:
                            seen_exit[i] = p.pid
                            self.exits.setdefault(i, []).append(p.returncode)
                    running = [i for i, p in self.procs.items() if p.returncode is None]
                    if not running and not (self.drill is not None and self.drill.restart_in_flight):
                        break  # (a restart not reached yet never will be: nobody publishes)
                    if self.stop.is_set() and stop_sent is None:
                        stop_sent = time.monotonic()
                        for i in running:  # each agent lands on SIGTERM
                            with contextlib.suppress(ProcessLookupError):
                                self.procs[i].send_signal(signal.SIGTERM)
                        if self.drill is not None:
                            self.drill.pending.clear()
                    if stop_sent is not None and time.monotonic() - stop_sent > 90.0:
                        log.error("agents did not land within 90 s of the stop: killing them")
                        kill_all()
                    await asyncio.sleep(0.05)
            finally:
                for p in self.procs.values():
                    await _terminate(p, 30.0)
                self.monitor.close()
        self.results = self.read_process_results()
        return time.monotonic() - t0

    def read_process_results(self) -> dict[int, AgentResult]:
        out_dir = self.plan.out_dir
        results = {}
        for ac in self.acs:
            i = ac.uav_id
            f = out_dir / f"agent_{i}.json"
            codes = self.exits.get(i) or ([self.procs[i].returncode] if i in self.procs else [])
            crashed = [c for c in codes if c is not None and c < 0]
            try:
                r = AgentResult.from_json(json.loads(f.read_text()))
            except (OSError, ValueError, KeyError) as exc:
                why = (f"killed by {_signame(-crashed[-1])}" if crashed else
                       f"exit code {codes[-1]}" if codes else "never started")
                r = AgentResult(i, ac.role, "no_result", 0, FlightLog(), {}, {}, [], 0, False,
                                f"agent process left no result ({why}; {exc.__class__.__name__})")
            if crashed and r.error is None:
                r.error = f"agent process killed by {_signame(-crashed[0])}" + \
                    (" and restarted" if i in self.restarted else "")
            if not r.log.stamp_ms or i in self.restarted:
                lg, last_step = log_from_jsonl(out_dir / f"agent_{i}.jsonl")
                if lg.stamp_ms:
                    r.log = lg
                    r.steps = max(r.steps, last_step)
            results[i] = r
        return results


def _signame(sig: int) -> str:
    try:
        return signal.Signals(sig).name
    except ValueError:
        return f"signal {sig}"


def log_from_jsonl(path: Path) -> tuple[FlightLog, int]:
    """An agent's per-step log rebuilt from its agent_<i>.jsonl (every run of it, by
    stamp), and its last step."""
    rows, _bad = read_jsonl(path)
    by_stamp = {}
    for r in rows:
        if r.get("type") == "step" and isinstance(r.get("stamp_ms"), int):
            by_stamp[r["stamp_ms"]] = r
    steps = [by_stamp[k] for k in sorted(by_stamp)]
    last = int(steps[-1].get("step") or 0) if steps else 0
    try:
        return FlightLog.from_json({"stamp_ms": [r["stamp_ms"] for r in steps], "pos_m": [r["pos_m"] for r in steps],
                                    "heading_rad": [r["heading_rad"] for r in steps],
                                    "speed_m_s": [r["speed_m_s"] for r in steps], "cmd": [r["cmd"] for r in steps],
                                    "gains": [r["gains"] for r in steps],
                                    "clearance_m": [r["clearance_m"] for r in steps]}), last
    except (KeyError, TypeError, ValueError):
        return FlightLog(), 0


def events_from_jsonl(path: Path) -> list[list]:
    rows, _bad = read_jsonl(path)
    return [[r.get("stamp_ms"), r.get("event"), r.get("detail", "")] for r in rows if r.get("type") == "event"]


def _summary(plan: FlightPlan, flight: _Flight, t0: float, cpu0: float, wall: float, speed: float,
             error: str | None, stop: asyncio.Event, intr: Interrupts) -> dict:
    """The summary from whatever the flight left (complete results, partial agents, nothing)."""
    args, mission, cfg, out_dir = plan.args, plan.mission, plan.cfg, plan.out_dir
    results = dict(flight.results)
    if not results and flight.agents:
        results = flight.partial_results()
    if not results and flight.procs:
        results = flight.read_process_results()
    for ac in flight.acs:
        if ac.uav_id not in results:
            results[ac.uav_id] = AgentResult(ac.uav_id, ac.role, "no_result", 0, FlightLog(), {}, {}, [], 0, False,
                                             None if intr.aborted else "agent never flew")
    summary, er = flight_summary(results, mission, cfg)
    n = mission.consensus.n_uav
    tlogs = {str(i): str(out_dir / f"vehicle_{i}.tlog") for i in range(1, n + 1)
             if (out_dir / f"vehicle_{i}.tlog").exists()}
    summary.update({"scenario": plan.sc.name, "controller": plan.name, "lockstep": plan.lockstep, "speed": speed,
                    "kf": not args.no_kf, "inject_loss": plan.faults.loss, "inject_delay_s": plan.faults.delay_s,
                    "faults": dataclasses.asdict(plan.faults), "bus_drops": dict(flight.bus_drops),
                    "wall_s": time.monotonic() - t0, "flight_wall_s": wall, "log_dir": str(out_dir),
                    "tlogs": tlogs, "gcs_tlog": str(out_dir / "gcs.tlog"),
                    "jsonl": {str(i): str(out_dir / f"agent_{i}.jsonl") for i in range(1, n + 1)
                              if (out_dir / f"agent_{i}.jsonl").exists()},
                    "deployment": "processes" if args.processes else "one-process",
                    "stopped": stop.is_set(), "aborted": intr.aborted, "error": error,
                    "signed": plan.signing_key is not None, "cpu_s": _cpu_s() - cpu0,
                    "chaos": flight.chaos_records, "gcs_landing": flight.gcs_landing,
                    "log_write_errors": {k: w.errors for k, w in flight.writers.items() if w.errors},
                    "events": {str(i): events_from_jsonl(out_dir / f"agent_{i}.jsonl") for i in range(1, n + 1)}})
    if intr.aborted and summary["outcome"] in ("running", "no_result"):
        summary["outcome"] = "aborted"
    summary["cpu_fraction_of_one_core"] = summary["cpu_s"] / max(summary["wall_s"], 1e-9)
    for i, r in results.items():
        if not (out_dir / f"agent_{i}.json").exists():
            with contextlib.suppress(OSError):
                (out_dir / f"agent_{i}.json").write_text(json.dumps(r.to_json()))
    plot = Path(args.plot) if args.plot else out_dir / "flight.png"
    if er.trace is not None and er.trace.pos and not args.no_plot and not intr.aborted:
        try:
            from uavbridge.plotting import plot_flight

            summary["plots"] = plot_flight(plan.sc, er, cfg, plot, title=f"{plan.sc.name} (SITL, {plan.name})")
        except Exception as exc:  # a plot must never cost the summary
            log.error("plot failed: %s", exc)
    return summary
