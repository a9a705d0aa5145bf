"""A `uavbridge fly` killed with SIGKILL (no handler runs) leaves no SITL behind: the SITL
watches its parent (`--parent-pid`) and stops once it is re-parented."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import psutil
import pytest


@pytest.mark.expensive
def test_sigkilled_fly_leaves_no_orphan_sitl(tmp_path):
    log = tmp_path / "log"
    fly = subprocess.Popen([sys.executable, "-m", "uavbridge", "fly", "--sitl", "--speed", "1", "--controller",
                            "apf-escape", "--no-status", "--no-plot", "--log", str(log)],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        sitl = []
        while time.monotonic() < deadline and not sitl:
            time.sleep(0.2)
            sitl = [c for c in psutil.Process(fly.pid).children()
                    if "sim_sitl" in " ".join(c.cmdline())] if fly.poll() is None else []
            sitl = sitl if (log / "sitl_ports.json").exists() else []
        assert sitl, "the SITL never came up"
        fly.send_signal(signal.SIGKILL)
        fly.wait(10)
        gone, alive = psutil.wait_procs(sitl, timeout=15)
        assert not alive, "the SITL outlived its SIGKILLed parent"
    finally:  # whatever is left of the flight's process group
        try:
            os.killpg(fly.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
