"""Onboard agents: a leader and followers, each owning one vehicle through its MAVLink link.

An agent knows what an onboard computer knows: its own telemetry and range sensor
(LOCAL_POSITION_NED + ATTITUDE + OBSTACLE_DISTANCE over MAVLink), the mission (goal,
geofence, formation offsets and topology) and what it hears from its neighbours over Zenoh.
It never reads the simulator's world.

The pieces, one module each:

* :mod:`~uavbridge.runtime.cores` - the pure decisions (:class:`LeaderCore`,
  :class:`FollowerCore`, ``hold_decision``, ``onboard_outcome``), in the offline
  simulator's order;
* :mod:`~uavbridge.runtime.batching` - the followers of one process that decide in the
  same event-loop turns are decided in one call of the pipeline (the same decisions);
* :mod:`~uavbridge.runtime.supervision` - the fault state machine (stale leader and
  neighbours, crash / reboot, link silence, failsafe re-engage): fed observations, it
  returns actions (report, hold, end the flight, re-engage offboard);
* :mod:`~uavbridge.runtime.link_api` - the :class:`Link` the agent flies through (every
  member of ``MavlinkLink`` it uses);
* :mod:`~uavbridge.runtime.agent_config` / :mod:`~uavbridge.runtime.results` - the
  validated :class:`AgentConfig`, and :class:`FlightLog` / :class:`AgentResult`.

:class:`Agent` is the asyncio shell: it publishes its state on every LOCAL_POSITION_NED,
feeds the samples it hears through fault injection, sequence checks and the estimators,
runs the lifecycle (heartbeat, arm, takeoff, offboard, fly, hold, land, disarm) with its
helpers (telemetry loop, link watchdog, stop watcher, offboard re-engage) as children of
one ``asyncio.TaskGroup``, and carries out what the supervisor decides. Every fault is
reported through :meth:`Agent._event` and kept in the result's ``events``; none changes a
flight without faults: the controlled flight is bit-identical.

Started over an armed, airborne vehicle (a restarted agent), it skips arm, takeoff and
the start barrier, switches to offboard at once and reports "rejoined".

Lockstep (``AgentConfig.lockstep``, the SITL's attach/answer protocol, see
:mod:`sim_sitl.server`): the agent answers EVERY step's telemetry with one setpoint
stamped with that step (zero velocity while not flying), from its first telemetry to its
vehicle's disarm. Per step k, in this order: publish its sample k; wait until every
present (or expected and not yet left) agent's sample for k was heard (no short wall
timeout: a watchdog of ``sync_timeout_s``, 30 s by default, for a hung agent); give the
lifecycle its turn (arm, takeoff, start barrier, offboard, hold, land, a failsafe
re-engage: the commands of step k are sent and acknowledged then, while the world waits
for our answer); the control step; the answer. The lifecycle waits in steps of the
vehicle clock (:meth:`Agent._next_step`), never in wall seconds, so a command issued at
step k lands before step k+1 whatever the machine's load, and the whole flight is
deterministic.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from collections.abc import Coroutine
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from uavbridge.config import MULTICOPTER
from uavbridge.leader import LeaderController
from uavbridge.models.kinematics import velocity_ned
from uavbridge.models.metrics import OUTCOME_NAMES, RUNNING, SUCCESS
from uavbridge.runtime.agent_config import AgentConfig, AgentConfigError
from uavbridge.runtime.batching import DecisionBatcher
from uavbridge.runtime.bus import Bus, VehiclePublisher
from uavbridge.runtime.cores import (LEADER, Decision, FollowerCore, FollowerInput, LeaderCore, Mission,
                                     ScanLayoutError, hold_decision, onboard_outcome, scan_clearance_m,
                                     scan_distances_cm, state_from_telemetry)
from uavbridge.runtime.estimator import make_estimator
from uavbridge.runtime.faults import FaultInjector
from uavbridge.runtime.frames import MissionFrame, VehicleClock
from uavbridge.runtime.link_api import CommandRefused, Link, TelemetryView
from uavbridge.runtime.results import AgentResult, FlightLog
from uavbridge.runtime.supervision import (MAV_CMD_REQUEST_MESSAGE, MAVLINK_MSG_ID_HEARTBEAT, OFFBOARD_MODES,
                                           Action, EndFlight, Hold, ReEngage, Report, Supervisor,
                                           SupervisorConfig, already_flying)
from uavbridge.runtime.wire import MAX_FUTURE_MS, Flags, SequenceGate, StateSample, WireError

__all__ = ["LEADER", "Agent", "AgentConfig", "AgentConfigError", "AgentResult", "FlightLog", "Link",
           "MAX_FUTURE_MS", "Mission"]

log = logging.getLogger(__name__)

_READY, _LEADER, _DONE = int(Flags.READY), int(Flags.LEADER), int(Flags.DONE)
_ARMED, _OFFBOARD = int(Flags.ARMED), int(Flags.OFFBOARD)
_FLAGS: dict[int, Flags] = {}


def _flags_of(value: int) -> Flags:
    """``Flags(value)``, made once per value (a few a flight)."""
    f = _FLAGS.get(value)
    if f is None:
        f = _FLAGS[value] = Flags(value)
    return f


#: lockstep: the one wall-clock limit (a hung agent or link), everything else is in steps
LOCKSTEP_WALL_WATCHDOG_S = 30.0
#: the telemetry an agent steps on, asked for at one message per control step
#: (MAV_CMD_SET_MESSAGE_INTERVAL) before it arms: a stack's link need not stream them that
#: fast by itself (ArduPilot's SERIAL0 / TCP 5760 streams at its SRn_* rates, the bundled
#: SITL's GCS link at 1-5 Hz); the bundled SITL's API link already does
STEP_STREAMS = (mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME, mavlink2.MAVLINK_MSG_ID_OBSTACLE_DISTANCE,
                mavlink2.MAVLINK_MSG_ID_ATTITUDE, mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED)
#: real time: telemetry stamped this much before the previous one means the vehicle's
#: clock restarted (less is a reordered datagram); lockstep: any step back does
CLOCK_RESTART_JUMP_MS = 1000
#: real time: take-off commands in all, each refusal followed by arming again (a vehicle
#: auto-disarmed before the take-off: :meth:`Agent._take_off`); CHOICE (docs/models.md)
TAKEOFF_TRIES = 3


@dataclass
class _Step:
    """One control step in the making (filled by the steps of :meth:`Agent._on_telemetry`)."""

    tel: TelemetryView
    dist_cm: np.ndarray | None
    clearance_m: float
    steps: int = 0
    state: np.ndarray = field(default_factory=lambda: np.zeros(4))
    t0_ns: int = 0
    leader_age_ms: int | None = None
    holding: bool = False
    heard: dict[int, Any] = field(default_factory=dict)
    others: dict[int, Any] = field(default_factory=dict)
    dec: Decision | None = None


class Agent:
    """One vehicle's onboard agent. ``await agent.run(stop)`` flies the whole lifecycle.

    Construct with the link and the bus (injected: tests pass fakes); a leader needs the
    ``LeaderController`` (the CLI builds it: APF, apf-escape or a policy's ``.gains``).
    """

    def __init__(self, ac: AgentConfig, link: Link, bus: Bus, controller: LeaderController | None = None):
        self.ac = ac
        self.link = link
        self.bus = bus
        self.cfg = ac.cfg
        self.mission = ac.mission
        self.role = ac.role
        if self.role == LEADER:
            if controller is None:
                raise ValueError("the leader agent needs a LeaderController")
            self.core: LeaderCore | FollowerCore = LeaderCore(ac.cfg, ac.mission, controller)
        else:
            self.core = FollowerCore(ac.cfg, ac.mission, ac.uav_id)
        self.gate = SequenceGate(ac.stale_ms)
        self.faults = FaultInjector(ac.faults, salt=ac.uav_id, step_ms=int(round(ac.cfg.kin.dt_s * 1000)))
        self._faults_active = self.faults.cfg.active  # a frozen FaultConfig's
        self._uid = ac.uav_id  # (a frozen AgentConfig's)
        self.sup = Supervisor(SupervisorConfig(
            ac.uav_id, ac.mission.consensus.leader_id, self.role == LEADER, ac.stale_ms,
            int(round(ac.leader_lost_s * 1000)), ac.link_gap_ms,
            # lockstep: a gap is seen on the vehicle clock; the wall clock is only a watchdog
            max(ac.link_silent_s, LOCKSTEP_WALL_WATCHDOG_S) if ac.lockstep else ac.link_silent_s,
            ac.failsafe_retries))
        self.estimators: dict[int, Any] = {}
        self.latest_heard: dict[int, StateSample] = {}
        self.heard_stamp: dict[int, int] = {}  # newest stamp heard per sender (before faults)
        self.laggards: set[int] = set()
        self._outages: dict[int, tuple[int, int]] = {}  # see neighbour_outage
        self.heard_ever: set[int] = set()
        self.heard_flags: dict[int, tuple[int, Flags]] = {}
        self.drops: collections.Counter[str] = collections.Counter()
        self.log = FlightLog()
        self.tick_latency_us: list[float] = []
        self.bus_latency_us: list[float] = []
        self.sync_timeouts = 0
        self.flying = False  # setpoint control on
        self.done = asyncio.Event()  # the flight is over (for this agent)
        self.outcome = "running"
        self.steps = 0
        #: the leader, once arrived: the step of its arrival, the settling steps flown since
        #: (it holds at the goal while its followers settle, as the offline simulator flies
        #: it) and, at the end, the swarm's verdict as it heard it (AgentResult.settle)
        self.arrival_steps: int | None = None
        self.settle_n = 0
        self.settle: dict | None = None
        self.k0_ms: int | None = None
        #: swarm time of the current step (ms since the mission epoch, the clock every agent
        #: shares: wire stamps, ages, sync) and the vehicle's own time_boot_ms (the answers)
        self.now_ms = 0
        self.boot_ms = -1
        self.frame = MissionFrame(ac.origin)
        self.clock = VehicleClock(ac.epoch_unix_ms)
        self.flags = Flags.LEADER if self.role == LEADER else Flags(0)
        self.ready_ids: set[int] = set()
        self.leader_done: StateSample | None = None
        self.pub: VehiclePublisher | None = None
        self._heard_event = asyncio.Event()
        self._sync_waiting: tuple[int, set[int]] | None = None  # (stamp, ids) a _sync waits for
        self._scan_error_logged = False
        self._closing = False
        self.error: str | None = None
        self.first_tick_s: float | None = None
        self.last_tick_s: float | None = None
        #: called after every logged control step with the row (crash-safe logs, soak)
        self.step_listeners: list[Callable[[dict], None]] = []
        #: called on lifecycle events: ``(event, detail)`` e.g. ("outcome", "success")
        self.event_listeners: list[Callable[[str, str], None]] = []
        self.events: list[list] = []  # [stamp_ms, event, detail], also in the result
        self._tg: asyncio.TaskGroup | None = None  # run()'s: the helpers are its children
        self._tasks: list[asyncio.Task] = []
        self._recovery_task: asyncio.Task | None = None
        self._rejoining = False
        #: with faults: samples heard before the first controlled step (drawn once it is known)
        self._pre_k0: collections.deque[StateSample] = collections.deque(maxlen=256)
        # -- lockstep turns (see the module docstring): the lifecycle runs between
        # _lc_go (a step's turn) and _lc_parked (it waits for the next step, or is over)
        self._lc_running = False
        self._lc_over = False
        self._lc_flying = False  # parked in the controlled flight's loop (its turn only checks)
        self._lc_go = asyncio.Event()
        self._lc_parked = asyncio.Event()
        self._recover_pending = False
        self._answered_ms = -1
        self._last_answer: tuple | None = None
        self._left: set[int] = set()  # agents seen leaving (not waited for until present again)

    @property
    def active(self) -> bool:
        """Under setpoint control and the flight not over: faults are supervised."""
        return self.flying and not self.done.is_set()

    # -- inbound: Zenoh samples -----------------------------------------------------
    def on_sample(self, s: StateSample, recv_ns: int) -> None:
        # N·(N-1) calls a step in one process: plain locals and ints, no property on the way
        sid = s.sender_id
        if sid == self._uid:
            return
        stamp = s.stamp_ms
        now = self.now_ms
        if now and stamp - now > MAX_FUTURE_MS:
            # a forged far-future stamp must not move the lockstep sync, the start barrier
            # or the leader's DONE before the sequence gate refuses it
            self.drops["implausible"] += 1
            return
        first = sid not in self.heard_ever
        if first:
            self.heard_ever.add(sid)
        flags = s.flags
        self.heard_flags[sid] = (stamp, flags)
        heard = self.heard_stamp
        if stamp > heard.get(sid, -1):
            heard[sid] = stamp
        self.laggards.discard(sid)
        fv = int(flags)  # int arithmetic: IntFlag's operators cost microseconds, N^2 times a step
        if fv & _READY:
            self.ready_ids.add(sid)
        if fv & _LEADER and fv & _DONE:
            self.leader_done = s
        self.bus_latency_us.append((recv_ns / 1000.0) - s.sent_us)
        w = self._sync_waiting
        if w is None or first:
            self._heard_event.set()
        elif stamp >= w[0]:  # a lockstep sync waits: woken once every vehicle it waits for is heard
            ids = w[1]
            ids.discard(sid)
            if not ids:
                self._heard_event.set()
        if self._faults_active:
            if self.k0_ms is None:
                # faults are drawn relative to the first controlled step: wait until it is known
                # (a flight is reproducible whatever its take-off took)
                self._pre_k0.append(s)
                return
            self._inject(s)
            return
        self._accept(s)

    def _inject(self, s: StateSample) -> None:
        lost = self.faults.counts["lost"]
        now = self.faults.offer(s, self.k0_ms or 0)
        if self.faults.counts["lost"] != lost:
            self.drops["injected_loss"] += 1
        for x in now:
            self._accept(x)

    def _accept(self, s: StateSample) -> None:
        try:
            self.gate.accept(s, self.now_ms if self.flying else None)
        except WireError as exc:
            self.drops[exc.reason] += 1
            return
        sid = s.sender_id
        est = self.estimators.get(sid)
        if est is None:
            est = self.estimators[sid] = make_estimator(self.ac.use_kf, self.ac.kf)
        est.update(s)
        self.latest_heard[sid] = s

    def on_presence(self, uav_id: int, present: bool) -> None:
        if present:
            self._left.discard(uav_id)
            self._heard_event.set()  # a lockstep sync waiting for it as a starting agent: now a known one
        elif uav_id != self.ac.uav_id:
            self._left.add(uav_id)
        if not present and uav_id != self.ac.uav_id:
            # its agent is gone (its vehicle is not: the estimate is kept for separation
            # only, see _estimates); a restarted agent starts a fresh sequence
            log.info("uav %d: uav %d left", self.ac.uav_id, uav_id)
            self.gate.forget(uav_id)
            self.heard_stamp.pop(uav_id, None)
            self._heard_event.set()
        self._apply(self.sup.on_presence(uav_id, present, self.active), self.steps)

    def neighbour_outage(self, uav_id: int, first_ms: int, end_ms: int) -> None:
        """Lockstep: vehicle ``uav_id``'s link is out for the steps stamped ``first_ms`` up
        to (not including) ``end_ms`` (a scheduled drill: the SITL silences it, so its agent
        publishes nothing then): those steps do not wait for its sample."""
        self._outages[uav_id] = (int(first_ms), int(end_ms))
        self._heard_event.set()

    def _sync_ids(self, stamp_ms: int) -> set[int]:
        """Lockstep: whose sample step ``stamp_ms`` waits for: every present agent heard at
        least once (a restarted agent cannot hear the samples sent before it joined), and
        every expected one not yet present nor seen leaving (it is starting: the SITL waits
        for it too); not one whose link is in a scheduled outage at that step."""
        present = set(self.bus.present)
        ids = (present & self.heard_ever) | (set(self.ac.expected_ids) - self._left - present)
        out = {i for i, (a, b) in self._outages.items() if a <= stamp_ms < b}
        return ids - {self.ac.uav_id} - self.laggards - out

    async def _sync(self, stamp_ms: int) -> None:
        """Lockstep: wait until every present vehicle's sample for ``stamp_ms`` was heard;
        ``sync_timeout_s`` (wall) is only a watchdog for a hung agent (it is then a laggard,
        not waited for until it is heard again). An expected agent never present yet is
        starting (however long its process takes on a loaded machine): it is waited for
        without a wall-clock limit, until it is present or the flight is stopped (``fly``
        stops the swarm when an agent process exits before the flight started)."""
        deadline: float | None = None  # from when a known (present or heard) agent is waited for
        while True:
            heard = self.heard_stamp  # a list, sorted only when not empty: N per agent and wake
            waiting = [i for i in self._sync_ids(stamp_ms) if heard.get(i, -1) < stamp_ms]
            if not waiting:
                return
            waiting.sort()
            hung = [i for i in waiting if i in self.heard_ever or i in self.bus.present]
            if not hung and self.done.is_set():
                return  # stopped while agents were still starting
            if hung and deadline is None:
                deadline = time.monotonic() + self.ac.sync_timeout_s
            left = deadline - time.monotonic() if deadline is not None else self.ac.sync_timeout_s
            if left <= 0:
                waiting = hung
                self.sync_timeouts += 1
                self.laggards.update(waiting)
                log.log(logging.ERROR if self.ac.sync_timeout_s >= 1.0 else logging.DEBUG,
                        "uav %d: no step-%d sample from %s within %.2f s", self.ac.uav_id, stamp_ms, waiting,
                        self.ac.sync_timeout_s)
                return
            self._heard_event.clear()
            # on_sample wakes this wait when the last of these is heard (not on every sample:
            # N·(N-1) a step); a vehicle heard for the first time, a presence change, an
            # outage or a stop wake it at once; every wake recomputes what it waits for
            self._sync_waiting = (stamp_ms, set(waiting))
            try:
                async with asyncio.timeout(left):  # no task per wait (wait_for makes one)
                    await self._heard_event.wait()
            except TimeoutError:
                pass
            finally:
                self._sync_waiting = None

    # -- outbound ----------------------------------------------------------------------------
    def _publish(self, tel: Any, clearance_m: float) -> None:
        if self.pub is None:
            return
        state = state_from_telemetry(tel, self.cfg.kin)
        vel = velocity_ned(state)
        fv = int(self.flags)  # ints: an IntFlag | is ~1 µs, twice per agent and step
        if tel.armed:
            fv |= _ARMED
        if tel.mode == "offboard" or tel.mode == "guided":
            fv |= _OFFBOARD
        self.pub.put(StateSample(self.ac.uav_id, self.pub.next_seq(), self.now_ms,
                                 time.time_ns() // 1000, (float(state[0]), float(state[1])),
                                 (float(vel[0]), float(vel[1])), float(state[2]), float(state[3]),
                                 clearance_m, _flags_of(fv)))

    # -- control: one telemetry, one step ---------------------------------------------
    async def _on_telemetry(self, tel: TelemetryView) -> None:
        """publish -> (flying) start -> outcome checks -> neighbours / estimates -> decide
        -> send -> log. The telemetry is first put on the swarm's clock and into the mission
        frame (:mod:`uavbridge.runtime.frames`)."""
        self.boot_ms = int(tel.time_boot_ms)
        self.now_ms = self.clock.swarm_ms(self.boot_ms, self.link.system_time)
        tel = self.frame.to_mission(tel, MissionFrame.vehicle_origin(self.link.gps_origin, self.link.home))
        self._apply(self.sup.on_telemetry(self.now_ms, time.monotonic(), self.active), self.steps)
        step = self._sense(tel)
        self._publish(tel, step.clearance_m)
        if self.ac.lockstep and self._lc_running:
            await self._sync(self.now_ms)
            await self._turn()
        if not self.active:
            return
        if step.dist_cm is None:
            self.link.set_velocity_setpoint((0.0, 0.0), 0.0)  # no sensor: do not move
            return
        in_offboard = await self._start_control(tel)
        if in_offboard is None:
            return
        step.steps = int(round((self.now_ms - self.k0_ms) / (self.cfg.kin.dt_s * 1000)))
        step.state = state_from_telemetry(tel, self.cfg.kin)
        if await self._flight_over(step, in_offboard):
            return
        if self.ac.lockstep:
            await self._sync(self.now_ms)
        step.t0_ns = time.perf_counter_ns()
        for s in self.faults.release(self.now_ms):
            self._accept(s)
        if not self._estimates(step):
            return
        if self.arrival_steps is not None and self._settled(step):
            return
        await self._decide(step)
        await self._send(step)
        self._log_step(step)

    def _sense(self, tel: TelemetryView) -> _Step:
        """The range scan in the sensor model's layout (None: no usable scan) and its clearance."""
        scan = self.link.latest_scan
        dist_cm = None
        clearance = math.inf
        if scan is not None:
            try:
                dist_cm = scan_distances_cm(scan, self.cfg)
                clearance = scan_clearance_m(dist_cm, self.cfg)
            except ScanLayoutError as exc:
                if not self._scan_error_logged:
                    log.error("uav %d: %s; holding", self.ac.uav_id, exc)
                    self._scan_error_logged = True
        return _Step(tel, dist_cm, clearance)

    async def _start_control(self, tel: TelemetryView) -> bool | None:
        """Whether the vehicle is in offboard this step, or None while the controlled
        flight has not started (the first step: every present vehicle under setpoint
        control, in lockstep; until then a zero setpoint answers)."""
        in_offboard = tel.mode in OFFBOARD_MODES
        if self.k0_ms is not None:
            if self.ac.lockstep and self._lc_running:
                # the mode now: the lifecycle's turn of this step may have re-engaged
                # offboard after this telemetry (the SITL's HEARTBEAT with it has come)
                return self.link.mode in OFFBOARD_MODES
            return in_offboard
        if self._vehicle_lost(tel, self.steps):
            return None
        if in_offboard and self.ac.lockstep and not self._rejoining:
            # a common first step: the first one at which every present vehicle is
            # under setpoint control (all agents decide on the same samples)
            await self._sync(self.now_ms)
            others = [i for i in self.bus.present if i != self.ac.uav_id]
            in_offboard = all(self.heard_flags.get(i, (-1, Flags(0)))[0] == self.now_ms
                              and self.heard_flags[i][1] & Flags.OFFBOARD for i in others)
        if not in_offboard:
            await self._answer((0.0, 0.0), 0.0)
            return None
        self.k0_ms = self.now_ms
        while self._pre_k0:
            s = self._pre_k0.popleft()
            if self.now_ms - s.stamp_ms <= self.ac.stale_ms:  # older ones would be dropped as stale
                self._inject(s)
        return True

    async def _flight_over(self, step: _Step, in_offboard: bool) -> bool:
        """The outcome checks before a decision: the leader's own verdict (goal, collision,
        geofence), the vehicle lost, out of offboard, a follower's leader done or timeout."""
        steps = step.steps
        if self.role == LEADER and steps > 0 and self.arrival_steps is None:
            out = onboard_outcome(step.state, step.dist_cm, steps, self.mission, self.cfg)
            if out == SUCCESS and self.mission.consensus.n_uav > 1 and self.ac.settle_steps > 0:
                self.arrival_steps = steps  # its verdict; the formation settles (_settled)
                self._event("arrived", f"after {steps} steps; the formation settles")
            elif out != RUNNING:
                self._finish(OUTCOME_NAMES[out], steps, ok=out == SUCCESS)
                return True
        if self._vehicle_lost(step.tel, steps):
            return True
        if not in_offboard:
            acts = self.sup.on_left_offboard(step.tel.mode, self.link.status_texts, time.monotonic())
            self._apply(acts, steps)
            if any(isinstance(a, Hold) for a in acts):  # re-engaging offboard meanwhile
                await self._answer((0.0, 0.0), 0.0)
            return True
        if self.role != LEADER:
            if self.leader_done is not None:
                ok = not (self.leader_done.flags & Flags.FAILED)
                self._finish("leader_done" if ok else "leader_failed", steps, ok=ok)
                return True
            if steps >= self.mission.max_steps + self.ac.settle_steps + 50:
                self._finish("timeout", steps, ok=False)
                return True
        return False

    def _vehicle_lost(self, tel: TelemetryView, steps: int) -> bool:
        """A crash or a reboot ends this agent's flight (an outcome, never an exception)."""
        return self._apply(self.sup.on_vehicle(bool(tel.armed), tel.mode, int(self.link.system_status),
                                               self.link.status_texts, time.monotonic()), steps)

    def _estimates(self, step: _Step) -> bool:
        """The leader's state verdict (a follower holds on a stale one, gives up on a lost
        one: False) and the neighbours' estimates at the control instant: ``heard`` (fresh,
        for the formation) and ``others`` (every vehicle still in the way, for separation)."""
        lid = self.mission.consensus.leader_id
        if self.role != LEADER:
            ls = self.latest_heard.get(lid)
            left_after_heard = lid not in self.bus.present and lid in self.heard_ever
            step.leader_age_ms, acts = self.sup.on_leader(self.now_ms, None if ls is None else ls.stamp_ms,
                                                          left_after_heard)
            if self._apply(acts, step.steps):
                return False
            step.holding = any(isinstance(a, Hold) for a in acts)
        fresh, acts = self.sup.on_neighbours(self.now_ms, {i: s.stamp_ms for i, s in self.latest_heard.items()})
        self._apply(acts, step.steps)
        t_s = self.now_ms / 1000.0
        heard: dict[int, Any] = {}
        stale = []
        for i, est in self.estimators.items():  # one pass (N·(N-1) a step in one process)
            if est.t_s is not None:
                if i in fresh:
                    heard[i] = est.predict_to(t_s)
                else:
                    stale.append((i, est))
        step.heard = heard
        # a vehicle whose state went stale (its link or agent is down) is still there: its
        # failsafe flies the last setpoint, then holds. It is kept clear of at its last
        # prediction (clamped to the estimator's horizon) until it reports DONE (landing)
        step.others = dict(heard)  # (the heard first, then the stale: the decisions' order)
        for i, est in stale:
            if not int(self.latest_heard[i].flags) & _DONE:
                step.others[i] = est.predict_to(t_s)
        return True

    def _settled(self, step: _Step) -> bool:
        """The arrived leader, each step: the formation settled (every follower heard in its
        slot and at rest, :func:`uavbridge.step.formation_settled`) or the settling's steps
        are over: the flight ends with the leader's success and the swarm's verdict; else one
        more step holding at the goal."""
        err, calm, rmse, missing = self.core.settling(step.state, step.heard)
        if self.settle_n == 0:
            self.settle = {"rmse_arrival_m": rmse}
        if calm or self.settle_n >= self.ac.settle_steps:
            self.settle.update({"steps": self.settle_n, "slot_error_m": err, "settled": calm, "rmse_settled_m": rmse,
                                "followers_not_heard": missing})
            self._finish("success", self.arrival_steps, ok=True)
            return True
        self.settle_n += 1
        return False

    async def _decide(self, step: _Step) -> None:
        # a multicopter's setpoint is made from the telemetry's velocity and yaw (step.crossing)
        kw = ({"vel_ned": step.tel.vel_ned_m_s, "yaw_rad": step.tel.heading_rad}
              if self.cfg.kin.airframe == MULTICOPTER else {})
        if self.arrival_steps is not None:  # the arrived leader holds at the goal
            step.dec = self.core.hold(step.state, **kw)
        elif step.holding:
            step.dec = hold_decision(step.state, self.cfg)
            self.core.forget()  # its per-step memories: the next step is not one after them
        elif self.ac.batch_decisions and isinstance(self.core, FollowerCore):
            # with the process's other followers deciding this turn, in one call (the same decision)
            step.dec = await DecisionBatcher.of_running_loop().decide(
                self.core, FollowerInput(step.state, step.dist_cm, step.heard, step.others, **kw))
        else:
            step.dec = self.core.decide(step.state, step.dist_cm, step.heard, step.others, **kw)

    async def _send(self, step: _Step) -> None:
        dec = step.dec
        assert dec is not None
        await self._answer(dec.vel_ned_m_s, dec.yaw_rate_rad_s)
        self.tick_latency_us.append((time.perf_counter_ns() - step.t0_ns) / 1000.0)
        if self.first_tick_s is None:
            self.first_tick_s = time.monotonic()
        self.last_tick_s = time.monotonic()
        self.steps = step.steps

    def _log_step(self, step: _Step) -> None:
        """The step's row in the FlightLog, then to the step listeners."""
        dec, state, lg = step.dec, step.state, self.log
        assert dec is not None
        lg.stamp_ms.append(self.now_ms)
        lg.pos_m.append((float(state[0]), float(state[1])))
        lg.heading_rad.append(float(state[2]))
        lg.speed_m_s.append(float(state[3]))
        lg.cmd.append(dec.cmd)
        lg.gains.append(dec.gains)
        lg.clearance_m.append(step.clearance_m)
        lg.heard.append({i: tuple(p.tolist()) for i, (p, _v) in step.heard.items()})
        lg.leader_age_ms.append(step.leader_age_ms)
        lg.holding.append(step.holding)
        if self.step_listeners:
            ages = [self.now_ms - s.stamp_ms for s in self.latest_heard.values()]
            clearance = step.clearance_m
            row = {"uav_id": self.ac.uav_id, "step": step.steps, "stamp_ms": self.now_ms,
                   "pos_m": lg.pos_m[-1], "heading_rad": lg.heading_rad[-1], "speed_m_s": lg.speed_m_s[-1],
                   "cmd": dec.cmd, "gains": [None if math.isnan(x) else x for x in dec.gains],
                   "clearance_m": None if math.isinf(clearance) else clearance,
                   "tick_us": self.tick_latency_us[-1], "max_state_age_ms": max(ages) if ages else None,
                   "leader_age_ms": step.leader_age_ms, "holding": step.holding}
            for fn in list(self.step_listeners):
                fn(row)

    # -- supervision: carrying out its actions ------------------------------------------
    def _apply(self, actions: list[Action], steps: int) -> bool:
        """Report, end the flight, start re-engaging offboard, in order (a Hold is the
        caller's); True when the flight ended here."""
        ended = False
        for a in actions:
            if isinstance(a, Report):
                self._event(a.event, a.detail)
            elif isinstance(a, EndFlight):
                if not self.done.is_set():
                    self._finish(a.outcome, steps, ok=a.ok)
                    ended = True
            elif isinstance(a, ReEngage):
                if self.ac.lockstep and self._lc_running:
                    self._recover_pending = True  # in the lifecycle's next turn (a vehicle-clock step)
                else:
                    self._recovery_task = self._spawn(self._recover(), "recovery")
        return ended

    async def _link_watchdog(self) -> None:
        """Wall clock: report a silent link while flying (the gap is only seen when it ends).
        Lockstep: the world may wait long (a hold, an agent starting on a loaded machine)
        while the vehicle's HEARTBEATs go on: only a link that brings nothing is silent."""
        while True:
            await asyncio.sleep(0.25)
            alive = self.link.last_rx_mono if self.ac.lockstep else None
            self._apply(self.sup.on_wall_clock(time.monotonic(), self.active, alive), self.steps)

    async def _fresh_mode(self) -> str:
        """The vehicle's mode now: ask for a HEARTBEAT (the one announcing a failsafe may
        have been lost in the outage); the latest known mode when that fails."""
        try:
            await self.link.command_long(MAV_CMD_REQUEST_MESSAGE, (float(MAVLINK_MSG_ID_HEARTBEAT),), timeout_s=2.0)
        except Exception as exc:  # noqa: BLE001 - a refused request leaves the last known mode
            log.info("uav %d: heartbeat request: %s", self.ac.uav_id, exc)
        return str(self.link.mode)

    async def _recover(self) -> None:
        """After a link outage or an announced failsafe: if the vehicle left offboard
        meanwhile, re-engage it (bounded retries); if that fails, end the flight."""
        try:
            mode = await self._fresh_mode()
            acts = self.sup.recovery_mode(mode, self.done.is_set())
            if not acts or self._apply(acts, self.steps):
                return
            for attempt in range(1, self.ac.failsafe_retries + 1):
                if self.done.is_set():
                    return
                try:
                    self.link.set_velocity_setpoint((0.0, 0.0), 0.0)
                    await self.link.start_offboard()
                except Exception as exc:  # noqa: BLE001 - retried, then an outcome
                    log.warning("uav %d: re-engaging offboard (try %d): %s", self.ac.uav_id, attempt, exc)
                    self._apply(self.sup.reengage_failed(attempt, mode), self.steps)
                    if self.ac.lockstep and self._lc_running:
                        # the next try one step later: PX4 wants a live setpoint stream
                        # first, which this step's answer is (the world waits for it)
                        await self._next_step()
                    else:
                        await asyncio.sleep(0.2)
                else:
                    self._apply(self.sup.reengaged(mode), self.steps)
                    return
        except Exception as exc:  # noqa: BLE001 - never an unhandled exception in an agent
            log.exception("uav %d: failsafe recovery failed", self.ac.uav_id)
            self.error = f"recovery: {type(exc).__name__}: {exc}"
            self.stop("error")
        finally:
            self.sup.recovery_over()

    def _finish(self, outcome: str, steps: int, ok: bool) -> None:
        self.outcome = outcome
        self.steps = steps
        self.flags |= Flags.DONE
        if not ok:
            self.flags |= Flags.FAILED
        self.link.set_velocity_setpoint((0.0, 0.0), 0.0)
        self.done.set()
        log.info("uav %d (%s): %s after %d steps", self.ac.uav_id, self.role, outcome, steps)
        self._event("outcome", outcome)

    def _event(self, event: str, detail: str = "") -> None:
        self.events.append([self.now_ms, event, detail])
        if event != "outcome":
            log.info("uav %d: %s %s", self.ac.uav_id, event, detail)
        for fn in list(self.event_listeners):
            try:
                fn(event, detail)
            except Exception:  # a log writer must never stop the flight
                log.exception("uav %d: event listener failed", self.ac.uav_id)

    def stop(self, reason: str = "stopped") -> None:
        """Ctrl-C / SIGTERM: end the flight now (the lifecycle then lands)."""
        if not self.done.is_set():
            if self.arrival_steps is not None:  # arrived: its verdict stands, the settling was cut short
                self.settle = {**(self.settle or {}), "steps": self.settle_n, "interrupted": reason}
                self._finish("success", self.arrival_steps, ok=True)
            else:
                self._finish(reason, self.steps, ok=False)
        self._heard_event.set()  # a lockstep sync waiting for a starting agent ends

    # -- lifecycle ----------------------------------------------------------------------
    def _spawn(self, coro: Coroutine[Any, Any, None], what: str) -> asyncio.Task:
        """A helper task: a child of run()'s TaskGroup (a plain task when the steps are
        driven without run(), as the tests do). It never raises into the group: an
        error ends the flight (the lifecycle then lands) and is kept in the result."""
        async def guarded() -> None:
            try:
                await coro
            except Exception as exc:  # noqa: BLE001 - an agent never raises
                log.exception("uav %d: %s failed", self.ac.uav_id, what)
                self.error = self.error or f"{what}: {type(exc).__name__}: {exc}"
                self.stop("error")

        name = f"uav{self.ac.uav_id}-{what}"
        if self._tg is not None:
            task = self._tg.create_task(guarded(), name=name)
        else:
            task = asyncio.get_running_loop().create_task(guarded(), name=name)
        self._tasks.append(task)
        return task

    async def _end_helpers(self) -> None:
        """Cooperative end first (a cancellation racing a wake-up can be lost in Python
        3.11's wait_for; the link's close ends its stream anyway), then cancel every
        helper, again while one is still running."""
        self._closing = True
        pending = {t for t in self._tasks if not t.done()}
        while pending:
            for t in pending:
                t.cancel()
            _done, pending = await asyncio.wait(pending, timeout=1.0)
            if pending:
                log.warning("uav %d: %s still running, cancelling again", self.ac.uav_id,
                            sorted(t.get_name() for t in pending))

    async def _answer(self, vel_ned_m_s, yaw_rate_rad_s: float) -> None:
        """This step's setpoint, stamped with its telemetry's time_boot_ms (the vehicle's own
        clock; lockstep: THE answer)."""
        await self.link.send_velocity_setpoint(vel_ned_m_s, yaw_rate_rad_s, self.boot_ms)
        self._answered_ms = self.boot_ms
        self._last_answer = (tuple(vel_ned_m_s), float(yaw_rate_rad_s), self.boot_ms)

    async def _telemetry_loop(self) -> None:
        last_ms = -1
        async for tel in self.link.telemetry_stream():
            if self._closing:
                return
            stamp = int(tel.time_boot_ms)
            if self.ac.lockstep and stamp == last_ms:
                # the SITL re-sent a step it still waits on: the same answer again
                if self._last_answer is not None and self._last_answer[2] == stamp:
                    await self.link.send_velocity_setpoint(*self._last_answer)
                continue
            if 0 <= stamp < last_ms and (self.ac.lockstep or last_ms - stamp > CLOCK_RESTART_JUMP_MS):
                # the vehicle clock went backwards: it restarted (a reboot); the swarm clock
                # holds until the vehicle's next SYSTEM_TIME (no stale-forever step)
                self._event("vehicle_clock_restarted", f"{last_ms} -> {stamp} ms")
            last_ms = stamp
            if not self.ac.lockstep and self.link.frame_pending:
                continue  # real time: not before the vehicle's clock and origin (bounded wait)
            self.boot_ms = stamp
            try:
                await self._on_telemetry(tel)
                if self.ac.lockstep and self._lc_running and self.done.is_set() and not self._lc_over:
                    await self._turn()  # the flight ended at this step: hold/land before its answer
            except Exception as exc:  # a control bug must not stop publishing or landing
                log.exception("uav %d: control step failed", self.ac.uav_id)
                self.error = f"control: {type(exc).__name__}: {exc}"
                self.stop("error")
            finally:
                if self.ac.lockstep and self._answered_ms != self.boot_ms and not self._closing:
                    await self._answer((0.0, 0.0), 0.0)  # every step is answered (zero: not flying)

    # -- lockstep turns ------------------------------------------------------------------
    async def _turn(self) -> None:
        """Telemetry side: let the lifecycle run its part of this step (it parks again in
        _next_step, or ends) before the step is answered."""
        if self._lc_over:
            return
        if self._lc_flying and not self._recover_pending and not self.done.is_set():
            return  # its turn in the controlled flight would only park again: two task switches saved
        await self._lc_parked.wait()  # (it may still be starting: heartbeat)
        if self._lc_over:
            return
        self._lc_parked.clear()
        self._lc_go.set()
        await self._lc_parked.wait()

    async def _next_step(self) -> None:
        """Lifecycle side: wait one step of the vehicle clock (lockstep: the next turn;
        otherwise 20 ms of wall time)."""
        if not (self.ac.lockstep and self._lc_running):
            await asyncio.sleep(0.02)
            return
        self._lc_go.clear()
        self._lc_parked.set()
        await self._lc_go.wait()

    def _steps_of(self, seconds: float) -> int:
        return max(1, int(math.ceil(seconds / self.cfg.kin.dt_s)))

    async def _wait_steps_for(self, pred, seconds: float, what: str) -> None:
        for _ in range(self._steps_of(seconds)):
            if pred():
                return
            await self._next_step()
        if not pred():
            raise TimeoutError(f"timed out after {seconds:g} s (vehicle clock) waiting for {what}")

    async def _watch_stop(self, stop: asyncio.Event) -> None:
        await stop.wait()
        self.stop()

    async def _wait_start(self) -> None:
        """Every expected (else present) agent airborne and ready, or the barrier times out
        (lockstep: ``start_barrier_s`` of the vehicle clock)."""
        if self.ac.lockstep and self._lc_running:
            n = self._steps_of(self.ac.start_barrier_s) if self.ac.start_barrier_s > 0 else 0
            for k in range(n + 1):
                want = set(self.ac.expected_ids or self.bus.present) - {self.ac.uav_id}
                if self.done.is_set() or want <= self.ready_ids:
                    return
                if k == n:
                    break
                await self._next_step()
            log.warning("uav %d: starting without %s", self.ac.uav_id, sorted(want - self.ready_ids))
            return
        deadline = time.monotonic() + self.ac.start_barrier_s
        while not self.done.is_set():
            want = set(self.ac.expected_ids or self.bus.present) - {self.ac.uav_id}
            if want <= self.ready_ids:
                return
            if time.monotonic() > deadline:
                log.warning("uav %d: starting without %s", self.ac.uav_id, sorted(want - self.ready_ids))
                return
            await asyncio.sleep(0.02)

    async def run(self, stop: asyncio.Event | None = None) -> AgentResult:
        """The whole lifecycle; never raises (errors are in the result). The telemetry
        loop, the link watchdog, the stop watcher and any offboard re-engage run as
        children of one TaskGroup, all ended before this returns."""
        landed = False
        if self.ac.lockstep:
            self._lc_running = True
            self.link.stream_enabled = False  # every step is answered by the agent itself
        self.pub = self.bus.declare_vehicle(self.ac.uav_id)
        self.bus.add_state_listener(self.on_sample)
        self.bus.add_presence_listener(self.on_presence)
        try:
            async with asyncio.TaskGroup() as tg:
                self._tg = tg
                self._spawn(self._telemetry_loop(), "telemetry")
                self._spawn(self._link_watchdog(), "link-watchdog")
                if stop is not None:
                    self._spawn(self._watch_stop(stop), "stop")
                try:
                    landed = await (self._lifecycle_lockstep() if self._lc_running else self._lifecycle())
                except Exception as exc:
                    self.error = f"{type(exc).__name__}: {exc}"
                    log.error("uav %d: %s", self.ac.uav_id, self.error)
                finally:
                    await self._end_helpers()
        finally:
            self._tg = None
            self.bus.remove_state_listener(self.on_sample)
            self.bus.remove_presence_listener(self.on_presence)
            self.pub.close()
        fly_wall = (self.last_tick_s - self.first_tick_s) if self.first_tick_s is not None else 0.0
        return AgentResult(self.ac.uav_id, self.role, self.outcome, self.steps, self.log, dict(self.drops),
                           dict(self.link.stats), self.tick_latency_us,
                           self.sync_timeouts, landed, self.error, fly_wall, self.bus_latency_us[-2000:],
                           list(self.events), dict(self.faults.counts), self.settle)

    async def _lifecycle(self) -> bool:
        """heartbeat -> arm -> takeoff -> (all ready) -> offboard -> fly -> hold -> land.

        An agent started while its vehicle is already armed and airborne (restarted after
        it crashed) skips arm, takeoff and the start barrier and rejoins the flight; land
        is skipped when the vehicle is already disarmed on the ground (rebooted)."""
        link = self.link
        await link.wait_heartbeat()
        if self.done.is_set():
            return False
        rejoin = await self._airborne_already()
        await self._request_streams()
        if not rejoin:
            await link.arm()
        try:
            if not rejoin:
                await self._take_off()
            self.flags |= Flags.READY
            if not rejoin:
                await self._wait_start()
            if not self.done.is_set():
                link.set_velocity_setpoint((0.0, 0.0), 0.0)
                self._rejoining = rejoin
                self.flying = True
                await link.start_offboard()
                if rejoin:
                    self._event("rejoined", "")
                await self.done.wait()
        finally:
            self.flying = False
            await self._land()
        return True

    async def _lifecycle_lockstep(self) -> bool:
        """:meth:`_lifecycle` on the vehicle clock: every command in a step's turn, every
        wait in steps (see the module docstring)."""
        link = self.link
        try:
            await link.wait_heartbeat()
            if self.done.is_set():
                return False
            rejoin = await self._airborne_already()
            if not rejoin:
                await self._next_step()  # the first turn: step 0 for a swarm started together
            await self._request_streams()
            if not rejoin:
                await link.arm()
            try:
                if not rejoin:
                    await self._takeoff_steps()
                self.flags |= Flags.READY
                if not rejoin:
                    await self._next_step()  # READY goes out with the next sample
                    await self._wait_start()
                if not self.done.is_set():
                    self._rejoining = rejoin
                    self.flying = True
                    for attempt in range(5 if rejoin else 1):
                        try:
                            await link.start_offboard()
                            break
                        except Exception as exc:  # noqa: BLE001
                            # rejoining: PX4 wants a live setpoint stream first, which our
                            # answers of the next steps are
                            if attempt == 4 or not rejoin:
                                raise
                            log.info("uav %d: offboard at rejoin (try %d): %s", self.ac.uav_id, attempt + 1, exc)
                            await self._next_step()
                    if rejoin:
                        self._event("rejoined", "")
                    while not self.done.is_set():
                        self._lc_flying = True  # parked with nothing to do but the checks below (_turn)
                        await self._next_step()
                        self._lc_flying = False
                        if self._recover_pending and not self.done.is_set():
                            self._recover_pending = False
                            await self._recover()
            finally:
                self.flying = False
                await self._land_steps()
            return True
        finally:
            self._lc_over = True
            self._lc_parked.set()

    async def _request_streams(self) -> None:
        """Ask for :data:`STEP_STREAMS` at one message per control step. A refusal or a
        silent vehicle is logged, never fatal: the flight then steps at whatever rate the
        link streams (the staleness checks judge what arrives); a vehicle that does not
        answer the first request is not asked the others."""
        interval_us = float(round(self.cfg.kin.dt_s * 1e6))
        for msg_id in STEP_STREAMS:
            try:
                res = await self.link.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us),
                                                   timeout_s=2.0)
            except Exception as exc:  # noqa: BLE001 - a stack without the command still flies
                log.info("uav %d: SET_MESSAGE_INTERVAL(%d): %s", self.ac.uav_id, msg_id, exc)
                return
            if res != mavlink2.MAV_RESULT_ACCEPTED:
                log.info("uav %d: SET_MESSAGE_INTERVAL(%d) refused (MAV_RESULT %d)", self.ac.uav_id, msg_id, res)

    async def _take_off(self) -> None:
        """Real time: the take-off (command and climb) right after arming. The vehicle's
        preflight auto-disarm (PX4 COM_DISARM_PRFLT, ArduCopter DISARM_DELAY: 10 s by
        default) runs on its own clock, which at ``--speed 8`` is 1.25 s of wall time: an
        agent process starved that long (a loaded machine) between the armed HEARTBEAT and
        the take-off finds the vehicle disarmed and the take-off refused (DENIED). A refused
        take-off (:class:`CommandRefused`, the link's "... refused: MAV_RESULT" error) is sent again after arming again
        (arming an armed vehicle is accepted), :data:`TAKEOFF_TRIES` commands in all; any
        other failure (no ACK, a climb that timed out) is raised at once. (Lockstep: the gap
        is in steps, :meth:`_takeoff_steps`.)"""
        link = self.link
        for attempt in range(1, TAKEOFF_TRIES + 1):
            try:
                await link.takeoff(self.mission.takeoff_alt_m)
                return
            except CommandRefused as exc:
                if attempt == TAKEOFF_TRIES:
                    raise
                log.warning("uav %d: take-off refused (try %d: %s): arming again", self.ac.uav_id, attempt, exc)
                await link.arm()

    async def _takeoff_steps(self) -> None:
        alt = self.mission.takeoff_alt_m
        await self.link.takeoff_command(alt)
        await self._wait_steps_for(lambda: self.link.reached_altitude(alt), 30.0, f"altitude {alt} m")

    async def _land_steps(self) -> None:
        link = self.link
        if not link.armed:
            log.info("uav %d: vehicle disarmed on the ground: not landing", self.ac.uav_id)
            return
        try:
            await link.hold()
        except Exception as exc:
            log.warning("uav %d: hold failed: %s", self.ac.uav_id, exc)
        await link.land_command()
        await self._wait_steps_for(lambda: not link.armed, 60.0, "landed and disarmed")

    async def _land(self) -> None:
        """Hold, then land and disarm; nothing when the vehicle is disarmed on the ground."""
        link = self.link
        if not link.armed:
            log.info("uav %d: vehicle disarmed on the ground: not landing", self.ac.uav_id)
            return
        try:
            link.set_velocity_setpoint((0.0, 0.0), 0.0)
            await link.hold()
        except Exception as exc:
            log.warning("uav %d: hold failed: %s", self.ac.uav_id, exc)
        log.debug("uav %d: landing", self.ac.uav_id)
        await link.land()  # returns when landed and disarmed
        log.debug("uav %d: landed and disarmed", self.ac.uav_id)

    async def _airborne_already(self, timeout_s: float = 3.0) -> bool:
        """Armed (HEARTBEAT) and, from the first telemetry, above ground."""
        if not self.link.armed:
            return False
        deadline = time.monotonic() + timeout_s
        while self.link.latest is None and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        tel = self.link.latest
        return tel is not None and already_flying(self.link.armed, tel.down_m, self.mission.takeoff_alt_m)
