"""Fault supervision of one onboard agent: pure verdicts and a state machine, no I/O.

The agent feeds :class:`Supervisor` what it observes (a telemetry stamp, the vehicle's
HEARTBEAT state and STATUSTEXTs, a neighbour's liveliness, the wall clock, the outcome of
an offboard re-engage) and carries out the actions it returns, in order:

* :class:`Report` - an event for the result's ``events`` (and the log writers);
* :class:`Hold` - no control decision this step: zero velocity;
* :class:`EndFlight` - the flight is over with this outcome (the lifecycle then holds
  and lands, unless the vehicle is disarmed on the ground);
* :class:`ReEngage` - start re-engaging offboard (the agent asks the vehicle for its
  mode, then calls :meth:`Supervisor.recovery_mode`, :meth:`~Supervisor.reengaged` /
  :meth:`~Supervisor.reengage_failed`, and :meth:`~Supervisor.recovery_over` at the end).

States (each an explicit attribute):

* ``leader`` (a follower's view of its leader's state): FRESH -> STALE (older than
  ``stale_ms``, or its agent left) -> FRESH again, or -> LOST after ``leader_lost_ms``
  unusable (end of flight);
* ``link``: UP -> SILENT (no telemetry for ``link_silent_s`` of wall clock) -> UP on the
  next telemetry; a gap of ``link_gap_ms`` in the vehicle clock is a silence seen as it ends;
* ``recovery``: IDLE -> RECOVERING (after a silence, or a failsafe announced by the
  vehicle) -> IDLE when the re-engage task ends;
* ``stale_neighbours`` / ``left``: the neighbours not used for the formation, and those
  whose liveliness token went away.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

#: HEARTBEAT system_status values (MAV_STATE) the supervisor acts on
MAV_STATE_BOOT = mavlink2.MAV_STATE_BOOT
MAV_STATE_CRITICAL = mavlink2.MAV_STATE_CRITICAL
MAV_STATE_EMERGENCY = mavlink2.MAV_STATE_EMERGENCY
#: MAV_CMD_REQUEST_MESSAGE and the HEARTBEAT message id (ask the vehicle for its mode now)
MAV_CMD_REQUEST_MESSAGE = mavlink2.MAV_CMD_REQUEST_MESSAGE
MAVLINK_MSG_ID_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
OFFBOARD_MODES = ("offboard", "guided")

LEADER_FRESH, LEADER_STALE, LEADER_LOST = "fresh", "stale", "lost"
VEHICLE_OK, VEHICLE_CRASHED, VEHICLE_REBOOTED = "ok", "vehicle_crashed", "vehicle_rebooted"


# ---------------------------------------------------------------------------- verdicts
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


def fresh_ids(stamps_ms: Mapping[int, int], now_ms: int, stale_ms: int) -> set[int]:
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


def recent_text(texts: Sequence, now_s: float, within_s: float = 2.0) -> str:
    """The latest STATUSTEXT (``(monotonic s, severity, text)``) if it came in the last
    ``within_s`` before ``now_s``, else ""."""
    if not texts:
        return ""
    try:
        t, _sev, text = texts[-1]
    except (IndexError, TypeError, ValueError):
        return ""
    return str(text) if now_s - float(t) <= within_s else ""


def failsafe_text_time(texts: Iterable, now_s: float, after_s: float, within_s: float = 3.0) -> float | None:
    """The receive time of the newest STATUSTEXT announcing a failsafe that came in the
    last ``within_s`` and after ``after_s`` (the last one acted on); None when none did."""
    for item in reversed(list(texts)):
        try:
            t, _sev, text = item
            t = float(t)
        except (TypeError, ValueError):
            continue
        if now_s - t > within_s or t <= after_s:
            return None
        if "failsafe" in str(text).lower():
            return t
    return None


# ---------------------------------------------------------------------------- actions
@dataclass(frozen=True)
class Report:
    """An event for the result's ``events``."""

    event: str
    detail: str = ""


@dataclass(frozen=True)
class Hold:
    """No control decision this step: zero velocity."""


@dataclass(frozen=True)
class EndFlight:
    """The flight is over (the lifecycle holds and lands unless the vehicle is on the ground)."""

    outcome: str
    ok: bool = False


@dataclass(frozen=True)
class ReEngage:
    """Start re-engaging offboard (the vehicle's failsafe may have taken over)."""


Action = Report | Hold | EndFlight | ReEngage


def ends_flight(actions: Iterable[Action]) -> EndFlight | None:
    """The EndFlight among ``actions``, if any."""
    return next((a for a in actions if isinstance(a, EndFlight)), None)


# ---------------------------------------------------------------------------- states
class LinkState(enum.Enum):
    UP = "up"
    SILENT = "silent"  # reported silent on the wall clock, no telemetry since


class RecoveryState(enum.Enum):
    IDLE = "idle"
    RECOVERING = "recovering"  # a re-engage task runs


@dataclass(frozen=True)
class SupervisorConfig:
    uav_id: int
    leader_id: int
    is_leader: bool
    stale_ms: int = 1000
    leader_lost_ms: int = 3000
    link_gap_ms: int = 1000
    link_silent_s: float = 1.5
    failsafe_retries: int = 3


@dataclass
class Supervisor:
    """The agent's fault state machine (the module docstring)."""

    cfg: SupervisorConfig
    leader: str = LEADER_FRESH
    leader_unusable_since_ms: int | None = None
    link: LinkState = LinkState.UP
    recovery: RecoveryState = RecoveryState.IDLE
    last_tel_ms: int | None = None
    last_tel_wall_s: float | None = None
    stale_neighbours: set[int] = field(default_factory=set)
    left: set[int] = field(default_factory=set)
    failsafe_text_s: float = -math.inf  # the last failsafe STATUSTEXT acted on (monotonic s)

    @property
    def recovering(self) -> bool:
        return self.recovery is RecoveryState.RECOVERING

    def _begin_recovery(self) -> list[Action]:
        if self.recovering:
            return []
        self.recovery = RecoveryState.RECOVERING
        return [ReEngage()]

    # -- the link ---------------------------------------------------------------------
    def on_telemetry(self, now_ms: int, wall_s: float, active: bool) -> list[Action]:
        """Every telemetry (``active``: the agent flies and the flight is not over): a gap
        in the vehicle clock, or a silence reported meanwhile, means the link was out."""
        prev = self.last_tel_ms
        self.last_tel_ms, self.last_tel_wall_s = now_ms, wall_s
        was_silent = self.link is LinkState.SILENT
        self.link = LinkState.UP
        if not (active and (telemetry_gap(prev, now_ms, self.cfg.link_gap_ms) or was_silent)):
            return []
        out: list[Action] = []
        if not was_silent:
            out.append(Report("link_silent", f"no telemetry for {now_ms - (prev or 0)} ms (vehicle clock)"))
        out.append(Report("link_back", f"after {now_ms - (prev or 0)} ms"))
        return out + self._begin_recovery()

    def on_wall_clock(self, wall_s: float, active: bool, alive_s: float | None = None) -> list[Action]:
        """The wall-clock watchdog: a link silent while flying is reported as it happens
        (the vehicle-clock gap is only seen when it ends). ``alive_s``: when anything last
        came from the vehicle, if that counts too (lockstep: a waiting world still sends
        HEARTBEATs)."""
        last = self.last_tel_wall_s
        if last is not None and alive_s is not None:
            last = max(last, alive_s)
        if (active and self.link is LinkState.UP and last is not None
                and wall_s - last > self.cfg.link_silent_s):
            self.link = LinkState.SILENT
            return [Report("link_silent", f"no telemetry for {wall_s - last:.1f} s (wall clock)")]
        return []

    # -- the vehicle --------------------------------------------------------------------
    def on_vehicle(self, armed: bool, mode: str, system_status: int, texts: Sequence, wall_s: float) -> list[Action]:
        """A crash or a reboot ends the flight (an outcome, never an exception)."""
        cond = vehicle_condition(bool(armed), int(system_status))
        if cond == VEHICLE_OK:
            return []
        text = recent_text(texts, wall_s)
        detail = f"armed {bool(armed)}, mode {mode}" + (f": {text}" if text else "")
        return [Report(cond, detail), EndFlight(cond)]

    def on_left_offboard(self, mode: str, texts: Sequence, wall_s: float) -> list[Action]:
        """The vehicle is out of setpoint control in flight. Its own failsafe (announced,
        or during a link outage: recovering) is re-engaged; otherwise a pilot / GCS took
        over and that is respected."""
        out: list[Action] = []
        if not self.recovering:
            t = failsafe_text_time(texts, wall_s, self.failsafe_text_s)
            if t is not None:
                self.failsafe_text_s = t
                out += self._begin_recovery()
        if self.recovering:
            return out + [Hold()]
        return [EndFlight(f"left_offboard:{mode}")]

    # -- re-engaging offboard ---------------------------------------------------------
    def recovery_mode(self, mode: str, over: bool) -> list[Action]:
        """The vehicle's mode once asked after a silence (``over``: the flight ended
        meanwhile): [] when nothing is to be done, else the failsafe's report (and the end
        when no re-engage is allowed)."""
        if mode in OFFBOARD_MODES or over:
            return []
        out: list[Action] = [Report("failsafe", mode)]
        if self.cfg.failsafe_retries <= 0:
            out.append(EndFlight(f"failsafe:{mode}"))
        return out

    def reengaged(self, mode: str) -> list[Action]:
        return [Report("failsafe_recovered", mode)]

    def reengage_failed(self, attempt: int, mode: str) -> list[Action]:
        """Try ``attempt`` (1-based) was refused: retry, or give up after the last."""
        return [EndFlight(f"failsafe:{mode}")] if attempt >= self.cfg.failsafe_retries else []

    def recovery_over(self) -> None:
        self.recovery = RecoveryState.IDLE

    # -- the swarm ----------------------------------------------------------------------
    def on_presence(self, uav_id: int, present: bool, active: bool) -> list[Action]:
        """A liveliness token came or went. A departed neighbour (its agent is gone, its
        vehicle is not) is no longer used for the formation."""
        if present:
            self.left.discard(uav_id)
            return []
        if uav_id == self.cfg.uav_id:
            return []
        self.left.add(uav_id)
        if active and uav_id != self.cfg.leader_id and uav_id not in self.stale_neighbours:
            self.stale_neighbours.add(uav_id)
            return [Report("neighbour_lost", f"uav {uav_id} left")]
        return []

    def on_leader(self, now_ms: int, stamp_ms: int | None, left_after_heard: bool) -> tuple[int | None, list[Action]]:
        """Follower, every control step: the leader's latest state ``stamp_ms`` (None: none)
        -> (its age, [Hold] while stale | [EndFlight] once lost | []).
        ``left_after_heard``: its liveliness went away after it was heard."""
        if self.cfg.uav_id == self.cfg.leader_id or self.cfg.is_leader:
            return None, []
        if self.cfg.leader_id in self.left:
            stamp_ms = None
        age = state_age_ms(now_ms, stamp_ms)
        was = self.leader_unusable_since_ms
        verdict, since = leader_watch(age, now_ms, was, self.cfg.stale_ms, self.cfg.leader_lost_ms)
        self.leader, self.leader_unusable_since_ms = verdict, since
        out: list[Action] = []
        if was is None and verdict != LEADER_FRESH:
            why = "left" if left_after_heard else ("never heard" if age is None else f"{age} ms old")
            out.append(Report("leader_stale", why))
        elif was is not None and verdict == LEADER_FRESH:
            out.append(Report("leader_fresh", f"after {now_ms - was} ms"))
        if verdict == LEADER_LOST:
            out += [Report("leader_lost", f"no usable leader state for {now_ms - since} ms"), EndFlight("leader_lost")]
        elif verdict == LEADER_STALE:
            out.append(Hold())
        return age, out

    def on_neighbours(self, now_ms: int, stamps_ms: Mapping[int, int]) -> tuple[set[int], list[Action]]:
        """Every control step: the latest stamp of each vehicle heard -> (the ones used for
        the formation: fresh and present, [neighbour_lost / neighbour_back reports])."""
        fresh = fresh_ids(stamps_ms, now_ms, self.cfg.stale_ms) - self.left
        out: list[Action] = []
        for i in sorted(set(stamps_ms) - fresh - self.stale_neighbours):
            if i != self.cfg.leader_id or self.cfg.is_leader:
                self.stale_neighbours.add(i)
                out.append(Report("neighbour_lost", f"uav {i} {now_ms - stamps_ms[i]} ms old"))
        for i in sorted(self.stale_neighbours & fresh):
            self.stale_neighbours.discard(i)
            out.append(Report("neighbour_back", f"uav {i}"))
        return fresh, out
