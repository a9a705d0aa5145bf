"""The ``--chaos`` drill mini-language and its clock.

``ACTION:UAV@STEP[:ARG],...`` (:func:`parse_chaos`) -> :class:`ChaosEvent` s, run by a
:class:`ChaosDrill` when the :class:`SwarmClock` (the swarm's controlled-flight step as
heard on the bus) reaches their step. What an action does belongs to the deployment
(kill/restart an agent process, silence an in-process link, reboot from the ground station).
"""

from __future__ import annotations

import asyncio
import logging
import math
import re
from dataclasses import dataclass
from typing import AsyncContextManager, Awaitable, Callable

from uavbridge.errors import UserError
from uavbridge.runtime.wire import Flags

log = logging.getLogger(__name__)

CHAOS_ACTIONS = ("kill", "restart", "silence", "reboot")
_CHAOS_RE = re.compile(r"^(?P<action>[a-z]+):(?P<uav>\d+)@(?P<step>\d+)(?::(?P<arg>[^:,]+))?$")
SILENCE_DEFAULT_S = 2.0


@dataclass(frozen=True)
class ChaosEvent:
    """One drill event: ``action`` on vehicle/agent ``uav`` at controlled step ``step``."""

    spec: str
    action: str
    uav: int
    step: int
    arg_s: float | None = None  # silence: duration, wall s


def parse_chaos(text: str | None, n_uav: int, processes: bool) -> list[ChaosEvent]:
    """``ACTION:UAV@STEP[:ARG],...`` -> events sorted by step; bad specs: one-line UserError.

    kill/restart need ``--processes`` (an agent process to kill); silence needs the
    one-process deployment (the fly process owns the links); restart needs an earlier
    kill of the same agent."""
    if text is None:
        return []
    events: list[ChaosEvent] = []
    for raw in text.split(","):
        spec = raw.strip()
        m = _CHAOS_RE.match(spec)
        if m is None:
            raise UserError(f"--chaos {spec!r}: expected ACTION:UAV@STEP[:ARG], e.g. kill:3@80 or silence:2@100:2.0")
        action, uav, step, arg = m["action"], int(m["uav"]), int(m["step"]), m["arg"]
        if action not in CHAOS_ACTIONS:
            raise UserError(f"--chaos {spec!r}: unknown action {action!r} (one of {', '.join(CHAOS_ACTIONS)})")
        if not 1 <= uav <= n_uav:
            raise UserError(f"--chaos {spec!r}: the mission has UAVs 1..{n_uav}")
        arg_s = None
        if action == "silence":
            try:
                arg_s = SILENCE_DEFAULT_S if arg is None else float(arg)
            except ValueError:
                raise UserError(f"--chaos {spec!r}: silence duration {arg!r} is not a number") from None
            if not (0 < arg_s <= 60) or math.isnan(arg_s):
                raise UserError(f"--chaos {spec!r}: silence duration must be in (0, 60] s")
            if processes:
                raise UserError(f"--chaos {spec!r}: silence needs the one-process deployment (not --processes)")
        elif arg is not None:
            raise UserError(f"--chaos {spec!r}: {action} takes no argument")
        if action in ("kill", "restart") and not processes:
            raise UserError(f"--chaos {spec!r}: {action} needs --processes (one agent per process)")
        events.append(ChaosEvent(spec, action, uav, step, arg_s))
    events.sort(key=lambda e: e.step)
    killed: set[int] = set()
    for e in events:
        if e.action == "kill":
            killed.add(e.uav)
        elif e.action == "restart":
            if e.uav not in killed:
                raise UserError(f"--chaos {e.spec!r}: restart needs an earlier kill of agent {e.uav}")
            killed.discard(e.uav)
    return events


class SwarmClock:
    """The swarm's controlled-flight step as heard on the bus: highest vehicle stamp minus
    the leader's first stamp under setpoint control, in control steps."""

    def __init__(self, leader_id: int, dt_ms: int):
        self.leader_id = leader_id
        self.dt_ms = dt_ms
        self.k0_ms: int | None = None
        self.max_ms = -1

    def on_sample(self, s, recv_ns: int = 0) -> int | None:
        self.max_ms = max(self.max_ms, int(s.stamp_ms))
        if self.k0_ms is None and s.sender_id == self.leader_id and s.flags & Flags.OFFBOARD:
            self.k0_ms = int(s.stamp_ms)
        return self.step

    @property
    def step(self) -> int | None:
        return None if self.k0_ms is None else (self.max_ms - self.k0_ms) // self.dt_ms


class ChaosDrill:
    """Runs :class:`ChaosEvent` actions when the swarm clock reaches their step.

    ``actions[name](event) -> detail`` (async); the record of each event is
    ``{"spec", "at_step", "done", "detail"}`` (``done`` False: never reached, or failed).

    ``ahead``: actions scheduled on the vehicle clock (lockstep: the deployment has the
    SITL carry them out at the event's step): they run as soon as the swarm clock has its
    origin, long before their step, and ``at_step`` is the event's own step.

    ``hold`` (lockstep): ``hold(step, uav)`` is an async context that holds the world at
    that step of the swarm clock (the SITL's hold, before the step's telemetry): the other
    actions run inside it, one step's events after the other in their order, so each acts
    at exactly its step whatever the machine's load (``at_step`` is the event's own step).
    Without it they run when the swarm clock, as heard on the bus, reaches their step."""

    def __init__(self, events: list[ChaosEvent], clock: SwarmClock,
                 actions: dict[str, Callable[[ChaosEvent], Awaitable[str]]], ahead: frozenset[str] = frozenset(),
                 hold: Callable[[int, int], AsyncContextManager[None]] | None = None):
        self.clock = clock
        self.actions = actions
        self.ahead = ahead
        self.hold = hold
        self._held_task: asyncio.Task | None = None
        self.pending = list(events)
        self.records = {e.spec: {"spec": e.spec, "at_step": None, "done": False, "detail": "not reached"}
                        for e in events}
        self.tasks: list[asyncio.Task] = []
        self._busy: set[int] = set()  # an action on this uav is in flight: keep order per uav

    def on_sample(self, s, recv_ns: int = 0) -> None:
        step = self.clock.on_sample(s, recv_ns)
        if step is None:
            return
        ahead = []
        for e in [e for e in self.pending if e.action in self.ahead]:
            self.pending.remove(e)
            self.records[e.spec].update(at_step=e.step, detail="scheduled")
            ahead.append(asyncio.ensure_future(self._run(e)))
        self.tasks += ahead
        if self.hold is not None:
            if self._held_task is None and self.pending:
                self._held_task = asyncio.ensure_future(self._run_held(ahead))
                self.tasks.append(self._held_task)
            return
        while self.pending and self.pending[0].step <= step and self.pending[0].uav not in self._busy:
            e = self.pending.pop(0)
            self.records[e.spec].update(at_step=step, detail="running")
            self._busy.add(e.uav)
            self.tasks.append(asyncio.ensure_future(self._run(e)))

    async def _run_held(self, ahead: list[asyncio.Future]) -> None:
        """Lockstep: each step's events inside a hold of the world at that step, in step
        order (after the ``ahead`` actions went out: they share the SITL's command)."""
        assert self.hold is not None
        if ahead:
            await asyncio.wait(ahead)
        while self.pending:
            step = self.pending[0].step
            group = [e for e in self.pending if e.step == step]
            for e in group:
                self.records[e.spec].update(at_step=step, detail="waiting for its step")
            try:
                async with self.hold(step, group[0].uav):
                    for e in group:
                        if e not in self.pending:
                            continue  # the flight is being stopped
                        self.pending.remove(e)
                        self.records[e.spec]["detail"] = "running"
                        await self._run(e)
            except Exception as exc:  # the hold could not be had: these events are not carried out
                for e in group:
                    if e in self.pending:
                        self.pending.remove(e)
                        self.records[e.spec]["detail"] = f"failed: {type(exc).__name__}: {exc}"
                        log.error("chaos %s: %s", e.spec, self.records[e.spec]["detail"])

    async def _run(self, e: ChaosEvent) -> None:
        rec = self.records[e.spec]
        try:
            rec["detail"] = await self.actions[e.action](e)
            rec["done"] = True
            log.warning("chaos %s at step %s: %s", e.spec, rec["at_step"], rec["detail"])
        except Exception as exc:  # a drill that could not be carried out is reported, not raised
            rec["detail"] = f"failed: {type(exc).__name__}: {exc}"
            log.error("chaos %s: %s", e.spec, rec["detail"])
        finally:
            self._busy.discard(e.uav)

    @property
    def restart_in_flight(self) -> bool:
        """A restart is being carried out (its agent is about to run again)."""
        return any(r["detail"] == "running" and r["spec"].startswith("restart:") for r in self.records.values())

    async def close(self) -> list[dict]:
        for t in self.tasks:
            if not t.done():
                t.cancel()
        if self.tasks:
            await asyncio.wait(self.tasks, timeout=5.0)
        return list(self.records.values())

