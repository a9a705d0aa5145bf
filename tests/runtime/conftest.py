"""Shared fixtures of the runtime tests: a loopback Zenoh bus, and an in-memory fake SITL
whose vehicles are flown through the tests' one FakeLink (tests/fakes.py: the Link
protocol, no sockets) with the real SITL's lockstep protocol, so the agents' logic is
tested apart from the real SITL."""

from __future__ import annotations

import asyncio
import socket
import numpy as np
import pytest

from sim_sitl.physics import Physics
from uavbridge.config import Config
from uavbridge.models import kinematics as kin_mod
from uavbridge.runtime.bus import Bus, BusConfig
from uavbridge.scenario import Scenario

from fakes import FakeLink, Scan, Tel


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def bus_config(request) -> BusConfig:
    return BusConfig(swarm=f"t{abs(hash(request.node.nodeid)) % 10**8}")


@pytest.fixture
async def bus(bus_config):
    async with Bus(bus_config) as b:
        yield b


# ------------------------------------------------------------------- fake SITL
class FakeSitl:
    """N vehicles of one scenario, stepped in lockstep: step k's scan + telemetry go out,
    the world advances once every vehicle in offboard has answered with a setpoint
    stamped k. The physics is the SITL's own (sim_sitl.physics, the shared pipeline):
    obstacles stay frozen until a vehicle flies a non-zero setpoint."""

    def __init__(self, sc: Scenario, cfg: Config, formation: bool = True):
        self.sc, self.cfg = sc, cfg
        n = sc.consensus(cfg.consensus).n_uav if formation else 1
        self.physics = Physics(sc, n, cfg, hold_movers=True)
        #: the vehicles' armed / mode / landed state lives in their links
        self.links = [FakeLink(sysid=i + 1, vehicle=self) for i in range(n)]
        self.k = 0
        self.flying_started = False
        self._answer = asyncio.Event()
        self._step_event = asyncio.Event()
        self.path: list[np.ndarray] = []

    @property
    def landed(self) -> list[bool]:
        return [link.landed for link in self.links]

    def answered(self) -> None:
        self._answer.set()

    async def wait_steps(self, n: int) -> None:
        target = self.k + n
        while self.k < target:
            self._step_event.clear()
            await self._step_event.wait()

    @property
    def state(self) -> np.ndarray:
        return self.physics.state

    async def run(self, grace_s: float = 2.0) -> None:
        while True:
            stamp = self.k * 100
            scans = self.physics.scan
            vel = kin_mod.velocity_ned(self.state)
            for i, link in enumerate(self.links):
                link.deliver(Scan(stamp * 1000, scans[i]), Tel(
                    stamp, (float(self.state[i, 0]), float(self.state[i, 1])), -10.0,
                    (float(vel[i, 0]), float(vel[i, 1])), float(self.state[i, 2]), float(self.state[i, 3]),
                    link.armed, link.mode))
            active = [i for i, link in enumerate(self.links) if link.armed and link.mode == "offboard"]
            deadline = asyncio.get_running_loop().time() + grace_s
            while active and any(self.links[i].setpoint[2] != stamp for i in active):
                self._answer.clear()
                left = deadline - asyncio.get_running_loop().time()
                if left <= 0:
                    break
                try:
                    await asyncio.wait_for(self._answer.wait(), left)
                except TimeoutError:
                    break
            if not active:
                await asyncio.sleep(0.002)
            n = len(self.links)
            vel_sp, rate_sp, flying = np.zeros((n, 2)), np.zeros(n), np.zeros(n, bool)
            for i in active:
                v, w, _ = self.links[i].setpoint
                vel_sp[i], rate_sp[i], flying[i] = v, w, True
            self.physics.step(vel_sp, rate_sp, flying, flying)
            self.path.append(self.state[:, :2].copy())
            self.k += 1
            self._step_event.set()


@pytest.fixture
def fake_sitl():
    """Factory: make(scenario, cfg) -> FakeSitl whose run task is cancelled at teardown."""
    tasks = []

    def make(sc: Scenario, cfg: Config, formation: bool = True) -> FakeSitl:
        sitl = FakeSitl(sc, cfg, formation)
        tasks.append(asyncio.get_running_loop().create_task(sitl.run()))
        return sitl

    yield make
    for t in tasks:
        t.cancel()
