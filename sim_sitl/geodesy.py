"""The SITL's (lat, lon) <-> local NED helpers for global setpoints and commands
(SET_POSITION_TARGET_GLOBAL_INT, DO_REPOSITION): thin degree-pair wrappers over the one
geodesy of the project, :mod:`uavbridge.models.geodesy` (a flat-earth tangent plane on a
sphere of WGS-84 radius a), which the telemetry (:mod:`sim_sitl.frames`) and the agents
use too, so every direction agrees."""

from __future__ import annotations

from uavbridge.models.geodesy import EARTH_RADIUS_M, GeoPoint, to_geodetic, to_ned

__all__ = ["EARTH_RADIUS_M", "geo_to_ned", "ned_to_geo"]


def ned_to_geo(north_m: float, east_m: float, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    """(lat, lon) degrees of the local point (north, east) metres from the origin."""
    p = to_geodetic(north_m, east_m, 0.0, GeoPoint(lat0_deg, lon0_deg, 0.0))
    return p.lat_deg, p.lon_deg


def geo_to_ned(lat_deg: float, lon_deg: float, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    """(north, east) metres of (lat, lon) degrees from the origin: the inverse of
    :func:`ned_to_geo` (longitude differences wrapped to [-180, 180))."""
    n, e, _d = to_ned(GeoPoint(lat_deg, lon_deg, 0.0), GeoPoint(lat0_deg, lon0_deg, 0.0))
    return n, e
