"""Range sensor (OBSTACLE_DISTANCE model) and perception of obstacle points."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from uavbridge.config import DEFAULT, UINT16_MAX
from uavbridge.models.sensor import (distances_to_cm, max_runs, nearest_obstacle, perceive, scan_cm, scan_m,
                                     sector_bearings_rad)
from uavbridge.models.world import stack_worlds, surface_distance

from unit_worlds import PROPERTY, make_world

SENSOR = DEFAULT.sensor
NO = UINT16_MAX
VEH = np.array([[[300.0, 300.0]]])


def scan_of(world, point=(300.0, 300.0)):
    return scan_cm(np.array([[point]], float), world, SENSOR)[0, 0]


def test_sector_bearings_are_5_degrees_clockwise_from_north():
    b = sector_bearings_rad(SENSOR)
    assert b.shape == (72,) and b[0] == 0.0
    assert b[18] == pytest.approx(math.pi / 2) and b[36] == pytest.approx(math.pi) and b[71] == pytest.approx(math.radians(355))


def test_sector_0_is_north_and_sector_18_is_east():
    north = scan_of(make_world([("circle", (340.0, 300.0), 10.0)]))  # surface 30 m north
    east = scan_of(make_world([("circle", (300.0, 340.0), 10.0)]))  # surface 30 m east
    assert north[0] == 3000 and east[18] == 3000
    assert north.argmin() == 0 and east.argmin() == 18
    assert north[36] == NO and east[54] == NO  # nothing behind


def test_sector_reports_the_exact_minimum_inside_its_wedge():
    # circle r = 10 at 40 m east: half-angle asin(10/40) = 14.48°, seen by sectors 15..21
    s = scan_of(make_world([("circle", (300.0, 340.0), 10.0)]))
    seen = np.flatnonzero(s != NO).tolist()
    assert seen == [15, 16, 17, 18, 19, 20, 21]
    # sector 17 (82.5°..87.5°): nearest along its upper edge ray at 87.5°:
    # t = 40 sin(87.5°) − sqrt(1600 sin²(87.5°) − 1500)
    b = 40 * math.sin(math.radians(87.5))
    t = b - math.sqrt(b * b - 1500.0)
    assert s[17] == math.floor(t * 100) and s[19] == s[17]  # symmetric about east


def test_distances_floor_to_cm_and_no_return_is_uint16_max():
    s = scan_of(make_world([("circle", (300.0, 340.0079), 10.0)]))  # 30.0079 m
    assert s.dtype == np.uint16 and s[18] == 3000
    assert distances_to_cm(np.array([0.0, 0.009, 12.3456, 60.0, np.inf])).tolist() == [0, 0, 1234, 6000, NO]


def test_range_limit_60_m():
    near = scan_of(make_world([("circle", (300.0, 374.99), 15.0)]))  # 59.99 m
    far = scan_of(make_world([("circle", (300.0, 375.01), 15.0)]))  # 60.01 m
    assert near[18] == 5999 and (far == NO).all()


def test_inside_an_obstacle_every_sector_reads_zero():
    assert (scan_of(make_world([("square", (300.0, 300.0), 10.0)])) == 0).all()


def test_square_face_and_masked_padding():
    # square half side 5 centred 20 m north: its south face is 15 m away, straight ahead
    w = stack_worlds([make_world([("square", (320.0, 300.0), 5.0)]), make_world([])])
    s = scan_cm(np.array([[[300.0, 300.0]], [[300.0, 300.0]]]), w, SENSOR)
    assert s[0, 0, 0] == 1500 and (s[1] == NO).all()


def test_empty_world_scan():
    assert (scan_of(make_world([])) == NO).all()


# ----------------------------------------------------------------------------- perception

def scan_with(values: dict[int, int]) -> np.ndarray:
    s = np.full(72, NO, np.uint16)
    for k, v in values.items():
        s[k] = v
    return s


def points(scan):
    rel, mask = perceive(scan, SENSOR)
    assert rel.shape == (max_runs(SENSOR), 2) and mask.shape == (max_runs(SENSOR),)
    return rel[mask]


def at(sector: int, d_m: float) -> list[float]:
    a = math.radians(5 * sector)
    return [d_m * math.cos(a), d_m * math.sin(a)]


def test_each_run_gives_its_nearest_point_in_bearing_order():
    p = points(scan_with({10: 900, 11: 700, 12: 800, 30: 2500}))
    assert p == pytest.approx(np.array([at(11, 7.0), at(30, 25.0)]), abs=1e-12)


def test_a_run_wrapping_across_north_is_one_run():
    p = points(scan_with({70: 500, 71: 400, 0: 450, 1: 600}))
    assert p == pytest.approx(np.array([at(71, 4.0)]), abs=1e-12)
    p = points(scan_with({70: 500, 71: 450, 0: 300, 1: 600, 5: 1000}))
    # runs in bearing order of their first sector: the wrapped run starts at 70, so it is last
    assert p == pytest.approx(np.array([at(5, 10.0), at(0, 3.0)]), abs=1e-12)


def test_all_valid_scan_is_one_run():
    s = np.full(72, 1000, np.uint16)
    s[40] = 300
    assert points(s) == pytest.approx(np.array([at(40, 3.0)]), abs=1e-12)


def test_empty_scan_has_no_points_and_beyond_max_is_no_return():
    rel, mask = perceive(scan_with({}), SENSOR)
    assert not mask.any() and (rel == 0).all()
    assert not perceive(scan_with({3: 6001, 4: 7000}), SENSOR)[1].any()
    assert perceive(scan_with({3: 6000}), SENSOR)[1].sum() == 1


def test_alternating_sectors_give_36_runs():
    s = scan_with({k: 100 + k for k in range(0, 72, 2)})
    assert len(points(s)) == 36


def test_perceive_batched_equals_one_by_one():
    rng = np.random.default_rng(5)
    scans = np.where(rng.random((4, 3, 72)) < 0.3, rng.integers(0, 6000, (4, 3, 72)), NO).astype(np.uint16)
    rel, mask = perceive(scans, SENSOR)
    for i in range(4):
        for j in range(3):
            r1, m1 = perceive(scans[i, j], SENSOR)
            assert np.array_equal(m1, mask[i, j]) and np.array_equal(r1, rel[i, j])


def test_perceive_rejects_a_wrong_sector_count():
    with pytest.raises(ValueError, match="72"):
        perceive(np.zeros(36, np.uint16), SENSOR)


def test_nearest_obstacle():
    rel, d = nearest_obstacle(*perceive(scan_with({10: 900, 30: 250}), SENSOR))
    assert d == pytest.approx(2.5) and rel == pytest.approx(at(30, 2.5))
    rel, d = nearest_obstacle(*perceive(scan_with({}), SENSOR))
    assert np.isinf(d) and (rel == 0).all()


# ----------------------------------------------------------------------------- properties

obstacle = st.tuples(st.sampled_from(["circle", "square"]),
                     st.tuples(st.floats(-90, 90), st.floats(-90, 90)),
                     st.floats(0.5, 30))


def _nearest_point(shape, c, h, p):
    if shape == "circle":
        return c + h * (p - c) / np.linalg.norm(p - c)
    return np.clip(p, c - h, c + h)


@PROPERTY
@given(obs=st.lists(obstacle, min_size=1, max_size=3), px=st.floats(150, 450), py=st.floats(150, 450))
def test_sensor_never_reports_beyond_range_nor_misses_an_obstacle(obs, px, py):
    p = np.array([px, py])
    shapes = [(s, (px + dx, py + dy), h) for s, (dx, dy), h in obs]
    world = make_world(shapes)
    d_true, _ = surface_distance(p[None, None, :], world)
    assume(np.all(d_true[0, 0] > 1e-3))  # the vehicle is outside every obstacle
    scan = scan_cm(p[None, None, :], world, SENSOR)[0, 0]
    valid = scan != NO
    assert np.all(scan[valid] <= SENSOR.max_distance_cm)
    assert np.all(scan[valid] >= np.floor(d_true.min() * 100) - 1)  # never nearer than the nearest surface
    for (shape, c, h), d in zip(shapes, d_true[0, 0]):
        if d > SENSOR.range_m:
            continue
        q = _nearest_point(shape, np.asarray(c), h, p)
        bearing = math.degrees(math.atan2(q[1] - p[1], q[0] - p[0])) % 360.0
        edge = (bearing + 2.5) % 5.0
        assume(1e-6 < edge < 5.0 - 1e-6)  # not on a sector boundary
        k = int((bearing + 2.5) // 5.0) % 72
        assert scan[k] != NO and scan[k] / 100.0 <= d + 0.01


@settings(PROPERTY, max_examples=40)
@given(obs=st.lists(obstacle, min_size=1, max_size=3), px=st.floats(150, 450), py=st.floats(150, 450))
def test_sector_minimum_matches_a_dense_ray_fan(obs, px, py):
    """Brute force: 41 rays across each sector, each sphere-traced on the exact signed
    distance. Every traced hit is a point of an obstacle inside the wedge, so the sector's
    exact minimum is never above the fan's minimum, and a sector with a hit reports."""
    p = np.array([px, py])
    world = make_world([(s, (px + dx, py + dy), h) for s, (dx, dy), h in obs])
    d_true, _ = surface_distance(p[None, None, :], world)
    assume(np.all(d_true[0, 0] > 1e-3))
    exact = scan_m(p[None, None, :], world, SENSOR)[0, 0]
    ang = np.radians(np.linspace(-2.5, 2.5, 41)[None, :] + 5.0 * np.arange(72)[:, None]).ravel()
    u = np.stack([np.cos(ang), np.sin(ang)], -1)
    t = np.zeros(ang.shape)
    hit = np.zeros(ang.shape, bool)
    marching = np.ones(ang.shape, bool)
    for _ in range(400):
        idx = np.flatnonzero(marching)
        if not idx.size:
            break
        d, _ = surface_distance((p + t[idx, None] * u[idx])[None], world)
        step_m = d[0].min(-1)
        hit[idx] = step_m <= 1e-10
        t[idx] += np.where(hit[idx], 0.0, step_m)
        marching[idx] = ~hit[idx] & (t[idx] <= SENSOR.range_m)
    fan = np.where(hit & (t <= SENSOR.range_m), t, np.inf).reshape(72, 41).min(-1)
    assert np.all(np.isfinite(exact[np.isfinite(fan)]))
    assert np.all(exact[np.isfinite(fan)] <= fan[np.isfinite(fan)] + 1e-4)  # a grazing trace stops short
    assert np.all(exact[np.isfinite(exact)] <= SENSOR.range_m)


def test_ray_parallel_to_a_square_side_hits_inside_its_slab_and_misses_outside():
    """A ray along north (sin 0 == 0: parallel to the east slab) from 5 m south of a 2 m
    square hits its face at 4 m when it is level with the square and misses beside it; a
    ray 45 deg east of north (parallel to neither slab) from 2 m south of the square's
    south-west corner hits that corner at 2 sqrt(2) m."""
    from uavbridge.models.sensor import _ray_hits_pairs
    q = np.array([[-5.0, 0.0], [-5.0, 2.0], [-3.0, -3.0]])  # vehicle - square centre
    t = _ray_hits_pairs(q, np.ones(3), np.ones(3, bool), np.array([0.0, np.pi / 4]))
    assert t[0, 0] == 4.0 and np.isinf(t[1, 0])
    assert np.isclose(t[2, 1], 2 * math.sqrt(2), rtol=0, atol=1e-9) and np.isinf(t[2, 0])
