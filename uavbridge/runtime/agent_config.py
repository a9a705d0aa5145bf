"""What one onboard agent is configured with (:class:`AgentConfig`), validated once.

A bad value is refused when the config is built, with one line naming the field
(:class:`AgentConfigError`, a ``ValueError`` and a ``UserError``: the CLI prints it as is),
instead of surfacing mid-flight as a hang or a wrong verdict.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.runtime.cores import Mission
from uavbridge.step import SETTLE_STEPS
from uavbridge.runtime.estimator import KfConfig
from uavbridge.models.geodesy import DEFAULT_ORIGIN, GeoPoint
from uavbridge.runtime.faults import FaultConfig
from uavbridge.runtime.frames import DEFAULT_EPOCH_UNIX_MS


class AgentConfigError(UserError, ValueError):
    """One field of an AgentConfig is out of range; the message names it, on one line."""


def _is_int(x) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _is_real(x) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and math.isfinite(float(x))


@dataclass(frozen=True)
class AgentConfig:
    uav_id: int
    mission: Mission
    cfg: Config = Config()
    use_kf: bool = True
    kf: KfConfig = KfConfig()
    faults: FaultConfig = FaultConfig()
    #: lockstep: every step, the agent waits until every present vehicle's sample for this
    #: step has arrived, so the flight is deterministic; sync_timeout_s (wall) is only the
    #: watchdog for a hung agent (not a pacing timeout)
    lockstep: bool = False
    sync_timeout_s: float = 30.0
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
    #: the mission frame's origin (every agent the same): positions are published and
    #: decided about it (docs/models.md "Frames and clocks")
    origin: GeoPoint = GeoPoint(*DEFAULT_ORIGIN)
    #: the swarm clock's epoch, UTC ms (every agent the same): swarm time = UTC - epoch
    epoch_unix_ms: int = DEFAULT_EPOCH_UNIX_MS
    #: after its arrival the leader holds at the goal until its formation has settled, or
    #: this many steps (0: the flight ends at the arrival), as `eval --formation` flies it
    settle_steps: int = SETTLE_STEPS
    #: a follower's decision is made with those of the process's other followers deciding
    #: in the same event-loop turns, in one call (:mod:`uavbridge.runtime.batching`; the
    #: same decision bit for bit, less CPU); False: each alone
    batch_decisions: bool = True

    def __post_init__(self) -> None:
        def bad(name: str, why: str, value) -> AgentConfigError:
            return AgentConfigError(f"AgentConfig.{name} {why} (got {value!r})")

        if not isinstance(self.mission, Mission):
            raise bad("mission", "must be a Mission", type(self.mission).__name__)
        n = self.mission.consensus.n_uav
        if not _is_int(self.uav_id) or not 1 <= self.uav_id <= n:
            raise bad("uav_id", f"must be a vehicle of the mission's topology, 1..{n}", self.uav_id)
        for x in self.expected_ids:
            if not _is_int(x) or not 1 <= x <= n:
                raise bad("expected_ids", f"must be vehicles of the mission's topology, 1..{n}", self.expected_ids)
        if not _is_real(self.mission.takeoff_alt_m) or self.mission.takeoff_alt_m <= 0:
            raise bad("mission.takeoff_alt_m", "must be > 0 m", self.mission.takeoff_alt_m)
        if not _is_int(self.mission.max_steps) or self.mission.max_steps < 1:
            raise bad("mission.max_steps", "must be an integer >= 1", self.mission.max_steps)
        for name in ("use_kf", "lockstep", "batch_decisions"):
            if not isinstance(getattr(self, name), bool):
                raise bad(name, "must be True or False", getattr(self, name))
        for name in ("stale_ms", "link_gap_ms"):
            v = getattr(self, name)
            if not _is_int(v) or v <= 0:
                raise bad(name, "must be an integer > 0 ms", v)
        for name in ("sync_timeout_s", "leader_lost_s", "link_silent_s"):
            v = getattr(self, name)
            if not _is_real(v) or v <= 0:
                raise bad(name, "must be > 0 s", v)
        if not _is_real(self.start_barrier_s) or self.start_barrier_s < 0:
            raise bad("start_barrier_s", "must be >= 0 s", self.start_barrier_s)
        if not _is_int(self.settle_steps) or self.settle_steps < 0:
            raise bad("settle_steps", "must be an integer >= 0", self.settle_steps)
        if not _is_int(self.failsafe_retries) or self.failsafe_retries < 0:
            raise bad("failsafe_retries", "must be an integer >= 0", self.failsafe_retries)
        if not isinstance(self.origin, GeoPoint):
            raise bad("origin", "must be a GeoPoint", self.origin)
        if not _is_int(self.epoch_unix_ms) or self.epoch_unix_ms < 0:
            raise bad("epoch_unix_ms", "must be an integer >= 0 ms", self.epoch_unix_ms)

    @property
    def role(self) -> str:
        return self.mission.role_of(self.uav_id)
