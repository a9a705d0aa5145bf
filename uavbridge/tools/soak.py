"""`uavbridge bench soak --minutes M`: a long real-time flight loop with memory and latency
sampled, to show nothing grows over time.

ONE Zenoh session (``Bus``) lives for the whole run and every flight goes through it
(``run_swarm(bus=...)``): that is where zenoh-python users report latency creep on long
runs. The built-in scenarios are flown one after the other in real time (a fresh SITL
process per flight; the bus, the controller and this process persist). Every
``--sample-s`` seconds (default 10) a sample is taken of this process's RSS and the
SITL's (psutil), this process's CPU time per agent tick (user + system, every thread: the
agents, their controllers and Zenoh; counted from one step row to the next while the rows
come less than ``ROW_GAP_S`` apart and both are past a flight's first ``WARMUP_STEPS``: what
lies between flights and a flight's start, whose cost does not scale with the ticks, stay
out), the window's agent tick latency p50/p99 (state in
-> setpoint out, the step rows' ``tick_us``), neighbour state age (the rows'
``max_state_age_ms``: p99 and max) and Zenoh latency (publish -> receive, p50/p99), with the
machine's 1-min load average (a shared machine's load explains latency noise); each sample
prints a progress line.

At the end: the first and last 20 % of the run side by side (RSS, CPU per tick, p99 tick
latency, state age p99, max and mean, the share of rows older than one control period, bus
p99, load) with end/start ratios, and a linear fit of RSS (MiB/h). In real time the state
age comes in whole 100 ms periods, so its p99 can only jump (100 -> 200 ms when 1 % of rows
are a period late, e.g. while the machine is starved); the mean and the late share show how
much. Verdict: pass when RSS grew less than 10 % + 20 MiB and the CPU time per tick and the
mean state age end/start ratios are below 1.5. The tick is judged by its CPU time, not its
wall latency: the latency holds every wait for a CPU (two CPU hogs started half-way through a
2-minute run doubled its p99, 2.21, with the CPU per tick 1.09), while CPU time counts the
work done, which a leak or a growing per-tick cost increases (an injected scan of a list
growing every tick: 2.58, with its p99 at 0.98 as the load eased); the p99 latency is
reported beside it. ``--json FILE`` writes
every sample and the verdict, ``--plot FILE`` a PNG of RSS, tick CPU and latency and state
age against time.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import contextlib
import itertools
import json
import logging
import os
import random
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import psutil

from uavbridge.cli import args as A
from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.flight.in_process import run_swarm
from uavbridge.flight.metrics import flight_summary
from uavbridge.flight.sitl import sitl_command, sitl_process
from uavbridge.mavlink.link import MavlinkLink
from uavbridge.mavlink.ports import free_port_plan
from uavbridge.runtime.agents import AgentConfig
from uavbridge.runtime.bus import Bus, BusConfig
from uavbridge.runtime.cores import Mission

log = logging.getLogger(__name__)

MIB = 1024.0 * 1024.0
RSS_GROWTH_FRACTION = 0.10  # verdict: RSS end - start < 10 % of start + 20 MiB
RSS_GROWTH_SLACK_MIB = 20.0
MAX_RATIO = 1.5  # verdict: CPU time per tick and mean state age end/start
ROW_GAP_S = 1.0  # CPU per tick: counted between step rows less than 1 s (10 control periods) apart ...
WARMUP_STEPS = 50  # ... once both rows' vehicles have flown 50 control steps (5 s) of their flight
EDGE_FRACTION = 0.2  # start = first 20 % of the run, end = last 20 %
BUILTINS = ("open", "several", "symmetric-trap")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, default=30.0, help="length of the run (default 30)")
    p.add_argument("--sample-s", type=float, default=10.0, help="seconds between samples (default 10)")
    p.add_argument("--scenarios", default=",".join(BUILTINS),
                   help=f"comma-separated scenarios flown in turn (default {','.join(BUILTINS)})")
    A.add_controller_arguments(p)  # the default: as `uavbridge fly`
    p.add_argument("--speed", type=float, default=1.0, help="SITL speed factor (default 1 = real time)")
    p.add_argument("--json", metavar="FILE", help="write the samples, figures and verdict as JSON")
    p.add_argument("--plot", metavar="FILE", help="PNG of RSS, tick CPU and latency and state age vs time")


# ---------------------------------------------------------------------------- pure figures
def _pct(x, q: float) -> float | None:
    a = np.asarray([v for v in x if v is not None], float)
    return float(np.percentile(a, q)) if a.size else None


def _ratio(end: float | None, start: float | None) -> float | None:
    if end is None or start is None or start <= 0:
        return None
    return end / start


def edge_figures(samples: list[dict], fraction: float = EDGE_FRACTION, period_ms: float = 100.0) -> dict:
    """Start (first ``fraction`` of the run, by time) vs end (last ``fraction``) figures:
    mean RSS, CPU time per tick (the windows' CPU seconds over their rows, pooled), pooled
    p99 tick latency, pooled p99 and max state age, pooled bus p99.

    ``samples``: dicts with ``t_s``, ``rss_mib``, ``sitl_rss_mib``, ``cpu_s`` and
    ``cpu_rows`` (this process's CPU time in flight in the window and the rows it was spent
    over; optional) and (where kept) the raw window arrays ``ticks_us``, ``ages_ms``,
    ``bus_us``."""
    if not samples:
        return {"start": {}, "end": {}, "ratios": {}}
    t_end = samples[-1]["t_s"]
    t_start = samples[0]["t_s"]
    span = max(t_end - t_start, 1e-9)
    first = [s for s in samples if s["t_s"] - t_start <= fraction * span] or samples[:1]
    last = [s for s in samples if t_end - s["t_s"] <= fraction * span] or samples[-1:]

    def pooled(ss: list[dict], key: str) -> list[float]:
        return [float(v) for s in ss for v in s.get(key, ())]

    def figs(ss: list[dict]) -> dict:
        ticks, ages, bus = pooled(ss, "ticks_us"), pooled(ss, "ages_ms"), pooled(ss, "bus_us")
        sitl = [s["sitl_rss_mib"] for s in ss if s.get("sitl_rss_mib") is not None]
        loads = [s["load1"] for s in ss if s.get("load1") is not None]
        cpu = [(s["cpu_s"], s["cpu_rows"]) for s in ss if s.get("cpu_s") is not None]
        cpu_rows = sum(r for _c, r in cpu)
        return {"rss_mib": float(np.mean([s["rss_mib"] for s in ss])),
                "state_age_mean_ms": float(np.mean(ages)) if ages else None,
                # ages come in whole control periods (100 ms) in real time: the share of
                # rows older than one period says more than a p99 that can only jump
                "state_age_over_period_frac": (float(np.mean(np.asarray(ages) > period_ms + 1e-6))
                                               if ages else None),
                "load1": float(np.mean(loads)) if loads else None,
                "sitl_rss_mib": float(np.mean(sitl)) if sitl else None,
                "tick_cpu_us": (1e6 * sum(c for c, _r in cpu) / cpu_rows) if cpu_rows else None,
                "tick_p50_us": _pct(ticks, 50), "tick_p99_us": _pct(ticks, 99),
                "state_age_p99_ms": _pct(ages, 99), "state_age_max_ms": (float(max(ages)) if ages else None),
                "bus_p99_us": _pct(bus, 99), "rows": len(ticks), "samples": len(ss),
                "t_s": [ss[0]["t_s"], ss[-1]["t_s"]]}

    start, end = figs(first), figs(last)
    ratios = {k: _ratio(end[k], start[k]) for k in ("rss_mib", "tick_cpu_us", "tick_p99_us", "state_age_p99_ms",
                                                  "state_age_max_ms", "state_age_mean_ms", "bus_p99_us")}
    return {"start": start, "end": end, "ratios": ratios}


def rss_slope_mib_h(samples: list[dict]) -> float | None:
    """Least-squares slope of RSS against time, MiB per hour."""
    if len(samples) < 2:
        return None
    t_h = np.array([s["t_s"] for s in samples]) / 3600.0
    rss = np.array([s["rss_mib"] for s in samples])
    if np.ptp(t_h) <= 0:
        return None
    return float(np.polyfit(t_h, rss, 1)[0])


def verdict(edges: dict) -> dict:
    """pass = RSS growth < 10 % + 20 MiB and CPU per tick / mean state age end/start < 1.5
    (a ratio that cannot be computed fails: no data is no evidence). The tick is judged by
    its CPU time, not its wall latency (reported, not judged): the latency holds the waits for
    a CPU, which follow the machine's load, not this process. State age is judged
    by its mean: in real time ages come in whole 100 ms periods, so a p99 can only jump
    (100 -> 200 ms once 1 % of rows are a period late, e.g. one starved minute), while a
    creep moves the whole distribution and so the mean."""
    st, en, r = edges["start"], edges["end"], edges["ratios"]
    if not st:
        return {"rss_ok": False, "tick_ok": False, "state_age_ok": False, "pass": False}
    growth = en["rss_mib"] - st["rss_mib"]
    rss_ok = growth < RSS_GROWTH_FRACTION * st["rss_mib"] + RSS_GROWTH_SLACK_MIB
    tick_ok = r.get("tick_cpu_us") is not None and r["tick_cpu_us"] < MAX_RATIO
    age_ok = r["state_age_mean_ms"] is not None and r["state_age_mean_ms"] < MAX_RATIO
    return {"rss_growth_mib": growth, "rss_limit_mib": RSS_GROWTH_FRACTION * st["rss_mib"] + RSS_GROWTH_SLACK_MIB,
            "rss_ok": bool(rss_ok), "tick_ok": bool(tick_ok), "state_age_ok": bool(age_ok),
            "max_ratio": MAX_RATIO, "pass": bool(rss_ok and tick_ok and age_ok)}


# ---------------------------------------------------------------------------- the run
@dataclass
class Window:
    """What the agents reported since the last sample."""

    ticks_us: list[float] = field(default_factory=list)
    ages_ms: list[float] = field(default_factory=list)
    bus_us: list[float] = field(default_factory=list)
    cpu_s: float = 0.0  # this process's CPU time between step rows in flight ...
    cpu_rows: int = 0  # ... and the rows it was spent over
    #: (CPU time, monotonic time, step) at the last row; kept by take()
    last_row: tuple[float, float, int] | None = None

    def add_row(self, row: dict, cpu_s: float, now_s: float) -> None:
        """A step row seen at process CPU time ``cpu_s`` and monotonic time ``now_s``: the
        CPU time since the previous row counts when that row came less than ``ROW_GAP_S``
        before (the same flight in the air, not across a flight's end and the next start) and
        both rows' steps are ``WARMUP_STEPS`` or more (a flight's start: under load its first
        seconds cost up to ~4x a tick, e.g. 6.2 ms against 1.6)."""
        self.ticks_us.append(float(row["tick_us"]))
        if row.get("max_state_age_ms") is not None:
            self.ages_ms.append(float(row["max_state_age_ms"]))
        step = int(row["step"])
        last = self.last_row
        if last is not None and now_s - last[1] < ROW_GAP_S and min(step, last[2]) >= WARMUP_STEPS:
            self.cpu_s += cpu_s - last[0]
            self.cpu_rows += 1
        self.last_row = (cpu_s, now_s, step)

    def take(self) -> "Window":
        w = Window(self.ticks_us, self.ages_ms, self.bus_us, self.cpu_s, self.cpu_rows, self.last_row)
        self.ticks_us, self.ages_ms, self.bus_us, self.cpu_s, self.cpu_rows = [], [], [], 0.0, 0
        return w


def run(args: argparse.Namespace) -> int:
    if not (0 < args.minutes <= 24 * 60):
        raise UserError("--minutes must be in (0, 1440]")
    if not (1.0 <= args.sample_s <= 600):
        raise UserError("--sample-s must be in [1, 600]")
    if not (0 < args.speed <= 100):
        raise UserError("--speed must be in (0, 100]")
    cfg = Config()
    specs = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    if not specs:
        raise UserError("--scenarios: give at least one")
    scenarios = [A.load_one_scenario(s) for s in specs]
    name = A.controller_name(args)
    controllers = {sc.name: A.make_onboard_controller(name, args.k_att, args.k_rep, args.policy, cfg)
                   for sc in scenarios}
    for p in (args.json, args.plot):
        if p and not Path(p).resolve().parent.is_dir():
            raise UserError(f"{p}: no such folder")
    result = asyncio.run(_soak(args, cfg, scenarios, controllers, name))
    _print_table(result, sys.stdout)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    if args.plot:
        plot(result, args.plot)
        print(f"plot: {args.plot}")
    return 0 if result["verdict"]["pass"] else 1


async def _soak(args, cfg: Config, scenarios, controllers: dict, name: str) -> dict:
    me = psutil.Process(os.getpid())
    win = Window()
    samples: list[dict] = []
    flights: list[dict] = []
    state = {"sitl": None, "stop": None}
    t0 = time.monotonic()
    deadline = t0 + args.minutes * 60.0
    bus_cfg = BusConfig(swarm=f"soak{os.getpid()}x{random.randrange(1 << 30)}")
    edge_s = EDGE_FRACTION * args.minutes * 60.0
    first_raw: dict[int, dict] = {}
    # the end window plus slack (the last flight lands after the deadline)
    last_raw: collections.deque = collections.deque(maxlen=int(1.5 * edge_s / args.sample_s) + 6)

    def on_sample(s, recv_ns: int) -> None:
        win.bus_us.append(recv_ns / 1000.0 - s.sent_us)

    def on_row(row: dict) -> None:
        win.add_row(row, time.process_time(), time.monotonic())

    def take_sample() -> None:
        w = win.take()
        sitl_rss = None
        proc = state["sitl"]
        if proc is not None and proc.returncode is None:
            with contextlib.suppress(psutil.Error):
                sitl_rss = psutil.Process(proc.pid).memory_info().rss / MIB
        s = {"t_s": time.monotonic() - t0, "rss_mib": me.memory_info().rss / MIB, "sitl_rss_mib": sitl_rss,
             "cpu_s": w.cpu_s, "cpu_rows": w.cpu_rows,
             "tick_cpu_us": 1e6 * w.cpu_s / w.cpu_rows if w.cpu_rows else None,
             "tick_p50_us": _pct(w.ticks_us, 50), "tick_p99_us": _pct(w.ticks_us, 99),
             "state_age_p99_ms": _pct(w.ages_ms, 99), "state_age_max_ms": max(w.ages_ms) if w.ages_ms else None,
             "bus_p50_us": _pct(w.bus_us, 50), "bus_p99_us": _pct(w.bus_us, 99), "rows": len(w.ticks_us),
             "flights": len(flights), "load1": os.getloadavg()[0]}
        samples.append(s)
        # the raw windows are kept only where the start/end figures need them (first 20 %
        # of the planned run; a bounded ring for the end), as float32: the soak's own
        # bookkeeping must not grow this process's RSS with the run's length
        raw = {"ticks_us": np.asarray(w.ticks_us, np.float32), "ages_ms": np.asarray(w.ages_ms, np.float32),
               "bus_us": np.asarray(w.bus_us, np.float32)}
        if s["t_s"] <= edge_s:
            first_raw[len(samples) - 1] = raw
        last_raw.append((len(samples) - 1, raw))

        def f(x, fmt="{:.0f}"):
            return "-" if x is None else fmt.format(x)

        print(f"[soak {s['t_s'] / 60:5.1f}/{args.minutes:g} min] flights {len(flights):3d}  "
              f"RSS {s['rss_mib']:6.1f} MiB (SITL {f(sitl_rss, '{:.1f}')})  "
              f"tick CPU {f(s['tick_cpu_us'])} us, p50/p99 {f(s['tick_p50_us'])}/{f(s['tick_p99_us'])} us  "
              f"state age p99/max {f(s['state_age_p99_ms'])}/{f(s['state_age_max_ms'])} ms  "
              f"bus p99 {f(s['bus_p99_us'])} us  rows {s['rows']}  load {s['load1']:.1f}", file=sys.stderr, flush=True)

    async def sampler() -> None:
        nxt = time.monotonic() + args.sample_s
        while True:
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
            nxt += args.sample_s
            take_sample()
            if time.monotonic() >= deadline and state["stop"] is not None:
                state["stop"].set()  # the flight in the air lands; no new one starts

    async with Bus(bus_cfg) as bus:
        bus.add_state_listener(on_sample)
        task = asyncio.create_task(sampler())
        try:
            for sc in itertools.cycle(scenarios):
                if time.monotonic() >= deadline:
                    break
                flights.append(await _one_flight(args, cfg, sc, controllers[sc.name], bus, bus_cfg, on_row, state))
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            bus.remove_state_listener(on_sample)
        take_sample()
    raw_of = {**first_raw, **dict(last_raw)}
    edges = edge_figures([{**smp, **raw_of.get(k, {})} for k, smp in enumerate(samples)],
                         period_ms=cfg.kin.dt_s * 1000.0)
    out = {"minutes": args.minutes, "sample_s": args.sample_s, "speed": args.speed, "controller": name,
           "scenarios": [sc.name for sc in scenarios], "flights": flights, **edges,
           "rss_slope_mib_h": rss_slope_mib_h(samples), "verdict": verdict(edges),
           "samples": samples}
    return out


async def _one_flight(args, cfg: Config, sc, controller, bus, bus_cfg, on_row, state: dict) -> dict:
    """One real-time flight of ``sc`` through the shared ``bus`` (fresh SITL process)."""
    mission = Mission.from_scenario(sc, cfg)
    n = mission.consensus.n_uav
    ids = tuple(range(1, n + 1))
    acs = [AgentConfig(i, mission, cfg, lockstep=False, expected_ids=ids) for i in ids]
    stop = asyncio.Event()
    state["stop"] = stop
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="uavbridge-soak-") as tmp:
        d = Path(tmp)
        sc_file = d / "scenario.json"
        sc_file.write_text(json.dumps(sc.to_json()))
        ports = replace(free_port_plan("px4", n), gcs_port=None)
        cmd = sitl_command(str(sc_file), ports, False, args.speed, d / "ports.json")
        async with sitl_process(cmd, d / "sitl.log") as proc:
            state["sitl"] = proc

            async def open_link(i: int):
                return await MavlinkLink.open(ports.agent_url(i), target_system=i)

            def on_agent(agent) -> None:
                agent.step_listeners.append(on_row)

            res = await run_swarm(mission, acs, controller, open_link, bus_cfg, stop, None, bus=bus, on_agent=on_agent)
            state["sitl"] = None
    summary, _ = flight_summary(res.results, mission, cfg)
    state["stop"] = None
    rec = {"scenario": sc.name, "outcome": summary["outcome"], "steps": summary["steps"],
           "landed": all(summary["landed"].values()), "errors": summary["errors"],
           "max_rmse_m": summary["max_rmse_m"], "inter_vehicle_collisions": summary["inter_vehicle_collisions"],
           "wall_s": time.monotonic() - t0}
    log.info("soak flight %s: %s after %d steps", sc.name, rec["outcome"], rec["steps"])
    return rec


# ---------------------------------------------------------------------------- output
def _print_table(r: dict, f) -> None:
    st, en, ra = r["start"], r["end"], r["ratios"]

    def v(x, fmt="{:.1f}"):
        return "-" if x is None else fmt.format(x)

    outcomes = {}
    for fl in r["flights"]:
        outcomes[fl["outcome"]] = outcomes.get(fl["outcome"], 0) + 1
    f.write(f"soak: {r['minutes']:g} min, {len(r['flights'])} flights ({', '.join(f'{k} {n}' for k, n in outcomes.items())}), "
            f"controller {r['controller']}, speed x{r['speed']:g}, {len(r['samples'])} samples\n")
    rows = [("RSS (MiB)", "rss_mib", "{:.1f}"), ("SITL RSS (MiB)", "sitl_rss_mib", "{:.1f}"),
            ("tick CPU (us)", "tick_cpu_us", "{:.0f}"),
            ("tick p50 (us)", "tick_p50_us", "{:.0f}"), ("tick p99 (us)", "tick_p99_us", "{:.0f}"),
            ("state age p99 (ms)", "state_age_p99_ms", "{:.0f}"), ("state age max (ms)", "state_age_max_ms", "{:.0f}"),
            ("state age mean (ms)", "state_age_mean_ms", "{:.1f}"),
            ("rows > 1 period", "state_age_over_period_frac", "{:.2%}"),
            ("bus p99 (us)", "bus_p99_us", "{:.0f}"), ("load avg (1 min)", "load1", "{:.1f}")]
    f.write(f"  {'':20s} {'start (first 20 %)':>19s} {'end (last 20 %)':>16s} {'end/start':>10s}\n")
    for label, k, fmt in rows:
        f.write(f"  {label:20s} {v(st.get(k), fmt):>19s} {v(en.get(k), fmt):>16s} {v(ra.get(k), '{:.2f}'):>10s}\n")
    vd = r["verdict"]
    f.write(f"  RSS slope {v(r['rss_slope_mib_h'], '{:+.2f}')} MiB/h; growth {v(vd.get('rss_growth_mib'), '{:+.1f}')} MiB "
            f"(limit {v(vd.get('rss_limit_mib'), '{:.1f}')})\n")
    f.write(f"verdict: {'PASS' if vd['pass'] else 'FAIL'} (rss {'ok' if vd['rss_ok'] else 'GREW'}, "
            f"tick CPU {'ok' if vd['tick_ok'] else 'CREPT'}, state age {'ok' if vd['state_age_ok'] else 'CREPT'}; "
            f"ratios < {MAX_RATIO})\n")
    f.flush()


def plot(r: dict, path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = r["samples"]
    t_min = [x["t_s"] / 60.0 for x in s]
    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)

    def series(key):
        return [np.nan if x.get(key) is None else x[key] for x in s]

    axes[0].plot(t_min, series("rss_mib"), label="this process (agents + Zenoh)")
    axes[0].plot(t_min, series("sitl_rss_mib"), label="SITL (fresh per flight)")
    axes[0].set_ylabel("RSS (MiB)")
    axes[0].legend(loc="best", fontsize=8)
    axes[1].plot(t_min, series("tick_p99_us"), label="p99")
    axes[1].plot(t_min, series("tick_p50_us"), label="p50")
    axes[1].plot(t_min, series("tick_cpu_us"), label="CPU per tick (judged)")
    axes[1].set_ylabel("tick latency (µs)")
    axes[1].legend(loc="upper left", fontsize=8)
    load = axes[1].twinx()
    load.plot(t_min, series("load1"), color="grey", alpha=0.4, lw=1)
    load.set_ylabel("load avg (1 min)", color="grey")
    axes[2].plot(t_min, series("state_age_p99_ms"), label="p99")
    axes[2].plot(t_min, series("state_age_max_ms"), label="max", alpha=0.6)
    axes[2].set_ylabel("neighbour state age (ms)")
    axes[2].set_xlabel("time (min)")
    axes[2].legend(loc="best", fontsize=8)
    fig.suptitle(f"uavbridge soak: {len(r['flights'])} real-time flights, one Zenoh session "
                 f"({'PASS' if r['verdict']['pass'] else 'FAIL'})")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
