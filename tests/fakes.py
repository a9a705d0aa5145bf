"""The one fake vehicle link of the tests (``from fakes import FakeLink``): every member of
:class:`uavbridge.runtime.link_api.Link`, in memory, no sockets.

Alone it is scriptable: the test feeds telemetry (:meth:`FakeLink.feed`, or builds it with
:meth:`FakeLink.tel` and calls the agent's step directly) and sets ``mode`` / ``armed`` /
``system_status`` / ``down_m`` / ``status_texts`` as the vehicle would; every command is
recorded in ``calls`` and every setpoint in ``setpoints``. Attached to a simulated
``vehicle`` (:class:`FakeSitl` below, the ``fake_sitl`` fixture of tests/conftest.py) its take-off and landing take sim
steps, and each sent setpoint wakes the simulator (lockstep).
"""

from __future__ import annotations

import asyncio
import collections
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl.physics import Physics
from uavbridge.config import UINT16_MAX, Config
from uavbridge.models import kinematics as kin_mod
from uavbridge.scenario import Scenario


@dataclass(frozen=True)
class Tel:
    """A telemetry snapshot (``uavbridge.mavlink.link.Telemetry``'s fields)."""

    time_boot_ms: int
    pos_ned_m: tuple[float, float] = (100.0, 100.0)
    down_m: float = -10.0
    vel_ned_m_s: tuple[float, float] = (0.0, 0.0)
    heading_rad: float = 0.0
    speed_m_s: float = 0.0
    armed: bool = True
    mode: str = "offboard"


@dataclass(frozen=True)
class Scan:
    """An OBSTACLE_DISTANCE (``uavbridge.mavlink.link.ObstacleScan``'s fields); by default
    nothing in range."""

    time_usec: int = 0
    distances_cm: np.ndarray = field(default_factory=lambda: np.full(72, UINT16_MAX, np.uint16))
    increment_deg: float = 5.0
    angle_offset_deg: float = 0.0
    min_distance_cm: int = 1
    max_distance_cm: int = 6000
    frame: int = 1


class Vehicle(Protocol):
    """What a simulated vehicle offers its links."""

    async def wait_steps(self, n: int) -> None: ...
    def answered(self) -> None: ...


Setpoint = tuple[tuple[float, float], float, "int | None"]


class FakeLink:
    """An in-memory MavlinkLink (see the module docstring)."""

    def __init__(self, armed: bool = False, mode: str = "hold", down_m: float = 0.0, *, sysid: int = 1,
                 vehicle: Vehicle | None = None):
        self.sysid = sysid
        self.vehicle = vehicle
        # -- the vehicle as its HEARTBEATs say (Link members)
        self.armed = armed
        self.mode = mode
        self.system_status = mavlink2.MAV_STATE_STANDBY
        self.status_texts: collections.deque[tuple[float, int, str]] = collections.deque(maxlen=64)
        self.latest: Tel | None = None
        self.latest_scan: Scan | None = Scan()
        self.stats: dict[str, int] = {"rx_packets": 0, "tx_packets": 0}
        # -- scripting and records
        self.down_m = down_m
        self.landed = False
        self.calls: list[str] = []
        self.setpoints: list[Setpoint] = []
        self.mode_on_request: str | None = None  # what a HEARTBEAT request reveals
        self.offboard_failures = 0  # start_offboard raises this many times first
        self.closed = False
        self.stream_enabled = True  # (a Link member; the fake has no streamer of its own)
        self.last_rx_mono: float | None = None  # (a Link member: the wall-clock watchdog's)
        # -- the vehicle's frame and clock (Link members): none announced, so the agent
        # takes its local frame and clock as the mission's (set them to test the mapping)
        self.gps_origin = None
        self.home = None
        self.system_time: tuple[int, int] | None = None
        self.frame_pending = False  # (a Link member: nothing is asked, nothing awaited)
        self._queue: asyncio.Queue = asyncio.Queue()
        self._beside: set[asyncio.Task] = set()

    @property
    def setpoint(self) -> Setpoint:
        """The latest setpoint (zero, unstamped, before any)."""
        return self.setpoints[-1] if self.setpoints else ((0.0, 0.0), 0.0, None)

    # -- telemetry ------------------------------------------------------------------
    def tel(self, stamp_ms: int, **kw) -> Tel:
        """A telemetry of the vehicle as scripted now (it becomes ``latest``)."""
        t = Tel(stamp_ms, armed=self.armed, mode=self.mode, down_m=self.down_m, **kw)
        self.latest = t
        return t

    def feed(self, stamp_ms: int, **kw) -> None:
        """Queue a telemetry for ``telemetry_stream``."""
        self._queue.put_nowait((None, self.tel(stamp_ms, **kw)))

    def deliver(self, scan: Scan | None, tel: Tel) -> None:
        """Queue a scan (None: keep the last one) and a telemetry (what a simulator sends)."""
        self._queue.put_nowait((scan, tel))

    async def telemetry_stream(self):
        while not self.closed:
            item = await self._queue.get()
            if item is None:
                return
            scan, tel = item
            if scan is not None:
                self.latest_scan = scan
            self.latest = tel
            self.stats["rx_packets"] += 1 if scan is None else 2
            yield tel

    # -- commands -------------------------------------------------------------------
    async def wait_heartbeat(self, timeout_s: float = 10.0) -> int:
        self.calls.append("wait_heartbeat")
        return self.sysid

    async def command_long(self, command: int, params: tuple[float, ...] = (), *, timeout_s: float = 5.0,
                           retry_s: float = 0.5) -> int:
        self.calls.append(f"command_long:{command}")
        if self.mode_on_request is not None:
            self.mode = self.mode_on_request
        return mavlink2.MAV_RESULT_ACCEPTED

    async def arm(self, timeout_s: float = 5.0) -> None:
        self.calls.append("arm")
        self.armed = True

    async def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        self.calls.append("disarm")
        self.armed = False

    async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None:
        self.calls.append("takeoff")
        self.mode = "takeoff"
        if self.vehicle is not None:
            await self.vehicle.wait_steps(3)
        self.down_m = -alt_m
        self.mode = "hold"

    def _after_steps(self, n: int, then) -> None:
        """``then()`` once the fake vehicle advanced ``n`` steps (at once without one)."""
        if self.vehicle is None:
            then()
            return

        async def later():
            await self.vehicle.wait_steps(n)
            then()
        task = asyncio.get_running_loop().create_task(later())
        self._beside.add(task)
        task.add_done_callback(self._beside.discard)

    async def takeoff_command(self, alt_m: float, timeout_s: float = 30.0) -> None:
        """The take-off, accepted: the climb takes 3 steps of the fake vehicle."""
        self.calls.append("takeoff")
        self.mode = "takeoff"

        def climbed():
            self.down_m = -alt_m
            self.mode = "hold"
        self._after_steps(3, climbed)

    def reached_altitude(self, alt_m: float) -> bool:
        return -self.down_m >= alt_m - 0.3

    async def land_command(self, timeout_s: float = 60.0) -> None:
        """The landing, accepted: down and disarmed 2 steps of the fake vehicle later."""
        self.calls.append("land")
        self.mode = "land"

        def down():
            self.down_m = 0.0
            self.armed = False
            self.landed = True
        self._after_steps(2, down)

    async def start_offboard(self, timeout_s: float = 5.0) -> None:
        self.calls.append("start_offboard")
        if self.offboard_failures > 0:
            self.offboard_failures -= 1
            raise RuntimeError("mode offboard refused: TEMPORARILY_REJECTED")
        self.mode = "offboard"

    async def hold(self) -> None:
        self.calls.append("hold")
        self.mode = "hold"

    async def land(self, timeout_s: float = 60.0) -> None:
        self.calls.append("land")
        self.mode = "land"
        if self.vehicle is not None:
            await self.vehicle.wait_steps(2)
        self.down_m = 0.0
        self.armed = False
        self.landed = True

    def set_velocity_setpoint(self, vel_ned_m_s: tuple[float, float], yaw_rate_rad_s: float,
                              time_boot_ms: int | None = None) -> None:
        self.setpoints.append((tuple(vel_ned_m_s), float(yaw_rate_rad_s), time_boot_ms))

    async def send_velocity_setpoint(self, vel_ned_m_s: tuple[float, float], yaw_rate_rad_s: float,
                                     time_boot_ms: int) -> None:
        self.stats["tx_packets"] += 1
        self.setpoints.append((tuple(vel_ned_m_s), float(yaw_rate_rad_s), int(time_boot_ms)))
        if self.vehicle is not None:
            self.vehicle.answered()

    async def close(self) -> None:
        self.closed = True
        self._queue.put_nowait(None)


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
