"""Per-vehicle frames and clocks of the SITL (pure bookkeeping, no I/O).

The world is one NED frame about the SITL's home (``SitlConfig.home_*``, the mission
origin). What each vehicle reports is its own, as on a PX4 / ArduPilot swarm:

* origin (``separate_origins``): its EKF origin is where it got its first fix, its spawn
  point, on MAVLink's e7 grid (:func:`uavbridge.models.geodesy.rounded`), announced by
  GPS_GLOBAL_ORIGIN. LOCAL_POSITION_NED is about that origin (through the geodetic point,
  the one geodesy); GLOBAL_POSITION_INT and HOME_POSITION's point are the world position's
  geodetic point; HOME_POSITION's x, y, z are about the vehicle's origin. Shared: every
  origin is home and LOCAL_POSITION_NED the world position as before (bit-exact).
* clock (``stagger_boot``): ``time_boot_ms = boot_offset_ms(sysid) + sim time``, and a
  reboot restarts it at 0; shared: ``time_boot_ms = sim time`` for all (a reboot does not
  restart it). SYSTEM_TIME's ``time_unix_usec`` is the common simulated UTC
  (``utc_start_unix_ms`` + sim time), as GPS gives every real vehicle.
"""

from __future__ import annotations

from sim_sitl.config import SitlConfig, boot_offset_ms
from uavbridge.models.geodesy import GeoPoint, rounded, to_e7, to_geodetic, to_ned


class SitlFrames:
    """Origins and clocks of vehicles 1..N spawned at ``spawn_xy`` (world NED, m)."""

    def __init__(self, cfg: SitlConfig, spawn_xy: list[tuple[float, float]]) -> None:
        self.cfg = cfg
        self.home = GeoPoint(cfg.home_lat_deg, cfg.home_lon_deg, cfg.home_alt_m)
        self.separate = cfg.separate_origins
        self.spawn_xy = [(float(x), float(y)) for x, y in spawn_xy]
        self.origins = [rounded(to_geodetic(x, y, 0.0, self.home)) if self.separate else self.home
                        for x, y in self.spawn_xy]
        #: time_boot_ms - sim time ms, per vehicle row
        self.clock_offset_ms = [boot_offset_ms(i + 1) if cfg.stagger_boot else 0 for i in range(len(spawn_xy))]

    # -- clocks
    def time_boot_ms(self, i: int, sim_ms: int) -> int:
        return sim_ms + self.clock_offset_ms[i]

    def unix_us(self, sim_ms: int) -> int:
        return (self.cfg.utc_start_unix_ms + sim_ms) * 1000

    def reboot(self, i: int, sim_ms: int) -> None:
        """Vehicle row i restarts now: with staggered clocks its time_boot_ms starts at 0."""
        if self.cfg.stagger_boot:
            self.clock_offset_ms[i] = -sim_ms

    # -- frames
    def local_xy(self, i: int, x: float, y: float) -> tuple[float, float]:
        """World NED -> vehicle row i's LOCAL_POSITION_NED frame."""
        if not self.separate:
            return x, y
        n, e, _d = to_ned(to_geodetic(x, y, 0.0, self.home), self.origins[i])
        return n, e

    def world_xy(self, i: int, n: float, e: float) -> tuple[float, float]:
        """Vehicle row i's local NED (a client's local position target) -> world NED: the
        inverse of :meth:`local_xy`."""
        if not self.separate:
            return n, e
        x, y, _d = to_ned(to_geodetic(n, e, 0.0, self.origins[i]), self.home)
        return x, y

    def global_int(self, x: float, y: float, down_m: float) -> tuple[int, int, int, int]:
        """(lat e7, lon e7, alt AMSL mm, relative alt mm) of world NED (x, y, down)."""
        lat, lon, alt = to_e7(to_geodetic(x, y, down_m, self.home))
        return lat, lon, alt, int(round(-down_m * 1000))

    def origin_int(self, i: int) -> tuple[int, int, int]:
        """GPS_GLOBAL_ORIGIN of vehicle row i: (lat e7, lon e7, alt mm)."""
        return to_e7(self.origins[i])

    def home_fields(self, i: int, home_xy: tuple[float, float]) -> tuple[int, int, int, float, float, float]:
        """HOME_POSITION of vehicle row i homed at world ``home_xy``: (lat e7, lon e7, alt mm,
        x, y, z about its origin)."""
        hx, hy = float(home_xy[0]), float(home_xy[1])
        lat, lon, alt = to_e7(to_geodetic(hx, hy, 0.0, self.home))
        lx, ly = self.local_xy(i, hx, hy)
        return lat, lon, alt, lx, ly, 0.0
