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
