"""The arena as a geofence (paper eq 9: the kinematics clip every vehicle to the arena's
bounds, so a vehicle is stopped at the boundary, never beyond it). Pure: per vehicle, fed
its position after each world step, it keeps what FENCE_STATUS reports.

A vehicle is *in breach* while it is pressed against the boundary (within
:data:`EDGE_M` of a bound, or outside): the fence is what stopped it. Each entry into breach
counts once and stamps ``breach_time``; back inside, ``breach_status`` returns to 0 (the
count and the time are kept, as on PX4/ArduPilot). Mitigation: FENCE_MITIGATE_VEL_LIMIT
(the arena clips the motion)."""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

#: within this distance of a bound a vehicle counts as stopped by the fence, m
EDGE_M = 1e-6


def in_breach(x_m: float, y_m: float, lo: tuple[float, float], hi: tuple[float, float]) -> bool:
    return not (lo[0] + EDGE_M < x_m < hi[0] - EDGE_M and lo[1] + EDGE_M < y_m < hi[1] - EDGE_M)


@dataclass
class FenceState:
    breached: bool = False
    count: int = 0
    time_ms: int = 0

    def update(self, breach: bool, now_ms: int) -> bool:
        """The vehicle's breach state after a step; True when a new breach began."""
        new = breach and not self.breached
        if new:
            self.count = min(self.count + 1, 0xFFFF)
            self.time_ms = now_ms & 0xFFFFFFFF
        self.breached = breach
        return new

    def status_fields(self) -> dict:
        """FENCE_STATUS's fields."""
        return dict(breach_status=int(self.breached), breach_count=self.count,
                    breach_type=mavlink2.FENCE_BREACH_BOUNDARY if self.breached or self.count else
                    mavlink2.FENCE_BREACH_NONE, breach_time=self.time_ms,
                    breach_mitigation=mavlink2.FENCE_MITIGATE_VEL_LIMIT)
