"""Onboard agents: a leader and followers, each owning one vehicle through its MAVLink link.

An agent knows what an onboard computer knows: its own telemetry and range sensor
(LOCAL_POSITION_NED + ATTITUDE + OBSTACLE_DISTANCE over MAVLink), the mission (goal,
geofence, formation offsets and topology) and what it hears from its neighbours over Zenoh.
It never reads the simulator's world.

The decisions are pure functions of those inputs (:class:`LeaderCore`, :class:`FollowerCore`),
built only from the shared models, in the offline simulator's order:

* leader: scan -> ``perceive`` -> injected ``LeaderController`` -> ``force_to_velocity``
  -> ``setpoint_to_command`` -> ``command_to_setpoint`` -> velocity + yaw-rate setpoint;
* follower: eq 21 (``consensus_accel``) on its topology neighbours from their estimates at
  the control instant + ``obstacle_accel`` from its own scan + ``separation_accel`` from
  every vehicle heard -> ``follower_accel`` -> ``accel_to_velocity`` ->
  ``setpoint_to_command`` -> ``command_to_setpoint``.

:class:`Agent` is the asyncio shell: it publishes its state on every LOCAL_POSITION_NED,
feeds the samples it hears through fault injection, sequence checks and the estimators,
and runs the lifecycle (heartbeat, arm, takeoff, offboard, fly, hold, land, disarm).

Faults (decisions are the pure functions under "fault decisions"; every one is reported
through :meth:`Agent._event` and kept in the result's ``events``):

* a follower never flies on a stale leader state: while the leader's latest state is older
  than ``stale_ms`` (or its liveliness token went away) it holds zero velocity
  ("leader_stale" / "leader_fresh"); unusable for ``leader_lost_s`` -> "leader_lost": hold, land;
* a neighbour older than ``stale_ms`` (or gone) is not used for the formation
  ("neighbour_lost" / "neighbour_back"), but is kept clear of at its last prediction until
  it reports DONE: its vehicle is still there, flown by its failsafe;
* a gap in the vehicle clock of ``link_gap_ms`` (or a wall-clock silence,
  "link_silent") means the MAVLink link was out: the agent asks for a HEARTBEAT and, if the
  vehicle's failsafe left offboard meanwhile, re-engages it ("failsafe",
  "failsafe_recovered"; bounded retries, then outcome "failsafe:<mode>"); on a healthy
  link a mode change is a pilot's and is respected ("left_offboard:<mode>");
* HEARTBEAT CRITICAL/EMERGENCY -> "vehicle_crashed"; booting or disarmed mid-flight ->
  "vehicle_rebooted" (no landing: it is on the ground);
* started over an armed, airborne vehicle (a restarted agent): no arm, takeoff or start
  barrier, offboard at once, "rejoined".

None of this changes a flight without faults: the controlled flight is bit-identical.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol


from uavbridge.config import Config
from uavbridge.leader import LeaderController
from uavbridge.models.kinematics import velocity_ned
from uavbridge.models.metrics import RUNNING, SUCCESS, OUTCOME_NAMES
from uavbridge.runtime.bus import Bus, VehiclePublisher
from uavbridge.runtime.cores import (LEADER, FollowerCore, LeaderCore, Mission,
                                       ScanLayoutError, hold_decision, onboard_outcome, scan_clearance_m,
                                       scan_distances_cm, state_from_telemetry)
from uavbridge.runtime.estimator import KfConfig, make_estimator
from uavbridge.runtime.faults import FaultConfig, FaultInjector
from uavbridge.runtime.wire import MAX_FUTURE_MS, Flags, SequenceGate, StateSample, WireError

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------- fault decisions
#: HEARTBEAT system_status values (MAV_STATE) the agent acts on
MAV_STATE_BOOT, MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY = 1, 5, 6
#: MAV_CMD_REQUEST_MESSAGE and the HEARTBEAT message id (ask the vehicle for its mode now)
MAV_CMD_REQUEST_MESSAGE, MAVLINK_MSG_ID_HEARTBEAT = 512, 0
OFFBOARD_MODES = ("offboard", "guided")

LEADER_FRESH, LEADER_STALE, LEADER_LOST = "fresh", "stale", "lost"
VEHICLE_OK, VEHICLE_CRASHED, VEHICLE_REBOOTED = "ok", "vehicle_crashed", "vehicle_rebooted"


def state_age_ms(now_ms: int, stamp_ms: int | None) -> int | None:
    """Age of a state stamped ``stamp_ms`` at the receiver's ``now_ms`` (vehicle clock);
    None when there is no state."""
    return None if stamp_ms is None else int(now_ms) - int(stamp_ms)


def leader_state_usable(age_ms: int | None, stale_ms: int) -> bool:
    """A follower may fly on the leader's state only when it has one no older than stale_ms."""
    return age_ms is not None and age_ms <= stale_ms


def leader_watch(age_ms: int | None, now_ms: int, unusable_since_ms: int | None, stale_ms: int,
                 lost_ms: int) -> tuple[str, int | None]:
    """(verdict, unusable since): ``fresh`` (fly), ``stale`` (hold zero velocity) or
    ``lost`` (unusable for ``lost_ms``: give up, hold and land). ``unusable_since_ms`` is
    the stamp at which the leader's state became unusable (None while usable)."""
    if leader_state_usable(age_ms, stale_ms):
        return LEADER_FRESH, None
    since = int(now_ms) if unusable_since_ms is None else unusable_since_ms
    return (LEADER_LOST if now_ms - since >= lost_ms else LEADER_STALE), since


def fresh_ids(stamps_ms: dict[int, int], now_ms: int, stale_ms: int) -> set[int]:
    """The vehicles whose latest state is no older than ``stale_ms`` (the ones used)."""
    return {i for i, st in stamps_ms.items() if now_ms - st <= stale_ms}


def vehicle_condition(armed: bool, system_status: int) -> str:
    """``vehicle_crashed`` (HEARTBEAT CRITICAL/EMERGENCY), ``vehicle_rebooted`` (booting,
    or disarmed while the agent flies it), else ``ok``."""
    if system_status in (MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY):
        return VEHICLE_CRASHED
    if system_status == MAV_STATE_BOOT or not armed:
        return VEHICLE_REBOOTED
    return VEHICLE_OK


def already_flying(armed: bool, down_m: float | None, takeoff_alt_m: float) -> bool:
    """An agent that starts while its vehicle is armed and airborne (the agent crashed and
    was restarted) joins the running flight instead of arming and taking off."""
    return bool(armed) and down_m is not None and -float(down_m) >= min(1.0, 0.5 * takeoff_alt_m)


def telemetry_gap(prev_ms: int | None, now_ms: int, gap_ms: int) -> bool:
    """Consecutive telemetry this far apart (vehicle clock): the link was out meanwhile."""
    return prev_ms is not None and now_ms - prev_ms >= gap_ms


# ---------------------------------------------------------------------------- the link we need
class Link(Protocol):
    """The part of ``uavbridge.mavlink.link.MavlinkLink`` an agent uses (see link_api)."""

    latest: Any
    latest_scan: Any
    stats: dict

    async def wait_heartbeat(self, timeout_s: float = 10.0) -> int: ...
    async def arm(self, timeout_s: float = 5.0) -> None: ...
    async def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None: ...
    async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None: ...
    async def start_offboard(self, timeout_s: float = 5.0) -> None: ...
    async def hold(self) -> None: ...
    async def land(self, timeout_s: float = 60.0) -> None: ...
    def set_velocity_setpoint(self, vel_ned_m_s, yaw_rate_rad_s) -> None: ...
    async def send_velocity_setpoint(self, vel_ned_m_s, yaw_rate_rad_s, time_boot_ms: int) -> None: ...
    def telemetry_stream(self): ...
    async def close(self) -> None: ...


# ---------------------------------------------------------------------------- agent shell
@dataclass(frozen=True)
class AgentConfig:
    uav_id: int
    mission: Mission
    cfg: Config = Config()
    use_kf: bool = True
    kf: KfConfig = KfConfig()
    faults: FaultConfig = FaultConfig()
    #: lockstep: followers wait (up to sync_timeout_s of wall time) until every present
    #: vehicle's sample for this step has arrived, so the flight is deterministic
    lockstep: bool = False
    sync_timeout_s: float = 0.5
    stale_ms: int = 1000
    #: wait for every present agent to be airborne before switching to offboard
    start_barrier_s: float = 30.0
    expected_ids: tuple[int, ...] = ()
    #: a follower whose leader state was unusable (older than stale_ms, or the leader
    #: left) this long, vehicle clock, gives up: holds and lands ("leader_lost")
    leader_lost_s: float = 3.0
    #: consecutive telemetry this far apart (vehicle clock) means the link was out: the
    #: agent asks the vehicle for its mode and re-engages offboard after a failsafe
    link_gap_ms: int = 1000
    #: no telemetry for this long (wall clock) while flying: reported as "link_silent"
    link_silent_s: float = 1.5
    #: offboard re-engage attempts after a failsafe during a link outage
    failsafe_retries: int = 3

    @property
    def role(self) -> str:
        return self.mission.role_of(self.uav_id)


@dataclass
class FlightLog:
    """Per-step record of one vehicle (lists of equal length, one row per control step)."""

    stamp_ms: list[int] = field(default_factory=list)
    pos_m: list[tuple[float, float]] = field(default_factory=list)
    heading_rad: list[float] = field(default_factory=list)
    speed_m_s: list[float] = field(default_factory=list)
    cmd: list[tuple[float, float]] = field(default_factory=list)
    gains: list[tuple[float, float, float]] = field(default_factory=list)
    clearance_m: list[float] = field(default_factory=list)
    heard: list[dict[int, tuple[float, float]]] = field(default_factory=list)  # neighbour estimates
    #: follower: age of the leader state at the step (ms, vehicle clock; None: none held)
    leader_age_ms: list[int | None] = field(default_factory=list)
    #: the step was a zero-velocity hold (no usable leader state), not a control decision
    holding: list[bool] = field(default_factory=list)

    def to_json(self) -> dict:
        return {"stamp_ms": self.stamp_ms, "pos_m": self.pos_m, "heading_rad": self.heading_rad,
                "speed_m_s": self.speed_m_s, "cmd": self.cmd,
                "gains": [[None if math.isnan(x) else x for x in g] for g in self.gains],
                "clearance_m": [None if math.isinf(c) else c for c in self.clearance_m],
                "leader_age_ms": self.leader_age_ms, "holding": self.holding}

    @classmethod
    def from_json(cls, d: dict) -> "FlightLog":
        f = cls()
        f.stamp_ms = list(d["stamp_ms"])
        f.pos_m = [tuple(p) for p in d["pos_m"]]
        f.heading_rad = list(d["heading_rad"])
        f.speed_m_s = list(d["speed_m_s"])
        f.cmd = [tuple(c) for c in d["cmd"]]
        f.gains = [tuple(math.nan if x is None else x for x in g) for g in d["gains"]]
        f.clearance_m = [math.inf if c is None else c for c in d["clearance_m"]]
        f.leader_age_ms = list(d.get("leader_age_ms", [None] * len(f.stamp_ms)))
        f.holding = [bool(h) for h in d.get("holding", [False] * len(f.stamp_ms))]
        return f


@dataclass
class AgentResult:
    uav_id: int
    role: str
    outcome: str  # leader: success|collision|out_of_bounds|timeout|stopped; follower: its end
    steps: int
    log: FlightLog
    drops: dict[str, int]
    link_stats: dict[str, int]
    tick_latency_us: list[float]
    sync_timeouts: int
    landed: bool
    error: str | None = None
    fly_wall_s: float = 0.0  # wall time from the first to the last control step
    bus_latency_us: list[float] = field(default_factory=list)  # receive - send wall clock, per sample
    #: [[stamp_ms (vehicle clock), event, detail], ...] as emitted through Agent._event
    events: list[list] = field(default_factory=list)
    faults: dict[str, int] = field(default_factory=dict)  # FaultInjector.counts (offered, lost, jittered, ...)

    def to_json(self) -> dict:
        return {"uav_id": self.uav_id, "role": self.role, "outcome": self.outcome, "steps": self.steps,
                "drops": self.drops, "link_stats": self.link_stats, "sync_timeouts": self.sync_timeouts,
                "landed": self.landed, "error": self.error, "log": self.log.to_json(),
                "tick_latency_us": self.tick_latency_us, "fly_wall_s": self.fly_wall_s,
                "bus_latency_us": self.bus_latency_us, "events": self.events, "faults": self.faults}

    @classmethod
    def from_json(cls, d: dict) -> "AgentResult":
        return cls(d["uav_id"], d["role"], d["outcome"], d["steps"], FlightLog.from_json(d["log"]),
                   d["drops"], d["link_stats"], d.get("tick_latency_us", []), d["sync_timeouts"],
                   d["landed"], d.get("error"), d.get("fly_wall_s", 0.0), d.get("bus_latency_us", []),
                   [list(e) for e in d.get("events", [])], dict(d.get("faults", {})))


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
        self.estimators: dict[int, Any] = {}
        self.latest_heard: dict[int, StateSample] = {}
        self.heard_stamp: dict[int, int] = {}  # newest stamp heard per sender (before faults)
        self.laggards: set[int] = set()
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
        self.k0_ms: int | None = None
        self.now_ms = 0
        self.flags = Flags.LEADER if self.role == LEADER else Flags(0)
        self.ready_ids: set[int] = set()
        self.leader_done: StateSample | None = None
        self.pub: VehiclePublisher | None = None
        self._heard_event = asyncio.Event()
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
        # fault handling (the module docstring: "Faults")
        self._leader_unusable_since: int | None = None
        self._stale_nbrs: set[int] = set()
        self._last_tel_ms: int | None = None
        self._last_tel_wall: float | None = None
        self._silent_reported = False
        self._recovering = False
        self._recovery_task: asyncio.Task | None = None
        self._rejoining = False
        self._failsafe_text_t = -math.inf  # the last failsafe STATUSTEXT acted on (monotonic s)
        self._left: set[int] = set()  # agents whose liveliness token went away
        #: with faults: samples heard before the first controlled step (drawn once it is known)
        self._pre_k0: collections.deque[StateSample] = collections.deque(maxlen=256)

    # -- inbound: Zenoh samples -----------------------------------------------------
    def on_sample(self, s: StateSample, recv_ns: int) -> None:
        if s.sender_id == self.ac.uav_id:
            return
        if self.now_ms and s.stamp_ms - self.now_ms > MAX_FUTURE_MS:
            # a forged far-future stamp must not move the lockstep sync, the start barrier
            # or the leader's DONE before the sequence gate refuses it
            self.drops["implausible"] += 1
            return
        self.heard_ever.add(s.sender_id)
        self.heard_flags[s.sender_id] = (s.stamp_ms, s.flags)
        self.heard_stamp[s.sender_id] = max(self.heard_stamp.get(s.sender_id, -1), s.stamp_ms)
        self.laggards.discard(s.sender_id)
        if s.flags & Flags.READY:
            self.ready_ids.add(s.sender_id)
        if s.flags & Flags.LEADER and s.flags & Flags.DONE:
            self.leader_done = s
        self.bus_latency_us.append((recv_ns / 1000.0) - s.sent_us)
        self._heard_event.set()
        if not self.faults.cfg.active:
            self._accept(s)
            return
        if self.k0_ms is None:
            # faults are drawn relative to the first controlled step: wait until it is known
            # (a flight is reproducible whatever its take-off took)
            self._pre_k0.append(s)
            return
        self._inject(s)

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
        est = self.estimators.get(s.sender_id)
        if est is None:
            est = self.estimators[s.sender_id] = make_estimator(self.ac.use_kf, self.ac.kf)
        est.update(s)
        self.latest_heard[s.sender_id] = s

    def on_presence(self, uav_id: int, present: bool) -> None:
        if present:
            self._left.discard(uav_id)
        if not present and uav_id != self.ac.uav_id:
            # its agent is gone (its vehicle is not: the estimate is kept for separation
            # only, see _on_telemetry); a restarted agent starts a fresh sequence
            log.info("uav %d: uav %d left", self.ac.uav_id, uav_id)
            self._left.add(uav_id)
            self.gate.forget(uav_id)
            self.heard_stamp.pop(uav_id, None)
            self._heard_event.set()
            if (self.flying and not self.done.is_set() and uav_id != self.mission.consensus.leader_id
                    and uav_id not in self._stale_nbrs):
                self._stale_nbrs.add(uav_id)
                self._event("neighbour_lost", f"uav {uav_id} left")

    async def _sync(self, stamp_ms: int) -> None:
        """Lockstep: wait until every present vehicle's sample for ``stamp_ms`` was heard."""
        deadline = time.monotonic() + self.ac.sync_timeout_s
        while True:
            waiting = [i for i in self.bus.present if i != self.ac.uav_id and i not in self.laggards
                       and self.heard_stamp.get(i, -1) < stamp_ms]
            if not waiting:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                self.sync_timeouts += 1
                self.laggards.update(waiting)
                log.debug("uav %d: no step-%d sample from %s", self.ac.uav_id, stamp_ms, waiting)
                return
            self._heard_event.clear()
            try:
                await asyncio.wait_for(self._heard_event.wait(), left)
            except TimeoutError:
                pass

    # -- outbound ----------------------------------------------------------------------------
    def _publish(self, tel: Any, clearance_m: float) -> None:
        if self.pub is None:
            return
        state = state_from_telemetry(tel)
        vel = velocity_ned(state)
        flags = self.flags
        if tel.armed:
            flags |= Flags.ARMED
        if tel.mode == "offboard" or tel.mode == "guided":
            flags |= Flags.OFFBOARD
        self.pub.put(StateSample(self.ac.uav_id, self.pub.next_seq(), int(tel.time_boot_ms),
                                 time.time_ns() // 1000, (float(state[0]), float(state[1])),
                                 (float(vel[0]), float(vel[1])), float(state[2]), float(state[3]),
                                 clearance_m, flags))

    # -- control -------------------------------------------------------------------------
    async def _on_telemetry(self, tel: Any) -> None:
        self.now_ms = int(tel.time_boot_ms)
        self._watch_link()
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
        self._publish(tel, clearance)
        if not self.flying or self.done.is_set():
            return
        if dist_cm is None:
            self.link.set_velocity_setpoint((0.0, 0.0), 0.0)  # no sensor: do not move
            return
        in_offboard = tel.mode in OFFBOARD_MODES
        if self.k0_ms is None:
            if self._vehicle_lost(tel, self.steps):
                return
            if in_offboard and self.ac.lockstep and not self._rejoining:
                # a common first step: the first one at which every present vehicle is
                # under setpoint control (all agents decide on the same samples)
                await self._sync(self.now_ms)
                others = [i for i in self.bus.present if i != self.ac.uav_id]
                in_offboard = all(self.heard_flags.get(i, (-1, Flags(0)))[0] == self.now_ms
                                  and self.heard_flags[i][1] & Flags.OFFBOARD for i in others)
            if not in_offboard:
                await self.link.send_velocity_setpoint((0.0, 0.0), 0.0, self.now_ms)
                return
            self.k0_ms = self.now_ms
            while self._pre_k0:
                s = self._pre_k0.popleft()
                if self.now_ms - s.stamp_ms <= self.ac.stale_ms:  # older ones would be dropped as stale
                    self._inject(s)
        steps = int(round((self.now_ms - self.k0_ms) / (self.cfg.kin.dt_s * 1000)))
        state = state_from_telemetry(tel)
        if self.role == LEADER and steps > 0:
            out = onboard_outcome(state, dist_cm, steps, self.mission, self.cfg)
            if out != RUNNING:
                self._finish(OUTCOME_NAMES[out], steps, ok=out == SUCCESS)
                return
        if self._vehicle_lost(tel, steps):
            return
        if not in_offboard:
            if not self._recovering and self._failsafe_announced():
                # the vehicle says its setpoint-loss failsafe fired (our setpoints were late:
                # a stalled computer, a link that was out): not a pilot, re-engage
                self._recovering = True
                self._recovery_task = asyncio.ensure_future(self._recover())
            if self._recovering:  # a failsafe during a link outage: re-engaging offboard
                await self.link.send_velocity_setpoint((0.0, 0.0), 0.0, self.now_ms)
                return
            # a healthy link saw the vehicle leave setpoint control: a pilot / GCS (or the
            # vehicle's own failsafe) took over, and the agent respects it
            self._finish(f"left_offboard:{tel.mode}", steps, ok=False)
            return
        if self.role != LEADER:
            if self.leader_done is not None:
                ok = not (self.leader_done.flags & Flags.FAILED)
                self._finish("leader_done" if ok else "leader_failed", steps, ok=ok)
                return
            if steps >= self.mission.max_steps + 50:
                self._finish("timeout", steps, ok=False)
                return
        if self.ac.lockstep:
            await self._sync(self.now_ms)
        t0 = time.perf_counter_ns()
        for s in self.faults.release(self.now_ms):
            self._accept(s)
        leader_age = None
        holding = False
        if self.role != LEADER:
            lid = self.mission.consensus.leader_id
            ls = None if lid in self._left else self.latest_heard.get(lid)
            leader_age = state_age_ms(self.now_ms, None if ls is None else ls.stamp_ms)
            verdict = self._watch_leader(leader_age, lid)
            if verdict == LEADER_LOST:
                self._finish("leader_lost", steps, ok=False)
                return
            holding = verdict == LEADER_STALE
        fresh = fresh_ids({i: s.stamp_ms for i, s in self.latest_heard.items()}, self.now_ms,
                          self.ac.stale_ms) - self._left
        self._watch_neighbours(fresh)
        t_s = self.now_ms / 1000.0
        heard = {i: est.predict_to(t_s) for i, est in self.estimators.items() if est.t_s is not None and i in fresh}
        # a vehicle whose state went stale (its link or agent is down) is still there: its
        # failsafe flies the last setpoint, then holds. It is kept clear of at its last
        # prediction (clamped to the estimator's horizon) until it reports DONE (landing)
        others = dict(heard)
        for i, est in self.estimators.items():
            if i not in heard and est.t_s is not None and not self.latest_heard[i].flags & Flags.DONE:
                others[i] = est.predict_to(t_s)
        dec = hold_decision(state, self.cfg) if holding else self.core.decide(state, dist_cm, heard, others)
        heard_log = {i: (float(p[0]), float(p[1])) for i, (p, _v) in heard.items()}
        await self.link.send_velocity_setpoint(dec.vel_ned_m_s, dec.yaw_rate_rad_s, self.now_ms)
        self.tick_latency_us.append((time.perf_counter_ns() - t0) / 1000.0)
        if self.first_tick_s is None:
            self.first_tick_s = time.monotonic()
        self.last_tick_s = time.monotonic()
        self.steps = steps
        lg = self.log
        lg.stamp_ms.append(self.now_ms)
        lg.pos_m.append((float(state[0]), float(state[1])))
        lg.heading_rad.append(float(state[2]))
        lg.speed_m_s.append(float(state[3]))
        lg.cmd.append(dec.cmd)
        lg.gains.append(dec.gains)
        lg.clearance_m.append(clearance)
        lg.heard.append(heard_log)
        lg.leader_age_ms.append(leader_age)
        lg.holding.append(holding)
        if self.step_listeners:
            ages = [self.now_ms - s.stamp_ms for s in self.latest_heard.values()]
            row = {"uav_id": self.ac.uav_id, "step": steps, "stamp_ms": self.now_ms,
                   "pos_m": lg.pos_m[-1], "heading_rad": lg.heading_rad[-1], "speed_m_s": lg.speed_m_s[-1],
                   "cmd": dec.cmd, "gains": [None if math.isnan(x) else x for x in dec.gains],
                   "clearance_m": None if math.isinf(clearance) else clearance,
                   "tick_us": self.tick_latency_us[-1], "max_state_age_ms": max(ages) if ages else None,
                   "leader_age_ms": leader_age, "holding": holding}
            for fn in list(self.step_listeners):
                fn(row)

    # -- faults ------------------------------------------------------------------------
    def _watch_leader(self, age_ms: int | None, leader_id: int) -> str:
        """Follower: the leader-state verdict of this step, with its events."""
        was = self._leader_unusable_since
        verdict, self._leader_unusable_since = leader_watch(
            age_ms, self.now_ms, was, self.ac.stale_ms, int(round(self.ac.leader_lost_s * 1000)))
        if was is None and verdict != LEADER_FRESH:
            why = "left" if leader_id not in self.bus.present and leader_id in self.heard_ever else (
                "never heard" if age_ms is None else f"{age_ms} ms old")
            self._event("leader_stale", why)
        elif was is not None and verdict == LEADER_FRESH:
            self._event("leader_fresh", f"after {self.now_ms - was} ms")
        if verdict == LEADER_LOST:
            self._event("leader_lost", f"no usable leader state for {self.now_ms - self._leader_unusable_since} ms")
        return verdict

    def _watch_neighbours(self, fresh: set[int]) -> None:
        lid = self.mission.consensus.leader_id
        for i in sorted(set(self.estimators) - fresh - self._stale_nbrs):
            if i != lid or self.role == LEADER:
                self._stale_nbrs.add(i)
                self._event("neighbour_lost", f"uav {i} {self.now_ms - self.latest_heard[i].stamp_ms} ms old")
        for i in sorted(self._stale_nbrs & fresh):
            self._stale_nbrs.discard(i)
            self._event("neighbour_back", f"uav {i}")

    def _vehicle_lost(self, tel: Any, steps: int) -> bool:
        """A crash or a reboot ends this agent's flight (an outcome, never an exception)."""
        cond = vehicle_condition(bool(tel.armed), int(getattr(self.link, "system_status", 0) or 0))
        if cond == VEHICLE_OK:
            return False
        text = self._last_status_text()
        detail = f"armed {bool(tel.armed)}, mode {tel.mode}" + (f": {text}" if text else "")
        self._event(cond, detail)
        self._finish(cond, steps, ok=False)
        return True

    def _last_status_text(self, within_s: float = 2.0) -> str:
        """The vehicle's latest STATUSTEXT if it came in the last ``within_s`` (wall)."""
        texts = getattr(self.link, "status_texts", None)
        if not texts:
            return ""
        try:
            t, _sev, text = texts[-1]
        except (IndexError, TypeError, ValueError):
            return ""
        return str(text) if time.monotonic() - float(t) <= within_s else ""

    def _failsafe_announced(self, within_s: float = 3.0) -> bool:
        """A STATUSTEXT announcing a failsafe came in the last ``within_s`` (wall), newer
        than the last one acted on."""
        texts = getattr(self.link, "status_texts", None)
        if not texts:
            return False
        now = time.monotonic()
        for item in reversed(texts):
            try:
                t, _sev, text = item
                t = float(t)
            except (TypeError, ValueError):
                continue
            if now - t > within_s or t <= self._failsafe_text_t:
                return False
            if "failsafe" in str(text).lower():
                self._failsafe_text_t = t
                return True
        return False

    def _watch_link(self) -> None:
        """On every telemetry: a gap in the vehicle clock (or a silence the wall-clock
        watchdog reported) means the link was out; then check the vehicle's mode and
        re-engage offboard if its failsafe took over meanwhile."""
        prev = self._last_tel_ms
        self._last_tel_ms = self.now_ms
        self._last_tel_wall = time.monotonic()
        gap = telemetry_gap(prev, self.now_ms, self.ac.link_gap_ms)
        if not (self.flying and not self.done.is_set() and (gap or self._silent_reported)):
            self._silent_reported = False
            return
        if not self._silent_reported:
            self._event("link_silent", f"no telemetry for {self.now_ms - (prev or 0)} ms (vehicle clock)")
        self._silent_reported = False
        self._event("link_back", f"after {self.now_ms - (prev or 0)} ms")
        if not self._recovering:
            self._recovering = True
            self._recovery_task = asyncio.ensure_future(self._recover())

    async def _link_watchdog(self) -> None:
        """Wall clock: report a silent link while flying (the gap is only seen when it ends)."""
        while True:
            await asyncio.sleep(0.25)
            last = self._last_tel_wall
            if (self.flying and not self.done.is_set() and not self._silent_reported and last is not None
                    and time.monotonic() - last > self.ac.link_silent_s):
                self._silent_reported = True
                self._event("link_silent", f"no telemetry for {time.monotonic() - last:.1f} s (wall clock)")

    async def _fresh_mode(self) -> str:
        """The vehicle's mode now: ask for a HEARTBEAT (the one announcing a failsafe may
        have been lost in the outage); the latest known mode when that fails."""
        link = self.link
        ask = getattr(link, "command_long", None)
        if ask is not None:
            try:
                await ask(MAV_CMD_REQUEST_MESSAGE, (float(MAVLINK_MSG_ID_HEARTBEAT),), timeout_s=2.0)
            except Exception as exc:  # noqa: BLE001 - a refused request leaves the last known mode
                log.info("uav %d: heartbeat request: %s", self.ac.uav_id, exc)
        mode = getattr(link, "mode", None)
        if mode is None and link.latest is not None:
            mode = link.latest.mode
        return str(mode)

    async def _recover(self) -> None:
        """After a link outage: if the vehicle left offboard meanwhile (its setpoint-loss
        failsafe), re-engage it (bounded retries); if that fails, end the flight."""
        try:
            mode = await self._fresh_mode()
            if mode in OFFBOARD_MODES or self.done.is_set():
                return
            self._event("failsafe", mode)
            for attempt in range(1, self.ac.failsafe_retries + 1):
                if self.done.is_set():
                    return
                try:
                    self.link.set_velocity_setpoint((0.0, 0.0), 0.0)
                    await self.link.start_offboard()
                    self._event("failsafe_recovered", mode)
                    return
                except Exception as exc:  # noqa: BLE001 - retried, then an outcome
                    log.warning("uav %d: re-engaging offboard (try %d): %s", self.ac.uav_id, attempt, exc)
                    await asyncio.sleep(0.2)
            self._finish(f"failsafe:{mode}", self.steps, ok=False)
        except Exception as exc:  # noqa: BLE001 - never an unhandled exception in an agent
            log.exception("uav %d: failsafe recovery failed", self.ac.uav_id)
            self.error = f"recovery: {type(exc).__name__}: {exc}"
            self.stop("error")
        finally:
            self._recovering = False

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
            self._finish(reason, self.steps, ok=False)

    # -- lifecycle ----------------------------------------------------------------------
    async def _telemetry_loop(self) -> None:
        async for tel in self.link.telemetry_stream():
            if self._closing:
                return
            try:
                await self._on_telemetry(tel)
            except Exception as exc:  # a control bug must not stop publishing or landing
                log.exception("uav %d: control step failed", self.ac.uav_id)
                self.error = f"control: {type(exc).__name__}: {exc}"
                self.stop("error")

    async def _wait_start(self) -> None:
        """Every expected (else present) agent airborne and ready, or the barrier times out."""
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
        """The whole lifecycle; never raises (errors are in the result)."""
        landed = False
        self.pub = self.bus.declare_vehicle(self.ac.uav_id)
        self.bus.add_state_listener(self.on_sample)
        self.bus.add_presence_listener(self.on_presence)
        helpers = [asyncio.create_task(self._telemetry_loop(), name=f"uav{self.ac.uav_id}-telemetry"),
                   asyncio.create_task(self._link_watchdog(), name=f"uav{self.ac.uav_id}-link-watchdog")]
        if stop is not None:
            helpers.append(asyncio.create_task(self._watch_stop(stop), name=f"uav{self.ac.uav_id}-stop"))
        try:
            landed = await self._lifecycle()
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            log.error("uav %d: %s", self.ac.uav_id, self.error)
        finally:
            # cooperative end first: a cancellation racing a wake-up can be lost in
            # Python 3.11's wait_for, and the link's close ends its stream anyway
            self._closing = True
            if self._recovery_task is not None:
                helpers.append(self._recovery_task)
            for t in helpers:
                t.cancel()
            await asyncio.wait(helpers, timeout=1.0)
            self.bus.remove_state_listener(self.on_sample)
            self.bus.remove_presence_listener(self.on_presence)
            self.pub.close()
        fly_wall = (self.last_tick_s - self.first_tick_s) if self.first_tick_s is not None else 0.0
        return AgentResult(self.ac.uav_id, self.role, self.outcome, self.steps, self.log, dict(self.drops),
                           dict(getattr(self.link, "stats", {}) or {}), self.tick_latency_us,
                           self.sync_timeouts, landed, self.error, fly_wall, self.bus_latency_us[-2000:],
                           list(self.events), dict(self.faults.counts))

    async def _watch_stop(self, stop: asyncio.Event) -> None:
        await stop.wait()
        self.stop()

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
        if not rejoin:
            await link.arm()
        try:
            if not rejoin:
                await link.takeoff(self.mission.takeoff_alt_m)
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
            if self._on_ground():
                log.info("uav %d: vehicle disarmed on the ground: not landing", self.ac.uav_id)
            else:
                try:
                    link.set_velocity_setpoint((0.0, 0.0), 0.0)
                    await link.hold()
                except Exception as exc:
                    log.warning("uav %d: hold failed: %s", self.ac.uav_id, exc)
                log.debug("uav %d: landing", self.ac.uav_id)
                await link.land()  # returns when landed and disarmed
                log.debug("uav %d: landed and disarmed", self.ac.uav_id)
        return True

    def _armed(self) -> bool | None:
        armed = getattr(self.link, "armed", None)
        if armed is None and self.link.latest is not None:
            armed = self.link.latest.armed
        return None if armed is None else bool(armed)

    def _on_ground(self) -> bool:
        return self._armed() is False

    async def _airborne_already(self, timeout_s: float = 3.0) -> bool:
        """Armed (HEARTBEAT) and, from the first telemetry, above ground."""
        if not getattr(self.link, "armed", False):
            return False
        deadline = time.monotonic() + timeout_s
        while self.link.latest is None and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        tel = self.link.latest
        return tel is not None and already_flying(bool(getattr(self.link, "armed", False)), getattr(tel, "down_m", None),
                                                  self.mission.takeoff_alt_m)
