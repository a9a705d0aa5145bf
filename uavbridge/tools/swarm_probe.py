"""One measured window of a ``uavbridge fly``-like swarm, printed as one JSON line.

Run as a script by :mod:`uavbridge.tools.runtime_bench`, once against this tree and once
against the baseline tree (``PYTHONPATH`` picks which ``uavbridge`` is imported), so this
file only uses what both have: ``plan_flight``, the flight loop ``_fly`` and its
one-process deployment ``InProcessSwarm`` (the agents here, the SITL a child process).

The flight is the one ``uavbridge fly --sitl --vehicles N`` flies (``several``, a wedge of
N, the ``apf-escape`` leader): lockstep (the power-on protocol) or real time
(``--speed 1``). The window opens at the first controlled step (the leader agent's
``k0_ms``) or after ``--warmup-max`` s, and closes after ``--seconds`` s or when the
leader's flight ends. Figures of the window: world steps/s (vehicle 1's telemetry clock,
100 ms a step), the CPU of this process + the SITL process (/proc, % of one core), the
agents' tick latency (telemetry in -> setpoint out) p50/p99 over the window's ticks.
Then the process exits at once (SIGKILL to the SITL, or SIGTERM with ``--profile``, so
that its profile is written): the landing is not part of a measurement.

``--profile DIR``: cProfile of this process over the window (agents.prof) and of the
SITL over its whole run (sitl.prof).

``--breakdown``: the CPU time (``time.process_time``) of the agents' parts over the window,
per call and per world step (``"breakdown"`` in the JSON): the decision and its stages, the
MAVLink receive and send paths, the Zenoh sample handler, the publication, the estimates,
the step log. A part the tree does not have is left out. The parts nest (a decision
contains its stages), so they do not add up.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

TICKS = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int | str) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS


def _children() -> list[int]:
    me = os.getpid()
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            if ppid == me:
                out.append(int(d))
    return out


#: (module, attribute path) of the parts ``--breakdown`` times, outermost first
BREAKDOWN = (("uavbridge.runtime.batching", "DecisionBatcher._run"), ("uavbridge.runtime.cores", "_decide_group"),
             ("uavbridge.runtime.cores", "FollowerCore.decide"), ("uavbridge.runtime.cores", "LeaderCore.decide"),
             ("uavbridge.step", "perception"), ("uavbridge.step", "obstacle_motion"),
             ("uavbridge.step", "follower_command"), ("uavbridge.step", "leader_command"),
             ("uavbridge.models.consensus", "follower_control"), ("uavbridge.step", "safety_filter"),
             ("uavbridge.step", "crossing"), ("uavbridge.models.trail", "LeaderTrail.update"),
             ("uavbridge.mavlink.link", "MavlinkLink._on_datagram"), ("uavbridge.mavlink.link", "MavlinkLink._send_setpoint"),
             ("uavbridge.runtime.agents", "Agent.on_sample"), ("uavbridge.runtime.agents", "Agent._publish"),
             ("uavbridge.runtime.agents", "Agent._estimates"), ("uavbridge.runtime.agents", "Agent._log_step"))


class _Breakdown:
    """process_time accumulators wrapped around :data:`BREAKDOWN`, counting while ``on``."""

    def __init__(self) -> None:
        import importlib

        self.on = False
        self.calls: dict[str, int] = {}
        self.cpu_s: dict[str, float] = {}
        for mod_name, path in BREAKDOWN:
            try:
                mod = importlib.import_module(mod_name)
            except ImportError:
                continue
            owner, _, attr = path.rpartition(".")
            holder = getattr(mod, owner, None) if owner else mod
            fn = getattr(holder, attr, None) if holder is not None else None
            if fn is None:
                continue
            name = f"{mod_name.rsplit('.', 1)[-1]}.{path}"
            self.calls[name], self.cpu_s[name] = 0, 0.0
            setattr(holder, attr, self._wrap(fn, name))
        self.inside_s, self.whole_s = self._overhead()

    def _overhead(self, n: int = 20000) -> tuple[float, float]:
        """The timing's own CPU per timed call: what falls between its two clock reads (in
        every part's figure: subtracted) and all of it (in the process's CPU: reported).
        ``time.process_time`` is a system call (~1 µs): against a 2-5 µs part (on_sample,
        N·(N-1) calls a step) it is half the figure."""
        self.calls["_noop"], self.cpu_s["_noop"] = 0, 0.0
        f = self._wrap(lambda: None, "_noop")
        on, self.on = self.on, True
        t = time.process_time()
        for _ in range(n):
            f()
        whole = (time.process_time() - t) / n
        self.on = on
        inside = self.cpu_s.pop("_noop") / self.calls.pop("_noop")
        return inside, whole

    def _wrap(self, fn, name: str):
        clock = time.process_time

        def timed(*a, **kw):
            if not self.on:
                return fn(*a, **kw)
            t = clock()
            try:
                return fn(*a, **kw)
            finally:
                self.cpu_s[name] += clock() - t
                self.calls[name] += 1
        return timed

    def figures(self, steps: int) -> dict:
        """Per part: calls, CPU per call and per world step, less the timing's own CPU
        between its clock reads (a part that contains timed parts still carries their
        whole timing cost); ``_timing``: the timing's whole CPU, in the process's figure."""
        net = {k: max(0.0, self.cpu_s[k] - n * self.inside_s) for k, n in self.calls.items()}
        out = {k: {"calls": n, "us_per_call": 1e6 * net[k] / n if n else None,
                   "ms_per_step": 1e3 * net[k] / steps if steps else None}
               for k, n in self.calls.items()}
        total = sum(self.calls.values())
        out["_timing"] = {"calls": total, "us_per_call": 1e6 * self.whole_s,
                          "ms_per_step": 1e3 * total * self.whole_s / steps if steps else None}
        return out


def _pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    ys = sorted(xs)
    return ys[min(len(ys) - 1, int(round(q / 100.0 * (len(ys) - 1))))]


async def _main(a: argparse.Namespace) -> dict:
    from uavbridge.cli import args as A
    from uavbridge.config import Config
    from uavbridge.flight import ControllerSpec, plan_flight
    from uavbridge.flight import in_process, run
    from uavbridge.flight.plan import with_vehicles
    from uavbridge.scenario import builtin

    swarms: list = []
    init = in_process.InProcessSwarm.__init__

    def capture(self, flight):
        init(self, flight)
        swarms.append(self)

    in_process.InProcessSwarm.__init__ = capture
    if a.profile:
        cmd = run.sitl_command

        def profiled(*args, **kw):
            c = cmd(*args, **kw)
            return [c[0], "-m", "cProfile", "-o", str(Path(a.profile) / "sitl.prof"), *c[1:]]

        run.sitl_command = profiled
    cfg = Config()
    sc = with_vehicles(builtin(a.scenario), a.vehicles)
    ctl = A.make_onboard_controller("apf-escape", None, None, None, cfg)
    plan = plan_flight(sc, ctl, ControllerSpec("apf-escape"), cfg=cfg,
                       speed=None if a.mode == "lockstep" else a.speed,
                       log_dir=Path(a.log), status=False, plot=False)
    flight = asyncio.ensure_future(run._fly(plan))
    t_start = time.monotonic()
    leader = None
    while time.monotonic() - t_start < a.warmup_max and not flight.done():
        if swarms and swarms[0].agents:
            leader = swarms[0].agents.get(1)
            if leader is not None and leader.k0_ms is not None:
                break
        await asyncio.sleep(0.01)
    if flight.done():
        flight.result()
        raise RuntimeError("the flight ended before the window")
    sw = swarms[0]
    leader = sw.agents.get(1)
    sitl = _children()
    link = sw.links[1]
    t0, a0, s0 = time.monotonic(), _cpu_s("self"), sum(_cpu_s(p) for p in sitl)
    ms0 = link.latest.time_boot_ms
    if a.prof is not None:
        a.prof.enable()
    if a.breakdown is not None:
        a.breakdown.on = True
    n0 = {i: len(ag.tick_latency_us) for i, ag in sw.agents.items()}
    while time.monotonic() - t0 < a.seconds and not leader.done.is_set() and not flight.done():
        await asyncio.sleep(0.01)
    t1, a1, s1 = time.monotonic(), _cpu_s("self"), sum(_cpu_s(p) for p in sitl)
    if a.prof is not None:
        a.prof.disable()
    if a.breakdown is not None:
        a.breakdown.on = False
    ms1 = link.latest.time_boot_ms
    ticks = [x for i, ag in sw.agents.items() for x in ag.tick_latency_us[n0.get(i, 0):]]
    wall = t1 - t0
    steps = (ms1 - ms0) // 100
    cpu = (a1 - a0) + (s1 - s0)
    return {"vehicles": a.vehicles, "mode": a.mode, "window_s": wall, "steps": steps,
            "steps_per_s": steps / wall, "cpu_pct_one_core": 100.0 * cpu / wall,
            "agents_cpu_pct": 100.0 * (a1 - a0) / wall, "sitl_cpu_pct": 100.0 * (s1 - s0) / wall,
            "cpu_ms_per_step": 1000.0 * cpu / steps if steps else None,
            "tick_p50_ms": None if not ticks else _pct(ticks, 50) / 1000.0,
            "tick_p99_ms": None if not ticks else _pct(ticks, 99) / 1000.0, "ticks": len(ticks),
            "warmup_s": t0 - t_start, "sitl_pids": sitl,
            **({"breakdown": a.breakdown.figures(steps)} if a.breakdown is not None else {})}


def codec_figures(n: int, steps: int = 300, datagrams: int = 4000) -> dict:
    """``--codec``: the MAVLink paths alone, no flight, no sockets (CPU per call,
    ``time.process_time``). ``emit``: the SITL's ``_emit_step`` of ``n`` lockstep vehicles
    (API and GCS links, their configured rates) with stub transports; ``receive``: a
    :class:`~uavbridge.mavlink.link.MavlinkLink` with a tlog tap taking fresh copies of one
    step's datagram as the SITL sends it (SYSTEM_TIME, OBSTACLE_DISTANCE, ATTITUDE,
    LOCAL_POSITION_NED, GLOBAL_POSITION_INT, POSITION_TARGET_LOCAL_NED)."""
    from sim_sitl import server as S
    from sim_sitl.config import LOCKSTEP, SitlConfig
    from uavbridge.flight.plan import with_vehicles
    from uavbridge.mavlink import protocol as P
    from uavbridge.mavlink.link import MavlinkLink
    from uavbridge.runtime.tlog import TlogWriter
    from uavbridge.scenario import builtin

    class _Stub:
        def sendto(self, data, addr) -> None:
            pass

        def is_closing(self) -> bool:
            return False

    srv = S.SitlServer(SitlConfig(n_vehicles=n, clock=LOCKSTEP), with_vehicles(builtin("several"), n))
    for v in srv.vehicles:
        links = (S.VehicleLink(srv, v, "api", ("127.0.0.1", 9)), S.VehicleLink(srv, v, "gcs", ("127.0.0.1", 9)))
        for lk in links:
            lk.transport = _Stub()
        srv.links.append(links)
    for k in range(20):
        srv.step_index = k
        srv._emit_step()
    t = time.process_time()
    for k in range(20, 20 + steps):
        srv.step_index = k
        srv._emit_step()
    emit_ms = 1e3 * (time.process_time() - t) / steps

    out: list[bytes] = []
    mav = P.new_codec(out.append, 1, 1)
    ms = 12345
    mav.system_time_send(1_700_000_000_000_000, ms)
    mav.obstacle_distance_send(ms * 1000, 0, [500 + i for i in range(72)], 0, 20, 1000, 5.0, 0.0, 1)
    mav.attitude_send(ms, 0.0, 0.0, 1.2, 0.0, 0.0, 0.1)
    mav.local_position_ned_send(ms, 1.0, 2.0, -10.0, 0.5, 0.3, 0.0)
    mav.global_position_int_send(ms, 473977420, 85455940, 500000, 10000, 50, 30, 0, 4500)
    mav.position_target_local_ned_send(ms, 1, 0, 0, 0, 0, 0.5, 0.3, 0, 0, 0, 0, 0, 0.1)
    step = b"".join(out)

    async def receive() -> float:
        link = MavlinkLink(source_system=245, source_component=191, target_system=1, signing_key=None,
                           stream_hz=20.0, stale_s=0.5, link_timeout_s=3.0)
        with tempfile.TemporaryDirectory() as d:
            tlog = TlogWriter(Path(d) / "v.tlog")
            link.tap = tlog.tap
            copies = [bytes(bytearray(step)) for _ in range(datagrams)]
            for c in copies[:100]:
                link._on_datagram(c, ("127.0.0.1", 9))
            t0 = time.process_time()
            for c in copies:
                link._on_datagram(c, ("127.0.0.1", 9))
            dt = time.process_time() - t0
            tlog.close()
        return 1e6 * dt / datagrams

    return {"vehicles": n, "emit_ms_per_step": emit_ms, "emit_us_per_vehicle": 1e3 * emit_ms / n,
            "receive_us_per_datagram": asyncio.run(receive())}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--vehicles", type=int, required=True)
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--warmup-max", type=float, default=120.0)
    p.add_argument("--speed", type=float, default=1.0)
    p.add_argument("--scenario", default="several")
    p.add_argument("--log", default=None)
    p.add_argument("--profile", default=None)
    p.add_argument("--breakdown", action="store_true")
    p.add_argument("--codec", action="store_true", help="the MAVLink paths alone (codec_figures), no flight")
    a = p.parse_args()
    if a.codec:
        print(json.dumps(codec_figures(a.vehicles)), flush=True)
        return
    a.log = a.log or tempfile.mkdtemp(prefix="uavbridge-probe-")
    import logging

    logging.basicConfig(level=logging.ERROR)
    asyncio.run(_entry(a))


async def _entry(a: argparse.Namespace) -> None:
    """Measure, stop the SITL, print, exit at once: the flight's own teardown (landing
    every vehicle) is never waited for."""
    prof = None
    if a.profile:
        import cProfile

        Path(a.profile).mkdir(parents=True, exist_ok=True)
        prof = cProfile.Profile(time.process_time)  # CPU time: the machine may be busy
    a.prof = prof
    a.breakdown = _Breakdown() if a.breakdown else None
    try:
        out = await _main(a)
    except Exception as exc:  # one line for the bench, never a traceback
        out = {"error": f"{type(exc).__name__}: {exc}"}
    if prof is not None:
        prof.dump_stats(str(Path(a.profile) / "agents.prof"))
    sig = signal.SIGTERM if a.profile else signal.SIGKILL
    kids = _children()
    for pid in kids:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + (30 if a.profile else 5)
    for pid in kids:
        while time.monotonic() < deadline:
            try:
                if os.waitpid(pid, os.WNOHANG)[0]:
                    break
            except ChildProcessError:
                break
            time.sleep(0.05)
    print(json.dumps(out), flush=True)
    os._exit(0)


if __name__ == "__main__":
    main()
