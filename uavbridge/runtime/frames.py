"""One mission frame and one swarm clock for every agent (pure, no I/O).

Each vehicle reports LOCAL_POSITION_NED about its own EKF origin (GPS_GLOBAL_ORIGIN, or
HOME_POSITION's point minus its local position) and stamps it with its own
``time_boot_ms``. An agent brings both onto what every agent shares before it publishes
or decides (docs/models.md "Frames and clocks"):

* :class:`MissionFrame`: position about the mission origin (scenario / ``--origin``),
  through the one geodesy (:mod:`uavbridge.models.geodesy`). A vehicle whose origin IS the
  mission origin is passed through untouched (bit-exact).
* :class:`VehicleClock`: swarm time, ms since the mission epoch (``--epoch``) on UTC, from
  the vehicle's SYSTEM_TIME pairs (time_unix_usec, time_boot_ms): ``swarm = boot + offset``
  with ``offset = unix_ms - boot_ms_of_pair - epoch_ms`` (integer ms: exact). The offset
  is kept while later pairs agree within :data:`RELEARN_TOLERANCE_MS` (GPS time jitter)
  and re-learned when they do not (a reboot, a GPS time step). A vehicle clock that goes
  backwards (a reboot restarts ``time_boot_ms``) before a fresh pair arrives keeps the
  swarm time where it was (never a negative age) until one does; a pair older than the
  reboot (its time_boot_ms ahead of the telemetry's) is ignored.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from uavbridge.models.geodesy import DEFAULT_ORIGIN, GeoPoint, reframe, rounded, to_geodetic

log = logging.getLogger(__name__)

#: the mission epoch when none is given: 2026-01-01T00:00:00Z, the SITL's simulated UTC at its step 0
DEFAULT_EPOCH_UNIX_MS = 1_767_225_600_000
#: SYSTEM_TIME pairs within this of the held offset do not move it (GPS time jitter)
RELEARN_TOLERANCE_MS = 50


@dataclass(frozen=True)
class MissionTelemetry:
    """A vehicle's telemetry in the mission frame (the fields the agent reads)."""

    time_boot_ms: int
    pos_ned_m: tuple[float, float]
    down_m: float
    vel_ned_m_s: tuple[float, float]
    heading_rad: float
    speed_m_s: float
    armed: bool
    mode: str


class MissionFrame:
    """Vehicle local NED -> mission NED (about ``origin``)."""

    def __init__(self, origin: GeoPoint = GeoPoint(*DEFAULT_ORIGIN)) -> None:
        self.origin = rounded(origin)  # what a vehicle announcing this origin would carry
        self._warned = False

    @staticmethod
    def vehicle_origin(gps_origin: GeoPoint | None, home: tuple[GeoPoint, tuple[float, float, float]] | None
                       ) -> GeoPoint | None:
        """The vehicle's EKF origin: GPS_GLOBAL_ORIGIN, else HOME_POSITION's point moved
        back by its local position, else None."""
        if gps_origin is not None:
            return gps_origin
        if home is not None:
            pt, (x, y, z) = home
            return rounded(to_geodetic(-x, -y, -z, pt))
        return None

    def to_mission(self, tel, own_origin: GeoPoint | None):
        """``tel`` (a TelemetryView) with its position in the mission frame; ``tel`` itself
        when the vehicle's origin is the mission origin, or unknown (then assumed to be,
        with one warning)."""
        if own_origin is None:
            if not self._warned:
                log.warning("no GPS_GLOBAL_ORIGIN / HOME_POSITION from the vehicle yet: its local frame is taken "
                            "as the mission frame")
                self._warned = True
            return tel
        if own_origin == self.origin:
            return tel
        n, e = reframe(float(tel.pos_ned_m[0]), float(tel.pos_ned_m[1]), own_origin, self.origin)
        # the vertical stays the vehicle's own (take-off and landing are about its ground)
        return MissionTelemetry(int(tel.time_boot_ms), (n, e), float(tel.down_m), tuple(tel.vel_ned_m_s),
                                float(tel.heading_rad),
                                float(tel.speed_m_s), bool(tel.armed), str(tel.mode))


class VehicleClock:
    """One vehicle's ``time_boot_ms`` -> swarm time (ms since the mission epoch)."""

    def __init__(self, epoch_unix_ms: int = DEFAULT_EPOCH_UNIX_MS, tolerance_ms: int = RELEARN_TOLERANCE_MS):
        self.epoch_ms = int(epoch_unix_ms)
        self.tolerance_ms = int(tolerance_ms)
        self.offset_ms: int | None = None
        self.relearned = 0  # times the offset moved after the first
        self.restarts = 0  # vehicle clock seen going backwards
        self._last_boot: int | None = None
        self._last_swarm: int | None = None

    def swarm_ms(self, boot_ms: int, pair: tuple[int, int] | None) -> int:
        """Swarm time of telemetry stamped ``boot_ms``, given the vehicle's latest
        SYSTEM_TIME ``pair`` (time_unix_usec, time_boot_ms) or None. Without any pair ever:
        the vehicle clock itself (offset 0)."""
        boot_ms = int(boot_ms)
        restarted = self._last_boot is not None and boot_ms < self._last_boot
        if restarted:
            self.restarts += 1
        usable = pair is not None and pair[0] > 0 and pair[1] <= boot_ms + self.tolerance_ms
        if usable:
            cand = pair[0] // 1000 - int(pair[1]) - self.epoch_ms
            if self.offset_ms is None:
                self.offset_ms = cand
            elif abs(cand - self.offset_ms) > self.tolerance_ms:
                log.info("vehicle clock offset re-learned: %+d ms", cand - self.offset_ms)
                self.offset_ms = cand
                self.relearned += 1
        elif restarted and self._last_swarm is not None:
            self.offset_ms = self._last_swarm - boot_ms  # no fresh pair yet: hold (no negative age)
        out = boot_ms + (self.offset_ms or 0)
        if self._last_swarm is not None and out < self._last_swarm and not restarted:
            out = self._last_swarm  # never backwards (a late, reordered sample)
        self._last_boot = boot_ms
        self._last_swarm = out
        return out
