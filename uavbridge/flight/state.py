"""The mutable state of one flight: what the summary is built from, whatever ends it."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import TYPE_CHECKING, AsyncIterator, Awaitable, Callable

from uavbridge.flight.chaos import ChaosDrill, ChaosEvent, SwarmClock
from uavbridge.flight.ground_station import GroundStation
from uavbridge.flight.monitor import StatusMonitor
from uavbridge.flight.plan import FlightPlan
from uavbridge.flight.signals import Interrupts
from uavbridge.runtime.agents import AgentConfig, AgentResult
from uavbridge.runtime.bus import Bus

if TYPE_CHECKING:  # the deployments import this module
    from uavbridge.flight.in_process import InProcessSwarm
    from uavbridge.flight.processes import ProcessSwarm

log = logging.getLogger(__name__)

ChaosAction = Callable[[ChaosEvent], Awaitable[str]]


class Flight:
    """One flight's state, shared by the flight loop, its deployment and the summary."""

    def __init__(self, plan: FlightPlan, acs: list[AgentConfig], monitor: StatusMonitor, clock: SwarmClock,
                 stop: asyncio.Event, intr: Interrupts):
        self.plan = plan
        self.acs = acs
        self.monitor = monitor
        self.clock = clock
        self.stop = stop
        self.intr = intr
        self.results: dict[int, AgentResult] = {}
        self.writers: dict[str, object] = {}  # log writers to close (their .errors go in the summary)
        self.gcs: GroundStation | None = None
        self.gcs_landing: dict[str, str] = {}
        self.bus_drops: dict[str, int] = {}  # this process's Zenoh session (drop reason -> count)
        self.drill: ChaosDrill | None = None
        self.chaos_records: list[dict] = []
        self.deployment: InProcessSwarm | ProcessSwarm | None = None

    def start_drill(self, bus: Bus, actions: dict[str, ChaosAction]) -> None:
        """Listen to the swarm clock on ``bus``; with ``--chaos``, run its drill with the
        deployment's ``actions`` (plus the ground station's reboot)."""
        if self.plan.chaos:
            # lockstep: a link silence is the SITL's, scheduled at its step of the vehicle
            # clock; every other action runs while the SITL holds the world at its step
            lock = self.plan.lockstep
            ahead = frozenset({"silence"}) if lock else frozenset()
            self.drill = ChaosDrill(self.plan.chaos, self.clock, {**actions, "reboot": self._reboot}, ahead,
                                    hold=self.held if lock else None)
            bus.add_state_listener(self.drill.on_sample)
        else:
            bus.add_state_listener(self.clock.on_sample)

    @contextlib.asynccontextmanager
    async def held(self, step: int, uav: int) -> AsyncIterator[None]:
        """Lockstep: the SITL holds the world at controlled step ``step`` of the swarm clock
        (its step k0 + ``step``, before that step's telemetry) for the body; asked through
        vehicle ``uav``'s GCS port."""
        gcs, clock = self.gcs, self.clock
        if gcs is None or clock.k0_ms is None:
            raise RuntimeError("no ground station or no swarm clock yet")
        k = clock.k0_ms // clock.dt_ms + step
        try:
            res = await gcs.lockstep_hold(uav, k)
        except BaseException:  # cancelled (the flight is over) or no answer: no hold left behind
            with contextlib.suppress(Exception):
                await gcs.lockstep_resume(uav, k, timeout_s=1.0)
            raise
        if res != "MAV_RESULT_ACCEPTED":
            raise RuntimeError(f"the SITL did not hold the world at step {k}: {res}")
        try:
            yield
        finally:
            try:
                await gcs.lockstep_resume(uav, k)
            except Exception as exc:  # noqa: BLE001 - the SITL's watchdog ends the hold
                log.error("lockstep: ending the hold at step %d: %s", k, exc)

    async def _reboot(self, e: ChaosEvent) -> str:
        if self.gcs is None:
            raise RuntimeError("no ground station")
        return await self.gcs.reboot(e.uav)

    def fallback_results(self) -> dict[int, AgentResult]:
        """The agents' results when the flight ended without them (abort, failure)."""
        return self.deployment.fallback_results() if self.deployment is not None else {}
