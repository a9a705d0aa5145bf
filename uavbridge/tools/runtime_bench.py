"""`uavbridge bench runtime`: figures of the swarm runtime (issue 5's targets).

1. real time (SITL at x2 = 20 Hz telemetry, and x1): per-tick agent latency (state in ->
   setpoint out) p50/p99, Zenoh state-exchange latency, CPU of the whole swarm (this
   process's agents + the SITL process) as a fraction of one core;
2. Zenoh state exchange between two sessions over loopback TCP (median, p99);
3. lockstep throughput (world steps/s, 6 vehicles), with the offline simulator's
   steps/s for the same flight as the baseline measured in this run;
4. `several` with 30 % sample loss + 150 ms delay, with and without the Kalman filter,
   against the fault-free flight (max RMSE ratio, inter-vehicle collisions).

``--vehicles 6,12,24,48`` runs the scaling table instead (:func:`run_scaling`): per size, a
``fly``-like swarm (``several`` flown by a wedge of N, the SITL process + the agents in one
process) measured by :mod:`uavbridge.tools.swarm_probe` over a ``--seconds`` window, in
lockstep and in real time, for this tree and for the baseline tree (``--baseline-rev``,
checked out in a temporary ``git worktree``), interleaved size by size in the same run.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from uavbridge.cli import args as A
from uavbridge.config import Config
from uavbridge.flight import ControllerSpec, fly, plan_flight
from uavbridge.mavlink.ports import free_tcp_port
from uavbridge.runtime.bus import Bus, BusConfig
from uavbridge.runtime.faults import FaultConfig
from uavbridge.runtime.wire import StateSample
from uavbridge.scenario import builtin
from uavbridge.sim import run_episodes

#: the suite's own default (its figures and targets are measured with it): the
#: deterministic classical leader, so the runtime is timed without a policy's inference
BENCH_CONTROLLER = "apf-escape"


#: "today's code" of issue 13 item 4: the commit the performance work started from
BASELINE_REV = "5e26b5d"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", metavar="N,N,...", help="scaling table for these swarm sizes (e.g. 6,12,24,48) "
                   "instead of the 6-vehicle suite")
    p.add_argument("--seconds", type=float, default=8.0, help="scaling table: measurement window per flight, s "
                   "(default 8)")
    p.add_argument("--baseline-rev", default=BASELINE_REV, help="scaling table: the git revision measured as the "
                   f"baseline in the same run (default {BASELINE_REV}, the code before issue 13's performance work); "
                   "several, comma-separated (e.g. 5e26b5d,a443c44), are each measured")
    p.add_argument("--no-baseline", action="store_true", help="scaling table: measure this tree only")
    p.add_argument("--quick", action="store_true", help="skip the x1 real-time flight")
    p.add_argument("--controller", default=BENCH_CONTROLLER, choices=A.CONTROLLERS,
                   help=f"leader controller (default {BENCH_CONTROLLER})")
    p.add_argument("--out", metavar="DIR", help="keep the flights' logs here")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON line")


def _fly(controller: str, log_dir: Path, scenario: str, speed: float | None = None,
         faults: FaultConfig | None = None, use_kf: bool = True) -> dict:
    """One flight through the flight library (the SITL process, UDP MAVLink, Zenoh)."""
    cfg = Config()
    sc = builtin(scenario)
    ctl = A.make_onboard_controller(controller, None, None, None, cfg)
    plan = plan_flight(sc, ctl, ControllerSpec(controller), cfg=cfg, faults=faults, use_kf=use_kf, speed=speed,
                       log_dir=log_dir, status=False, plot=False)
    return fly(plan)


async def _zenoh_pingpong(n: int = 2000, rate_hz: float = 200.0) -> dict:
    """One session publishes, a second (connected over loopback TCP) receives."""
    port = free_tcp_port()
    swarm = f"bench{int(time.time())}"
    lat = []
    async with Bus(BusConfig(swarm, listen=(f"tcp/127.0.0.1:{port}",))) as a, \
            Bus(BusConfig(swarm, connect=(f"tcp/127.0.0.1:{port}",))) as b:
        b.add_state_listener(lambda smp, recv_ns: lat.append(recv_ns / 1000.0 - smp.sent_us))
        pub = a.declare_vehicle(1)
        deadline = time.monotonic() + 5
        while 1 not in b.present and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)
        for k in range(1, n + 1):
            pub.put(StateSample(1, k, k * 100, time.time_ns() // 1000, (0.0, 0.0), (0.0, 0.0), 0.0, 0.0))
            await asyncio.sleep(1.0 / rate_hz)
        await asyncio.sleep(0.2)
        pub.close()
    x = np.array(lat)
    return {"samples": n, "received": int(x.size), "median_us": float(np.median(x)) if x.size else None,
            "p99_us": float(np.percentile(x, 99)) if x.size else None}


def _offline_steps_per_s(scenario: str, controller: str) -> float:
    cfg = Config()
    sc = builtin(scenario)
    ctl = A.make_onboard_controller(controller, None, None, None, cfg)
    t0 = time.perf_counter()
    r = run_episodes([sc], ctl, cfg, formation=True)
    return float(r.steps[0]) / (time.perf_counter() - t0)


def run(args: argparse.Namespace) -> int:
    if args.vehicles is not None:
        from uavbridge.tools.scaling_bench import run_scaling

        return run_scaling(args)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="uavbridge-bench-"))
    c = args.controller
    fig: dict = {}

    def say(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    say("runtime bench: real time x2 (20 Hz) on `open` ...")
    s = _fly(c, out / "rt2", "open", speed=2.0)
    fig["realtime_x2"] = {k: s[k] for k in ("tick_latency_us", "bus_latency_us", "cpu_fraction_of_one_core", "outcome")}
    if not args.quick:
        say("runtime bench: real time x1 (10 Hz) on `open` ...")
        s = _fly(c, out / "rt1", "open", speed=1.0)
        fig["realtime_x1"] = {k: s[k] for k in ("tick_latency_us", "bus_latency_us", "cpu_fraction_of_one_core", "outcome")}
    say("runtime bench: Zenoh state exchange between two sessions ...")
    fig["zenoh_two_sessions"] = asyncio.run(_zenoh_pingpong())
    say("runtime bench: lockstep throughput on `several` ...")
    s = _fly(c, out / "lockstep", "several")
    off = _offline_steps_per_s("several", args.controller)
    fig["lockstep"] = {"steps": s["steps"], "steps_per_s": s["steps_per_s"], "offline_steps_per_s": off,
                       "ratio_to_offline": (s["steps_per_s"] or 0) / off, "outcome": s["outcome"],
                       "tick_latency_us": s["tick_latency_us"]}
    base = s
    faults = {}
    for name, use_kf in (("kf", True), ("no_kf", False)):
        say(f"runtime bench: `several`, 30 % loss + 150 ms delay, {name} ...")
        f = _fly(c, out / f"faults_{name}", "several", faults=FaultConfig(loss=0.3, delay_s=0.15), use_kf=use_kf)
        faults[name] = {"outcome": f["outcome"], "max_rmse_m": f["max_rmse_m"],
                        "ratio_to_fault_free": (f["max_rmse_m"] or 0) / max(base["max_rmse_m"] or 1e-9, 1e-9),
                        "inter_vehicle_collisions": f["inter_vehicle_collisions"],
                        "follower_obstacle_collisions": f["follower_obstacle_collisions"]}
    fig["faults"] = {"fault_free_max_rmse_m": base["max_rmse_m"], **faults}

    rt = fig["realtime_x2"]
    say("\n== uavbridge bench runtime ==")
    if rt["tick_latency_us"]:
        say(f"agent tick latency @20 Hz, 6 vehicles: p50 {rt['tick_latency_us']['p50'] / 1000:.2f} ms, "
            f"p99 {rt['tick_latency_us']['p99'] / 1000:.2f} ms (target < 5 ms)")
    for key in ("realtime_x2", "realtime_x1"):
        if key in fig:
            say(f"swarm CPU (SITL + agents) {key}: {100 * fig[key]['cpu_fraction_of_one_core']:.1f} % of one core "
                f"(target < 30 % at x1)")
    if rt["bus_latency_us"]:
        say(f"Zenoh in-process state exchange: median {rt['bus_latency_us']['p50']:.0f} us, "
            f"p99 {rt['bus_latency_us']['p99']:.0f} us")
    z = fig["zenoh_two_sessions"]
    if z["median_us"] is not None:
        say(f"Zenoh two sessions over loopback TCP: median {z['median_us']:.0f} us, p99 {z['p99_us']:.0f} us "
            f"({z['received']}/{z['samples']} received)")
    ls = fig["lockstep"]
    say(f"lockstep throughput, 6 vehicles: {ls['steps_per_s']:.0f} world steps/s (target >= 100); offline simulator "
        f"{ls['offline_steps_per_s']:.0f} steps/s (ratio {ls['ratio_to_offline']:.2f})")
    fz = fig["faults"]
    for name in ("kf", "no_kf"):
        f = fz[name]
        say(f"30 % loss + 150 ms delay, {name}: {f['outcome']}, max RMSE {f['max_rmse_m']:.1f} m = "
            f"{f['ratio_to_fault_free']:.2f} x fault-free ({fz['fault_free_max_rmse_m']:.1f} m), "
            f"inter-vehicle collisions {f['inter_vehicle_collisions']}")
    say(f"logs: {out}")
    if args.json:
        print(json.dumps(fig, sort_keys=True))
    return 0
