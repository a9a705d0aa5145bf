"""The bundled SITL as a child process of the flight (``python -m sim_sitl``)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
from pathlib import Path

from uavbridge.mavlink.endpoints import PortPlan

#: lockstep: sim speed while no agent is attached (the SITL's free run: before the first
#: agent and after the last landing; from power-on to disarm the agents are the clock)
LOCKSTEP_FREE_SPEED = 20.0


def sitl_command(sc_spec: str, ports: PortPlan, lockstep: bool, speed: float, ports_file: Path,
                 signing_key_file: str | None = None, airframe: str = "unicycle") -> list[str]:
    """The argv of a SITL of ``ports.n_vehicles`` vehicles of ``ports.autopilot`` flying
    ``sc_spec`` on the port plan ``ports`` with ``airframe``; it writes its ports to
    ``ports_file`` and stops when this process is gone (``--parent-pid``)."""
    n = ports.n_vehicles
    cmd = [sys.executable, "-m", "sim_sitl", "--scenario", sc_spec, "-n", str(n), "--autopilot", ports.autopilot,
           "--host", ports.host, *ports.to_argv(), "--speed", str(speed),
           "--ports-file", str(ports_file), "--parent-pid", str(os.getpid()), "--airframe", airframe]
    if signing_key_file:
        cmd += ["--signing-key-file", str(signing_key_file)]
    # lockstep: every vehicle's agent is attached from power-on (the world waits for all n)
    return cmd + (["--lockstep", "--lockstep-expect", str(n)] if lockstep else [])


@contextlib.asynccontextmanager
async def sitl_process(cmd: list[str], log_path: Path):
    """The SITL as a child process (stdout/stderr appended to ``log_path``); SIGTERM
    (then SIGKILL) on the way out."""
    with open(log_path, "ab") as errf:
        proc = await asyncio.create_subprocess_exec(*cmd, stdout=errf, stderr=errf, stdin=subprocess.DEVNULL)
        try:
            yield proc
        finally:
            await terminate(proc)


async def terminate(proc: asyncio.subprocess.Process, timeout_s: float = 5.0) -> None:
    """SIGTERM a child still running, SIGKILL it after ``timeout_s``, and reap it."""
    if proc.returncode is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            await asyncio.wait_for(proc.wait(), timeout_s)
        except TimeoutError:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            await proc.wait()
