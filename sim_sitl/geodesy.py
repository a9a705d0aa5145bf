"""The SITL's one local-NED <-> geodetic conversion: a flat-earth (equirectangular)
tangent plane at the configured origin (``--home``), spherical radius WGS-84 a. Accurate to
centimetres over an arena of a few kilometres, which is all the SITL simulates. Used by the
telemetry (GLOBAL_POSITION_INT, HOME_POSITION) and, inverted, by the global setpoints and
commands (SET_POSITION_TARGET_GLOBAL_INT, DO_REPOSITION), so both directions agree."""

from __future__ import annotations

import math

EARTH_RADIUS_M = 6378137.0


def ned_to_geo(north_m: float, east_m: float, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    """(lat, lon) degrees of the local point (north, east) metres from the origin."""
    lat = lat0_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))))
    return lat, lon


def geo_to_ned(lat_deg: float, lon_deg: float, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    """(north, east) metres of (lat, lon) degrees from the origin: the inverse of
    :func:`ned_to_geo` (longitude differences wrapped to [-180, 180))."""
    dlon = (lon_deg - lon0_deg + 180.0) % 360.0 - 180.0
    north = math.radians(lat_deg - lat0_deg) * EARTH_RADIUS_M
    east = math.radians(dlon) * EARTH_RADIUS_M * math.cos(math.radians(lat0_deg))
    return north, east
