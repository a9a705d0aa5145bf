"""The one geodesy: local NED <-> lat/lon/alt about an origin, MAVLink's e7 grid."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uavbridge.models.geodesy import (EARTH_RADIUS_M, GeodesyError, GeoPoint, from_e7, parse_geopoint, reframe,
                                      rounded, to_e7, to_geodetic, to_ned)

ZURICH = GeoPoint(47.397742, 8.545594, 488.0)


def test_one_metre_north_and_east_about_zurich():
    p = to_geodetic(1.0, 1.0, -2.0, ZURICH)
    assert p.lat_deg - ZURICH.lat_deg == pytest.approx(math.degrees(1.0 / EARTH_RADIUS_M), rel=1e-12)
    # a degree of longitude is shorter by cos(lat)
    assert (p.lon_deg - ZURICH.lon_deg) == pytest.approx(
        math.degrees(1.0 / EARTH_RADIUS_M) / math.cos(math.radians(ZURICH.lat_deg)), rel=1e-12)
    assert p.alt_m == 490.0  # 2 m up


@settings(max_examples=200, deadline=None)
@given(st.floats(-2000, 2000), st.floats(-2000, 2000), st.floats(-100, 100),
       st.floats(-80, 80), st.floats(-179.9, 179.9))
def test_round_trip_is_exact_to_float64(n, e, d, lat0, lon0):
    o = GeoPoint(lat0, lon0, 100.0)
    back = to_ned(to_geodetic(n, e, d, o), o)
    assert back == pytest.approx((n, e, d), abs=1e-6)


def test_longitude_wraps_across_the_antimeridian():
    o = GeoPoint(0.0, 179.99999, 0.0)
    p = to_geodetic(0.0, 10.0, 0.0, o)  # 10 m east: past 180
    assert -180.0 <= p.lon_deg < -179.9999
    assert to_ned(p, o)[1] == pytest.approx(10.0, abs=1e-6)


def test_reframe_passes_the_same_origin_through_bit_exact():
    assert reframe(12.345678, -9.87654321, ZURICH, GeoPoint(*vars(ZURICH).values())) == (12.345678, -9.87654321)


def test_reframe_between_origins_is_the_offset_of_the_origins():
    spawn = rounded(to_geodetic(40.0, -25.0, 0.0, ZURICH))  # an EKF origin on the e7 grid
    off = to_ned(spawn, ZURICH)
    assert off[:2] == pytest.approx((40.0, -25.0), abs=0.01)  # e7 is ~1 cm
    local = to_ned(to_geodetic(50.0, -20.0, 0.0, ZURICH), spawn)  # 10 m N, 5 m E of the spawn
    assert reframe(*local[:2], spawn, ZURICH) == pytest.approx((50.0, -20.0), abs=1e-9)


def test_e7_grid():
    assert to_e7(ZURICH) == (473977420, 85455940, 488000)
    assert from_e7(*to_e7(ZURICH)) == ZURICH
    p = GeoPoint(47.12345678, 8.98765432, 1.2346)
    assert rounded(p) == GeoPoint(47.1234568, 8.9876543, 1.235)  # mm


@pytest.mark.parametrize("bad", [(91.0, 0.0, 0.0), (0.0, 181.0, 0.0), (math.nan, 0.0, 0.0), (0.0, 0.0, math.inf),
                                 (89.5, 0.0, 0.0)])
def test_bad_points_are_refused(bad):
    with pytest.raises(GeodesyError):
        GeoPoint(*bad)


@pytest.mark.parametrize("text", ["1,2", "a,b,c", "", "91,0,0", "1,2,3,4"])
def test_parse_geopoint_names_the_flag(text):
    with pytest.raises(GeodesyError, match="^--origin: ") as exc:
        parse_geopoint(text, "--origin")
    assert "\n" not in str(exc.value)


def test_parse_geopoint():
    assert parse_geopoint("47.397742,8.545594,488.0", "--origin") == ZURICH
