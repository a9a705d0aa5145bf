"""The flight's live status line: listens to the bus (latest state of every vehicle)."""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from uavbridge.config import Config
from uavbridge.models.consensus import Topology
from uavbridge.models.metrics import formation_rmse
from uavbridge.runtime.cores import Mission
from uavbridge.runtime.wire import Flags, StateSample


class StatusMonitor:
    """Listens to the bus: latest state of every vehicle -> a live status line on stderr."""

    def __init__(self, mission: Mission, cfg: Config, stream=None, period_s: float = 0.25, enabled: bool = True):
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

    def on_sample(self, s: StateSample, recv_ns: int) -> None:
        self.latest[s.sender_id] = s
        leader = self.mission.consensus.leader_id
        if s.sender_id != leader:
            return
        if s.flags & Flags.OFFBOARD and self.k0_ms is None:
            self.k0_ms = s.stamp_ms
        if self.k0_ms is not None:
            self.min_clearance_m = min(self.min_clearance_m, s.clearance_m)
        now = time.monotonic()
        if self.enabled and now - self._last_print >= self.period_s:
            self._last_print = now
            self.stream.write("\r" + self.line() + "\x1b[K")
            self.stream.flush()
            self.lines += 1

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
