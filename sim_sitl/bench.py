"""`uavbridge bench sitl`: SITL figures (not timed tests), each next to a baseline
measured in the same run.

* realtime: N vehicles streaming at the documented rates, each receiving 50 Hz setpoints
  from a client; the SITL process's CPU (% of one core = CPU time / wall time, read from
  /proc) next to the same SITL idle (no clients); setpoint -> telemetry round trip (send
  of a setpoint -> arrival of the first POSITION_TARGET_LOCAL_NED carrying it or a newer
  one, i.e. the telemetry of the world step that flew it) median and p99, next to the PING
  round trip through the same socket (the floor without the 100 ms step quantum).
* lockstep: world steps/s for N vehicles driven by a minimal client that answers every
  LOCAL_POSITION_NED at once, next to the bare world step (``SitlServer.step``, no I/O).

The SITL runs as its own process (``python -m sim_sitl``), the clients in this one.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from uavbridge.errors import UserError
from uavbridge.mavlink import ports
from uavbridge.mavlink.endpoints import PortPlan


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, default=6, help="vehicles (default 6)")
    p.add_argument("--seconds", type=float, default=10.0, help="realtime measurement window, s (default 10)")
    p.add_argument("--setpoint-hz", type=float, default=50.0, help="setpoint rate per vehicle (default 50)")
    p.add_argument("--lockstep-steps", type=int, default=600, help="lockstep steps to time (default 600)")
    p.add_argument("--only", choices=("realtime", "lockstep"), help="run one part only")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line of stdout")


def _free_plan(n: int) -> PortPlan:
    """A PX4 port plan of n vehicles on free ports."""
    try:
        return ports.free_port_plan("px4", n)
    except OSError as exc:
        raise UserError(str(exc)) from None


def _cpu_s(pid: int) -> float:
    """utime + stime of a process, s (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _spawn(plan: PortPlan, *extra: str) -> tuple[subprocess.Popen, Path]:
    tmp = Path(tempfile.mkdtemp(prefix="uavbridge-bench-"))
    ports = tmp / "ports.json"
    proc = subprocess.Popen([sys.executable, "-m", "sim_sitl", "-n", str(plan.n_vehicles), *plan.to_argv(),
                             "--scenario", "open", "--ports-file", str(ports), *extra],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 30
    while not ports.exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise UserError("the SITL process did not start")
        time.sleep(0.05)
    return proc, ports


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


async def _prepare(links) -> None:
    async def up(link) -> None:  # arm then take off at once: auto-disarm runs on simulated time
        await link.wait_heartbeat(10)
        await link.arm()
        await link.takeoff(3.0, timeout_s=60)

    await asyncio.gather(*(up(link) for link in links))


async def _realtime(n: int, seconds: float, sp_hz: float, bar: tqdm) -> dict:
    from uavbridge.mavlink.link import MavlinkLink

    if not Path("/proc/self/stat").exists():
        raise UserError("the CPU figure needs /proc (Linux)")
    plan = _free_plan(n)
    # baseline: the same SITL with nobody listening or sending
    proc, _ = _spawn(plan)
    try:
        await asyncio.sleep(2.0)
        c0, t0 = _cpu_s(proc.pid), time.monotonic()
        await asyncio.sleep(min(seconds, 5.0))
        idle_pct = 100.0 * (_cpu_s(proc.pid) - c0) / (time.monotonic() - t0)
    finally:
        _stop(proc)
    bar.update(1)

    proc, _ = _spawn(plan)
    links = []
    try:
        links = [await MavlinkLink.open(plan.agent_url(i), target_system=i, stream_hz=sp_hz, stale_s=5.0)
                 for i in range(1, n + 1)]
        await _prepare(links)
        for link in links:
            link.set_velocity_setpoint((0.0, 0.0), 0.0)
            await link.start_offboard()
        # latency probe: every setpoint carries a tagged vx; the POSITION_TARGET_LOCAL_NED that
        # echoes a tag answers that setpoint and every earlier one it superseded
        pending: list[list[tuple[int, float]]] = [[] for _ in links]
        lat: list[float] = []
        for link in links:
            link.decoded_ids = None  # the hooks below read POSITION_TARGET_LOCAL_NED and PING
        orig = [link._handle for link in links]

        def hook(i: int):
            def handle(m):
                if m.get_type() == "POSITION_TARGET_LOCAL_NED":
                    tag = int(round((m.vx - 1.0) * 1000))
                    q = pending[i]
                    hit = max((j for j, (sq, _t) in enumerate(q) if sq % 1000 == tag), default=None)
                    if hit is not None:
                        now = time.perf_counter()
                        lat.extend(now - t for _sq, t in q[:hit + 1])
                        del q[:hit + 1]
                orig[i](m)
            return handle

        for i, link in enumerate(links):
            link._handle = hook(i)  # bench-only tap on the receive path
        seq = 0
        stop_at = time.monotonic() + seconds
        c0, t0 = _cpu_s(proc.pid), time.monotonic()
        period = 1.0 / sp_hz
        nxt = time.monotonic()
        while time.monotonic() < stop_at:
            seq += 1
            vx = 1.0 + (seq % 1000) / 1000.0
            now = time.perf_counter()
            for i, link in enumerate(links):
                pending[i].append((seq, now))
                del pending[i][:-500]
                link.set_velocity_setpoint((vx, 0.0), 0.0)
                link._send_setpoint(vx, 0.0, 0.0, 0)
            nxt += period
            await asyncio.sleep(max(0.0, nxt - time.monotonic()))
        cpu_pct = 100.0 * (_cpu_s(proc.pid) - c0) / (time.monotonic() - t0)
        bar.update(1)
        # PING round trip through the same sockets (the transport's own floor)
        ping: list[float] = []
        for k in range(50):
            link = links[k % n]
            fut = asyncio.get_running_loop().create_future()
            prev = link._handle

            def on_ping(m, fut=fut, prev=prev):
                if m.get_type() == "PING" and not fut.done():
                    fut.set_result(time.perf_counter())
                prev(m)

            link._handle = on_ping
            t = time.perf_counter()
            link._mav.ping_send(int(t * 1e6), k, 0, 0)
            try:
                ping.append(await asyncio.wait_for(fut, 2.0) - t)
            except asyncio.TimeoutError:
                pass
            link._handle = prev
        tx_total = sum(link.stats["setpoints_sent"] for link in links)
    finally:
        for link in links:
            await link.close()
        _stop(proc)
    bar.update(1)
    lat_ms = np.asarray(lat) * 1000
    ping_ms = np.asarray(ping) * 1000
    return {
        "vehicles": n, "seconds": seconds, "setpoint_hz": sp_hz,
        "setpoints_sent_per_s": tx_total / seconds,
        "sitl_cpu_pct_one_core": cpu_pct, "sitl_idle_cpu_pct_one_core": idle_pct,
        "latency_setpoint_to_telemetry_ms_median": float(np.median(lat_ms)) if lat else math.nan,
        "latency_setpoint_to_telemetry_ms_p99": float(np.percentile(lat_ms, 99)) if lat else math.nan,
        "latency_samples": len(lat),
        "ping_rtt_ms_median": float(np.median(ping_ms)) if ping else math.nan,
    }


class _MinimalAgent(asyncio.DatagramProtocol):
    """The leanest lockstep client: finds LOCAL_POSITION_NED frames by their header bytes
    and answers each with a SET_POSITION_TARGET_LOCAL_NED stamped with its time_boot_ms."""

    LPN_ID = 32

    def __init__(self, sysid: int) -> None:
        from pymavlink.dialects.v20 import common as mavlink2

        self.sysid = sysid
        self.mav = mavlink2.MAVLink(None, srcSystem=245, srcComponent=191)
        self.M = mavlink2
        self.transport = None
        self.last_ms = -1
        self.answered = 0

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        i, n = 0, len(data)
        while i + 12 <= n:
            if data[i] != 0xFD:
                i += 1
                continue
            ln = data[i + 1]
            sig = 13 if data[i + 2] & 1 else 0
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            if msgid == self.LPN_ID and data[i + 5] == self.sysid:  # a shared API port carries others' too
                pay = bytes(data[i + 10:i + 10 + min(ln, 4)]).ljust(4, b"\0")
                ms = int.from_bytes(pay, "little")
                if ms > self.last_ms:
                    self.last_ms = ms
                    m = self.M.MAVLink_set_position_target_local_ned_message(
                        ms, self.sysid, 1, self.M.MAV_FRAME_LOCAL_NED, 0x05C7, 0, 0, 0, 5.0, 0, 0, 0, 0, 0, 0, 0.1)
                    self.transport.sendto(m.pack(self.mav), addr)
                    self.answered += 1
            i += 12 + ln + sig


async def _lockstep_run(n: int, steps: int, minimal: bool) -> tuple[float, int]:
    """(world steps/s, steps timed) with MavlinkLink agents or minimal ones.

    The SITL runs the power-on lockstep protocol (``--lockstep-expect n``), as ``fly``
    does: from the first step every vehicle's agent answers every step, so arming,
    take-off and the mode change run on the vehicle clock and no wall-clock stream has
    to be "live" (the machine's load cannot refuse OFFBOARD)."""
    from uavbridge.mavlink.link import MavlinkLink

    plan = _free_plan(n)
    proc, _ = _spawn(plan, "--lockstep", "--lockstep-expect", str(n), "--speed", "20")
    links = []
    agents: list[_MinimalAgent] = []
    transports = []
    tasks: list[asyncio.Task] = []
    done = asyncio.Event()
    flying = asyncio.Event()
    try:
        links = [await MavlinkLink.open(plan.agent_url(i), target_system=i, stale_s=30.0) for i in range(1, n + 1)]

        async def answer(link) -> None:  # every step, from power-on: zero until flying
            link.stream_enabled = False
            last = -1
            while not done.is_set():
                t = await link.next_telemetry(newer_than_ms=last, timeout_s=60)
                last = t.time_boot_ms
                await link.send_velocity_setpoint((5.0, 0.0) if flying.is_set() else (0.0, 0.0), 0.1 if flying.is_set() else 0.0,
                                                  time_boot_ms=last)

        tasks = [asyncio.create_task(answer(link)) for link in links]
        await _prepare(links)
        await asyncio.gather(*(link.start_offboard(timeout_s=30) for link in links))
        if minimal:
            # hand each vehicle's API port over to a minimal agent (the waiting step's
            # telemetry is re-sent to who has not answered, so the hand-over loses nothing)
            done.set()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            tasks = []
            loop = asyncio.get_running_loop()
            ports = [link.local_port for link in links]
            for link in links:
                await link.close()
            links = []
            for i, port in enumerate(ports, start=1):
                tr, ag = await loop.create_datagram_endpoint(lambda i=i: _MinimalAgent(i), local_addr=("127.0.0.1", port))
                transports.append(tr)
                agents.append(ag)
            deadline = time.monotonic() + 60
            while min(a.answered for a in agents) < 5:  # the first samples after the hand-over
                if time.monotonic() > deadline:
                    raise UserError("lockstep bench: the minimal agents got no telemetry after the hand-over")
                await asyncio.sleep(0.05)
            probe = lambda: agents[0].last_ms  # noqa: E731
        else:
            flying.set()
            probe = lambda: links[0].latest.time_boot_ms  # noqa: E731
        await asyncio.sleep(0.5)
        k0, t0 = probe(), time.perf_counter()
        while probe() < k0 + steps * 100:
            await asyncio.sleep(0.005)
        dt = time.perf_counter() - t0
        k1 = probe()
    finally:
        done.set()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        for link in links:
            await link.close()
        for tr in transports:
            tr.close()
        _stop(proc)
    return (k1 - k0) / 100 / dt, (k1 - k0) // 100


async def _lockstep(n: int, steps: int, bar: tqdm) -> dict:
    from sim_sitl.config import SitlConfig
    from sim_sitl.server import SitlServer
    from uavbridge.scenario import builtin

    # baseline: the bare world step, no I/O
    srv = SitlServer(SitlConfig(n_vehicles=n, gcs_port=None), builtin("several"))
    for v in srv.vehicles:
        v.arm(True, False, 0.0)
        v.takeoff(3.0, 0.0)
    for _ in range(20):
        srv.step()
    t0 = time.perf_counter()
    for _ in range(steps):
        srv.step()
    bare = steps / (time.perf_counter() - t0)
    minimal, n_steps = await _lockstep_run(n, steps, minimal=True)
    bar.update(1)
    link_rate, n_link = await _lockstep_run(n, steps, minimal=False)
    bar.update(1)
    return {"vehicles": n, "steps": n_steps, "lockstep_steps_per_s": minimal,
            "lockstep_steps_per_s_mavlinklink_agents": link_rate, "bare_world_steps_per_s": bare,
            "lockstep_over_bare": minimal / bare}


def run(args: argparse.Namespace) -> int:
    if args.vehicles < 1 or args.seconds <= 0 or args.setpoint_hz <= 0 or args.lockstep_steps < 10:
        raise UserError("need --vehicles >= 1, --seconds > 0, --setpoint-hz > 0, --lockstep-steps >= 10")
    out: dict = {}
    parts = [args.only] if args.only else ["realtime", "lockstep"]
    bar = tqdm(total=(3 if "realtime" in parts else 0) + (2 if "lockstep" in parts else 0),
               desc="bench sitl", file=sys.stderr, leave=False)
    if "realtime" in parts:
        out["realtime"] = asyncio.run(_realtime(args.vehicles, args.seconds, args.setpoint_hz, bar))
    if "lockstep" in parts:
        out["lockstep"] = asyncio.run(_lockstep(args.vehicles, args.lockstep_steps, bar))
    bar.close()
    if "realtime" in out:
        rt = out["realtime"]
        print(f"realtime, {rt['vehicles']} vehicles, {rt['setpoint_hz']:.0f} Hz setpoints each "
              f"({rt['setpoints_sent_per_s']:.0f}/s in all), {rt['seconds']:.0f} s:")
        print(f"  SITL CPU {rt['sitl_cpu_pct_one_core']:.1f} % of one core "
              f"(idle, no clients: {rt['sitl_idle_cpu_pct_one_core']:.1f} %; target < 15 %)")
        print(f"  setpoint -> telemetry round trip: median {rt['latency_setpoint_to_telemetry_ms_median']:.1f} ms, "
              f"p99 {rt['latency_setpoint_to_telemetry_ms_p99']:.1f} ms over {rt['latency_samples']} samples "
              f"(PING round trip {rt['ping_rtt_ms_median']:.2f} ms; the world steps every 100 ms)")
    if "lockstep" in out:
        ls = out["lockstep"]
        print(f"lockstep, {ls['vehicles']} vehicles, minimal client: {ls['lockstep_steps_per_s']:.0f} world steps/s "
              f"over {ls['steps']} steps (target >= 300); bare world step {ls['bare_world_steps_per_s']:.0f}/s "
              f"(ratio {ls['lockstep_over_bare']:.2f}); with MavlinkLink agents "
              f"{ls['lockstep_steps_per_s_mavlinklink_agents']:.0f} steps/s")
    if args.json:
        print(json.dumps(out, sort_keys=True))
    return 0
