"""Local NED <-> geodetic (lat, lon, alt) about an origin: the one implementation.

The SITL uses it to place every vehicle (GLOBAL_POSITION_INT, HOME_POSITION,
GPS_GLOBAL_ORIGIN and each vehicle's own LOCAL_POSITION_NED frame), the agents to bring
their vehicle's LOCAL_POSITION_NED into the mission frame. Pure functions, no I/O.

Projection (a CHOICE, docs/models.md "Frames and clocks"): the local tangent plane of a
sphere of radius :data:`EARTH_RADIUS_M` (WGS-84's equatorial radius) about the origin,
equirectangular: north = Δlat·R, east = Δlon·R·cos(lat0), down = alt0 - alt. At swarm
scale (a few hundred metres) it differs from PX4's azimuthal-equidistant map projection
by less than a millimetre. Longitude differences are wrapped into [-180°, 180°).

MAVLink carries latitude/longitude as int32 degrees·1e7 (about 1.1 cm) and altitude as
int32 mm: :func:`to_e7` / :func:`from_e7` convert; an origin the vehicle announces is its
rounded value, and both ends use that same rounded value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: sphere radius of the projection, m (WGS-84 semi-major axis)
EARTH_RADIUS_M = 6378137.0
#: the mission origin when none is given: PX4 SITL's default home (Zurich), lat, lon deg, alt m AMSL
DEFAULT_ORIGIN = (47.397742, 8.545594, 488.0)


class GeodesyError(ValueError):
    """A geodetic value out of range (|lat| > 90°, |lon| > 180°, non-finite)."""


@dataclass(frozen=True)
class GeoPoint:
    """Latitude, longitude (degrees, WGS-84) and altitude (m AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.lat_deg, self.lon_deg, self.alt_m)):
            raise GeodesyError(f"non-finite geodetic point {self}")
        if abs(self.lat_deg) > 90.0 or abs(self.lon_deg) > 180.0:
            raise GeodesyError(f"latitude/longitude out of range: {self.lat_deg}, {self.lon_deg}")
        if abs(self.lat_deg) > 89.0:
            raise GeodesyError(f"latitude {self.lat_deg} too close to a pole for the local projection")


def parse_geopoint(text: str, flag: str) -> GeoPoint:
    """``LAT,LON,ALT`` of a command-line flag; a one-line GeodesyError naming ``flag`` otherwise."""
    try:
        lat, lon, alt = (float(x) for x in str(text).split(","))
        return GeoPoint(lat, lon, alt)
    except (ValueError, GeodesyError) as exc:
        why = str(exc) if isinstance(exc, GeodesyError) else "expected LAT,LON,ALT"
        raise GeodesyError(f"{flag}: {why} (got {text!r})") from None


def _wrap_deg(d: float) -> float:
    return (d + 180.0) % 360.0 - 180.0


def to_geodetic(north_m: float, east_m: float, down_m: float, origin: GeoPoint) -> GeoPoint:
    """The geodetic point at local NED (north, east, down) about ``origin``."""
    lat = origin.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = origin.lon_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg))))
    return GeoPoint(lat, _wrap_deg(lon) if abs(lon) > 180.0 else lon, origin.alt_m - down_m)


def to_ned(p: GeoPoint, origin: GeoPoint) -> tuple[float, float, float]:
    """Local NED (north, east, down) of ``p`` about ``origin`` (the inverse of :func:`to_geodetic`)."""
    north = math.radians(p.lat_deg - origin.lat_deg) * EARTH_RADIUS_M
    east = math.radians(_wrap_deg(p.lon_deg - origin.lon_deg)) * EARTH_RADIUS_M * math.cos(math.radians(origin.lat_deg))
    return north, east, origin.alt_m - p.alt_m


def reframe(north_m: float, east_m: float, own: GeoPoint, target: GeoPoint) -> tuple[float, float]:
    """A horizontal local position about ``own`` expressed about ``target`` (via geodetic).
    Exactly the input when the two origins are the same point."""
    if own == target:
        return north_m, east_m
    n, e, _d = to_ned(to_geodetic(north_m, east_m, 0.0, own), target)
    return n, e


def to_e7(p: GeoPoint) -> tuple[int, int, int]:
    """(lat·1e7, lon·1e7, alt mm) as MAVLink's int32 fields carry them."""
    return int(round(p.lat_deg * 1e7)), int(round(p.lon_deg * 1e7)), int(round(p.alt_m * 1000.0))


def from_e7(lat_e7: int, lon_e7: int, alt_mm: int) -> GeoPoint:
    """The point of MAVLink's int32 fields (raises GeodesyError when out of range)."""
    return GeoPoint(lat_e7 / 1e7, lon_e7 / 1e7, alt_mm / 1000.0)


def rounded(p: GeoPoint) -> GeoPoint:
    """``p`` as MAVLink carries it (the e7 / mm grid)."""
    return from_e7(*to_e7(p))
