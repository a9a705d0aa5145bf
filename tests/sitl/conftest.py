"""Shared fixtures for the SITL / MAVLink link tests: free loopback ports and a SITL
factory that cleans up after itself."""

from __future__ import annotations

import pytest
from sitl_helpers import free_port_block, free_udp_port, open_scenario

from sim_sitl.config import SitlConfig
from sim_sitl.server import SitlServer
from uavbridge.scenario import Scenario


@pytest.fixture
async def sitl_factory():
    """``await make(n=1, **SitlConfig kwargs, scenario=...) -> SitlServer`` (ports free)."""
    servers: list[SitlServer] = []

    async def make(n: int = 1, scenario: Scenario | None = None, **kw) -> SitlServer:
        kw.setdefault("api_port_base", free_port_block(n))
        kw.setdefault("gcs_port", free_udp_port())
        cfg = SitlConfig(n_vehicles=n, **kw)
        srv = SitlServer(cfg, scenario or open_scenario())
        await srv.start()
        servers.append(srv)
        return srv

    yield make
    for s in reversed(servers):
        await s.close()


@pytest.fixture
def sitl_process(tmp_path):
    """``start(*cli_args) -> (Popen, ports dict)``: the real `python -m sim_sitl` entry
    point in a subprocess; terminated (then killed) at teardown."""
    import json
    import subprocess
    import sys
    import time

    procs: list[subprocess.Popen] = []

    def start(*args: str, timeout_s: float = 20.0):
        ports_file = tmp_path / f"ports{len(procs)}.json"
        with open(tmp_path / f"sitl{len(procs)}.log", "wb") as log:
            p = subprocess.Popen([sys.executable, "-m", "sim_sitl", "--ports-file", str(ports_file), *args],
                                 stdout=log, stderr=subprocess.STDOUT)
        procs.append(p)
        deadline = time.monotonic() + timeout_s
        while not ports_file.exists():
            if p.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"SITL did not start: {(tmp_path / f'sitl{len(procs) - 1}.log').read_text()}")
            time.sleep(0.05)
        time.sleep(0.05)
        return p, json.loads(ports_file.read_text())

    yield start
    for p in procs:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
