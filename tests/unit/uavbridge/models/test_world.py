"""World geometry: signed surface distance and normals, movers, collision, out of bounds."""

from __future__ import annotations

import numpy as np
import pytest

from uavbridge.models.world import (clearance, collided, empty_world, out_of_bounds, stack_worlds,
                                    step_obstacles, surface_distance, vehicle_pair_distance)


def sd(world, *points):
    d, n = surface_distance(np.array([points], float), world)
    return d[0, :, 0], n[0, :, 0]


@pytest.mark.parametrize("point, dist, normal", [
    ((100.0, 130.0), 15.0, (0.0, 1.0)),  # outside, east of the centre
    ((70.0, 100.0), 15.0, (-1.0, 0.0)),  # outside, south
    ((103.0, 104.0), -10.0, (0.6, 0.8)),  # inside: negative, normal toward the point
    ((100.0, 100.0), -15.0, (1.0, 0.0)),  # at the centre: convention north
])
def test_circle_signed_distance_and_normal(world_of, point, dist, normal):
    d, n = sd(world_of([("circle", (100.0, 100.0), 15.0)]), point)
    assert d[0] == pytest.approx(dist, abs=1e-12)
    assert n[0] == pytest.approx(normal, abs=1e-12)


@pytest.mark.parametrize("point, dist, normal", [
    ((200.0, 215.0), 5.0, (0.0, 1.0)),  # outside a face (east)
    ((187.0, 200.0), 3.0, (-1.0, 0.0)),  # outside a face (south)
    ((213.0, 214.0), 5.0, (0.6, 0.8)),  # outside a corner: Euclidean to the corner
    ((187.0, 186.0), 5.0, (-0.6, -0.8)),  # the opposite corner
    ((203.0, 201.0), -7.0, (1.0, 0.0)),  # inside: nearest face is north (x = 210)
    ((201.0, 196.0), -6.0, (0.0, -1.0)),  # inside: nearest face is west (y = 190)
])
def test_square_signed_distance_and_normal(world_of, point, dist, normal):
    d, n = sd(world_of([("square", (200.0, 200.0), 10.0)]), point)  # side 20
    assert d[0] == pytest.approx(dist, abs=1e-12)
    assert n[0] == pytest.approx(normal, abs=1e-12)


def test_padding_is_infinitely_far():
    w = stack_worlds([empty_world(1), make_one()])
    assert w.centers_m.shape == (2, 1, 2) and w.mask.tolist() == [[False], [True]]
    d, _ = surface_distance(np.array([[[300.0, 300.0]], [[300.0, 300.0]]]), w)
    assert np.isinf(d[0, 0, 0]) and d[1, 0, 0] == pytest.approx(50.0 - 15.0)


def make_one():
    from uavbridge.scenario import parse_scenario

    return parse_scenario({"name": "one", "arena": {"width": 600, "height": 600}, "start": [100, 100],
                           "goal": [500, 500], "obstacles": [{"shape": "circle", "center": [350, 300], "radius": 15}]}).world()


def test_movers_move_and_bounce_off_walls(world_of):
    w = world_of([("circle", (580.0, 300.0), 15.0), ("square", (20.0, 300.0), 15.0), ("circle", (300.0, 300.0), 15.0)],
                 velocities=[(100.0, 0.0), (-100.0, 0.0), (5.0, -5.0)])
    w1 = step_obstacles(w, 0.1)
    # 580 + 10 = 590 > 600 - 15 = 585 -> mirrored to 580, velocity reversed
    assert w1.centers_m[0, 0] == pytest.approx([580.0, 300.0]) and w1.vel_m_s[0, 0] == pytest.approx([-100.0, 0.0])
    # 20 - 10 = 10 < 15 -> 20, reversed
    assert w1.centers_m[0, 1] == pytest.approx([20.0, 300.0]) and w1.vel_m_s[0, 1] == pytest.approx([100.0, 0.0])
    # free mover: plain Euler step
    assert w1.centers_m[0, 2] == pytest.approx([300.5, 299.5]) and w1.vel_m_s[0, 2] == pytest.approx([5.0, -5.0])
    assert np.array_equal(w.centers_m[0, 0], [580.0, 300.0])  # the input is not modified


def test_a_mover_stays_inside_the_arena_for_long(world_of):
    w = world_of([("square", (300.0, 300.0), 7.5)], velocities=[(37.0, -23.0)])
    for _ in range(2000):
        w = step_obstacles(w, 0.1)
        c = w.centers_m[0, 0]
        assert 7.5 <= c[0] <= 592.5 and 7.5 <= c[1] <= 592.5


def test_collision_is_surface_distance_at_most_vehicle_radius(world_of, cfg):
    r = cfg.kin.vehicle_radius_m
    w = world_of([("circle", (100.0, 100.0), 15.0), ("square", (300.0, 300.0), 10.0)])
    pts = np.array([[[100.0, 116.0], [100.0, 116.01], [311.0, 300.0], [311.5, 300.0], [100.0, 100.0]]])
    assert collided(pts, w, r).tolist() == [[True, False, True, False, True]]
    c = clearance(pts, w, r)[0]
    assert c[:4] == pytest.approx([0.0, 0.01, 0.0, 0.5], abs=1e-9)
    assert not collided(pts, empty_world(1), r).any() and np.isinf(clearance(pts, empty_world(1), r)).all()


def test_out_of_bounds_on_every_fence():
    w = empty_world(1, (600.0, 400.0))  # north extent 600, east extent 400
    pts = np.array([[[0.0, 200.0], [600.0, 200.0], [300.0, 0.0], [300.0, 400.0], [300.0, 399.0], [1.0, 1.0]]])
    assert out_of_bounds(pts, w).tolist() == [[True, True, True, True, False, False]]


def test_vehicle_pair_distance():
    d = vehicle_pair_distance(np.array([[[0.0, 0.0], [3.0, 4.0], [0.0, 1.0]]]))[0]
    assert np.isinf(np.diag(d)).all()
    assert d[0, 1] == pytest.approx(5.0) and d[1, 0] == pytest.approx(5.0) and d[0, 2] == pytest.approx(1.0)
