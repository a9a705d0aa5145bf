"""MAVProxy (non-interactive daemon) on the swarm's GCS port sees every vehicle and writes
a .tlog that mavlogdump.py reads back."""

from __future__ import annotations

import asyncio
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.expensive, pytest.mark.timeout(120)]


def _tool(name: str) -> list[str]:
    exe = Path(sys.executable).parent / name
    if not exe.exists():
        raise AssertionError(f"{name} not installed next to {sys.executable} (dev dependency MAVProxy/pymavlink)")
    return [sys.executable, str(exe)]


async def test_mavproxy_logs_the_swarm(sitl_factory, tmp_path):
    n = 3
    srv = await sitl_factory(n)
    tlog = tmp_path / "swarm.tlog"
    cmd = _tool("mavproxy.py") + [f"--master=udpin:127.0.0.1:{srv.cfg.gcs_port}", "--daemon", "--non-interactive",
                                  f"--logfile={tlog}", f"--state-basedir={tmp_path}", "--default-modules=",
                                  "--streamrate=-1"]
    env = dict(os.environ, HOME=str(tmp_path))
    proc = await asyncio.create_subprocess_exec(*cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                                stderr=subprocess.STDOUT, env=env, cwd=tmp_path)
    try:
        # let it log >= 3 heartbeat periods while the SITL streams to the GCS port
        await asyncio.sleep(4.0)
        assert proc.returncode is None, "MAVProxy exited early"
    finally:
        if proc.returncode is None:
            proc.send_signal(signal.SIGINT)
            try:
                await asyncio.wait_for(proc.wait(), 10)
            except asyncio.TimeoutError:
                proc.kill()
                await proc.wait()
        out = (await proc.stdout.read()).decode(errors="replace") if proc.stdout else ""
    assert tlog.exists() and tlog.stat().st_size > 0, f"no tlog written; MAVProxy said:\n{out[-2000:]}"

    dump = await asyncio.create_subprocess_exec(*_tool("mavlogdump.py"), "--types", "HEARTBEAT,GLOBAL_POSITION_INT",
                                                "--show-source", str(tlog), stdout=subprocess.PIPE,
                                                stderr=subprocess.STDOUT)
    text = (await asyncio.wait_for(dump.communicate(), 60))[0].decode(errors="replace")
    assert dump.returncode == 0, text[-2000:]
    srcs = {int(s) for s in re.findall(r"srcSystem=(\d+)", text)}
    assert srcs >= set(range(1, n + 1)), f"vehicles seen in the tlog: {sorted(srcs)}"
    assert text.count("HEARTBEAT") >= 2 * n
    assert "GLOBAL_POSITION_INT" in text


class _Console:
    """MAVProxy's interactive console over pipes: commands in, output lines with their
    arrival time out; waits are on the lines, never on the clock alone."""

    def __init__(self, proc) -> None:
        self.proc = proc
        self.lines: list[tuple[float, str]] = []
        self._new = asyncio.Event()
        self._task = asyncio.ensure_future(self._read())

    async def _read(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            raw = await self.proc.stdout.readline()
            if not raw:
                return
            self.lines.append((loop.time(), raw.decode(errors="replace").rstrip()))
            self._new.set()

    def send(self, cmd: str) -> None:
        self.proc.stdin.write((cmd + "\n").encode())

    async def until(self, pattern: str, timeout_s: float, since: int = 0) -> tuple[float, re.Match]:
        deadline = asyncio.get_running_loop().time() + timeout_s
        rx = re.compile(pattern)
        seen = since
        while True:
            for t, line in self.lines[seen:]:
                m = rx.search(line)
                if m:
                    return t, m
            seen = len(self.lines)
            left = deadline - asyncio.get_running_loop().time()
            if left <= 0:
                text = "\n".join(l for _, l in self.lines[-40:])
                raise AssertionError(f"MAVProxy never printed /{pattern}/ within {timeout_s} s; last lines:\n{text}")
            self._new.clear()
            try:
                await asyncio.wait_for(self._new.wait(), left)
            except asyncio.TimeoutError:
                pass


async def test_mavproxy_ground_station_session(sitl_factory, tmp_path):
    """MAVProxy with its default modules (wp, fence, ftp, param, arm, mode, cmdlong...) on
    the GCS port of an ArduPilot-personality swarm: no fence breach on connect, the
    parameter fetch falls back from FTP at once, `wp load` / `wp list`, `mode`, `arm
    throttle`, `takeoff`."""
    srv = await sitl_factory(2, autopilot="ardupilot")
    wpl = tmp_path / "mission.txt"
    wpl.write_text("QGC WPL 110\n"
                   "0\t1\t0\t16\t0\t0\t0\t0\t47.397742\t8.545594\t488.0\t1\n"
                   "1\t0\t3\t16\t0\t0\t0\t0\t47.398000\t8.546000\t10.0\t1\n"
                   "2\t0\t3\t16\t0\t0\t0\t0\t47.398300\t8.546500\t12.0\t1\n")
    cmd = _tool("mavproxy.py") + [f"--master=udpin:127.0.0.1:{srv.cfg.gcs_port}", "--target-system=1",
                                  f"--state-basedir={tmp_path}", "--streamrate=-1"]
    env = dict(os.environ, HOME=str(tmp_path))
    proc = await asyncio.create_subprocess_exec(*cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                                stderr=subprocess.STDOUT, env=env, cwd=tmp_path)
    con = _Console(proc)
    try:
        t_seen, _ = await con.until(r"Detected vehicle 1:1", 30)
        t_params, m = await con.until(r"Received (\d+) parameters", 30)
        assert int(m.group(1)) == len(srv.vehicles[0].params)
        # FTP is NAKed at once (sim_sitl.ftp): no FTP timeout before the PARAM protocol
        print(f"MAVProxy: {m.group(1)} parameters {t_params - t_seen:.1f} s after it detected vehicle 1")
        assert t_params - t_seen < 5.0, f"parameters after {t_params - t_seen:.1f} s"
        await con.until(r"fence present", 5)

        n = len(con.lines)
        con.send(f"wp load {wpl}")
        await con.until(r"Sent all 3 waypoints", 20, since=n)
        await con.until(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED", 10, since=n)
        assert [it.z for it in srv.vehicles[0].mission.items] == [488.0, 10.0, 12.0]
        assert srv.vehicles[1].mission.items == []  # the copies other sockets got were not routed again
        n = len(con.lines)
        con.send("wp list")
        await con.until(r"Requesting 3 waypoints", 10, since=n)
        _, m = await con.until(r"16 3 (47\.398\d+) (8\.546\d+) 12\.0", 20, since=n)
        assert (float(m.group(1)), float(m.group(2))) == pytest.approx((47.3983, 8.5465), abs=1e-7)
        await con.until(r"Saved 3 waypoints", 20, since=n)

        n = len(con.lines)
        con.send("mode guided")
        await con.until(r"DO_SET_MODE: ACCEPTED|Mode GUIDED", 10, since=n)
        con.send("arm throttle")
        await con.until(r"COMPONENT_ARM_DISARM: ACCEPTED", 10, since=n)
        con.send("takeoff 5")
        await con.until(r"NAV_TAKEOFF: ACCEPTED", 10, since=n)
        for _ in range(400):
            if srv.vehicles[0].down_m <= -4.99:
                break
            await asyncio.sleep(0.05)
        assert srv.vehicles[0].down_m <= -4.99 and srv.vehicles[0].mode == "guided"
        text = "\n".join(line for _, line in con.lines)
        assert "fence breach" not in text
        assert "NAV_TAKEOFF: FAILED" not in text  # each command ran once (sim_sitl.dedupe)
        assert srv.stats()["commands"] >= 3 and not srv.vehicles[1].armed
    finally:
        if proc.returncode is None:
            proc.send_signal(signal.SIGINT)
            try:
                await asyncio.wait_for(proc.wait(), 10)
            except asyncio.TimeoutError:
                proc.kill()
                await proc.wait()
        con._task.cancel()
