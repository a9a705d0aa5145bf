"""The bundled SITL as a child process of the flight (``python -m sim_sitl``)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from uavbridge.mavlink.endpoints import PortPlan

#: lockstep: sim speed while no agent is attached (the SITL's free run: before the first
#: agent and after the last landing; from power-on to disarm the agents are the clock)
LOCKSTEP_FREE_SPEED = 20.0


def sitl_command(sc_spec: str, ports: PortPlan, lockstep: bool, speed: float, ports_file: Path,
                 signing_key_file: str | None = None, airframe: str = "unicycle", realistic_frames: bool = False,
                 home: str | None = None) -> list[str]:
    """The argv of a SITL of ``ports.n_vehicles`` vehicles of ``ports.autopilot`` flying
    ``sc_spec`` on the port plan ``ports`` with ``airframe``; it writes its ports to
    ``ports_file`` and stops when this process is gone (``--parent-pid``).
    ``realistic_frames``: each vehicle its own origin and boot clock (else one shared
    origin and clock: bit-exact with the offline simulator); ``home``: ``LAT,LON,ALT`` of
    the world's origin (the mission origin)."""
    n = ports.n_vehicles
    cmd = [sys.executable, "-m", "sim_sitl", "--scenario", sc_spec, "-n", str(n), "--autopilot", ports.autopilot,
           "--host", ports.host, *ports.to_argv(), "--speed", str(speed),
           "--ports-file", str(ports_file), "--parent-pid", str(os.getpid()), "--airframe", airframe]
    cmd += ["--separate-origins", "--stagger-boot"] if realistic_frames else ["--shared-origin", "--no-stagger-boot"]
    if home is not None:
        cmd += ["--home", home]
    if signing_key_file:
        cmd += ["--signing-key-file", str(signing_key_file)]
    # lockstep: every vehicle's agent is attached from power-on (the world waits for all n)
    return cmd + (["--lockstep", "--lockstep-expect", str(n)] if lockstep else [])


#: the longest a SITL may take to bind its sockets (a whole loaded machine's worth; on an
#: idle one it is up in about a second)
SITL_START_TIMEOUT_S = 120.0


@contextlib.asynccontextmanager
async def sitl_process(cmd: list[str], log_path: Path, ready_file: Path | None = None):
    """The SITL as a child process (stdout/stderr appended to ``log_path``); SIGTERM
    (then SIGKILL) on the way out. ``ready_file``: the ``--ports-file`` it writes once its
    sockets are bound; entering returns only then (see :func:`wait_until_up`)."""
    if ready_file is not None:
        ready_file.unlink(missing_ok=True)  # a previous flight's in the same folder
    with open(log_path, "ab") as errf:
        proc = await asyncio.create_subprocess_exec(*cmd, stdout=errf, stderr=errf, stdin=subprocess.DEVNULL)
        try:
            if ready_file is not None:
                await wait_until_up(proc, ready_file, log_path)
            yield proc
        finally:
            await terminate(proc)


async def wait_until_up(proc: asyncio.subprocess.Process, ready_file: Path, log_path: Path,
                        timeout_s: float = SITL_START_TIMEOUT_S) -> None:
    """Until the SITL wrote ``ready_file`` (its sockets are bound), so that the agents'
    own waits (a HEARTBEAT within 10 s) start when there is a vehicle to hear, however long
    the start took on a loaded machine. RuntimeError when it exits first or is not up
    within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not ready_file.exists():
        if proc.returncode is not None:
            raise RuntimeError(f"the SITL exited (status {proc.returncode}) before it was up; see {log_path}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"the SITL was not up within {timeout_s:.0f} s; see {log_path}")
        await asyncio.sleep(0.02)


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
