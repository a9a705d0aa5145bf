"""The flight's live status line: listens to the bus (latest state of every vehicle).

It also watches the swarm's clock in real time (``realtime_speed``): the leader's
``stamp_ms`` (vehicle time) against this process's wall clock x the requested speed. When
the machine cannot keep up (the SITL and the agents fall behind the schedule), one
warning says so with the measured lag and the speed actually achieved; the flight goes on
at the speed the machine allows and ends as usual (the lag is in the summary:
:meth:`StatusMonitor.lag_report`)."""

from __future__ import annotations

import logging
import math
import sys
import time

import numpy as np

from uavbridge.config import Config
from uavbridge.models.consensus import Topology
from uavbridge.models.metrics import formation_rmse
from uavbridge.runtime.cores import Mission
from uavbridge.runtime.wire import Flags, StateSample


log = logging.getLogger(__name__)

#: real time: warn once the swarm's clock is this far behind the schedule, after at least
#: LAG_WARN_AFTER_S of wall time (take-off jitter is not a lag) ...
LAG_WARN_S = 1.0
LAG_WARN_AFTER_S = 5.0
#: ... and behind by this share of the scheduled vehicle time (slow, not merely late)
LAG_WARN_FRACTION = 0.1


class StatusMonitor:
    """Listens to the bus: latest state of every vehicle -> a live status line on stderr.

    ``realtime_speed``: the flight's real-time factor (None in lockstep: no schedule)."""

    def __init__(self, mission: Mission, cfg: Config, stream=None, period_s: float = 0.25, enabled: bool = True,
                 realtime_speed: float | None = None, clock=time.monotonic):
        self.mission = mission
        self.cfg = cfg
        self.topo = Topology.from_config(mission.consensus)
        self.latest: dict[int, StateSample] = {}
        self.stream = stream if stream is not None else sys.stderr
        self.period_s = period_s
        self.enabled = enabled
        self._last_print = 0.0
        self.k0_ms: int | None = None
        self.min_clearance_m = math.inf
        self.lines = 0
        self.realtime_speed = realtime_speed
        self._clock = clock
        self._t0: tuple[float, int] | None = None  # (wall s, leader stamp ms) of the first sample
        self._last_stamp_ms: int | None = None
        self.lag_s = 0.0  # latest: scheduled vehicle time - actual, s
        self.max_lag_s = 0.0
        self.achieved_speed: float | None = None
        self.lag_warned = False

    def on_sample(self, s: StateSample, recv_ns: int) -> None:
        self.latest[s.sender_id] = s
        leader = self.mission.consensus.leader_id
        if s.sender_id != leader:
            return
        if s.flags & Flags.OFFBOARD and self.k0_ms is None:
            self.k0_ms = s.stamp_ms
        if self.k0_ms is not None:
            self.min_clearance_m = min(self.min_clearance_m, s.clearance_m)
        now = self._clock()
        if self.realtime_speed is not None:
            self._watch_lag(now, s.stamp_ms)
        if self.enabled and now - self._last_print >= self.period_s:
            self._last_print = now
            self.stream.write("\r" + self.line() + "\x1b[K")
            self.stream.flush()
            self.lines += 1

    def _watch_lag(self, now: float, stamp_ms: int) -> None:
        last, self._last_stamp_ms = self._last_stamp_ms, stamp_ms
        if self._t0 is None or last is None or stamp_ms < last:  # first sample, or the leader's clock restarted
            self._t0 = (now, stamp_ms)
            return
        wall = now - self._t0[0]
        if wall <= 0:
            return
        done_s = (stamp_ms - self._t0[1]) / 1000.0
        due_s = wall * self.realtime_speed
        self.lag_s = due_s - done_s
        self.max_lag_s = max(self.max_lag_s, self.lag_s)
        self.achieved_speed = done_s / wall
        if (not self.lag_warned and wall >= LAG_WARN_AFTER_S and self.lag_s > LAG_WARN_S
                and self.lag_s > LAG_WARN_FRACTION * due_s):
            self.lag_warned = True
            if self.enabled and self.lines:
                self.stream.write("\n")
            log.warning("real time x%g: the swarm runs %.1f s behind its schedule after %.0f s (achieved x%.2f): "
                        "this machine cannot keep up; the flight goes on at the speed it allows (try a lower "
                        "--speed, fewer vehicles, or --lockstep)", self.realtime_speed, self.lag_s, wall,
                        self.achieved_speed)

    def lag_report(self) -> dict | None:
        """Real time: requested and achieved speed, final and largest lag (s of vehicle
        time), whether the warning fired; None in lockstep."""
        if self.realtime_speed is None:
            return None
        return {"speed_requested": self.realtime_speed, "speed_achieved": self.achieved_speed,
                "lag_s": self.lag_s, "max_lag_s": self.max_lag_s, "warned": self.lag_warned}

    def line(self) -> str:
        leader = self.mission.consensus.leader_id
        ls = self.latest.get(leader)
        if ls is None:
            return "waiting for the leader"
        step = 0 if self.k0_ms is None else (ls.stamp_ms - self.k0_ms) // int(self.cfg.kin.dt_s * 1000)
        dgoal = math.dist(ls.pos_ned_m, self.mission.goal_m)
        n = self.mission.consensus.n_uav
        rmse = "  -"
        if all(i in self.latest for i in range(1, n + 1)):
            pos = np.array([self.latest[i].pos_ned_m for i in range(1, n + 1)])
            rmse = f"{float(formation_rmse(pos, self.topo.offsets_m, self.topo.edges)):5.1f} m"
        clr = "inf" if math.isinf(self.min_clearance_m) else f"{self.min_clearance_m:.1f} m"
        return (f"step {step:4d}  t {ls.stamp_ms / 1000.0:6.1f} s  goal {dgoal:6.1f} m  "
                f"rmse {rmse}  min clearance {clr}  uavs {len(self.latest)}")

    def close(self) -> None:
        if self.enabled and self.lines:
            self.stream.write("\n")
            self.stream.flush()
