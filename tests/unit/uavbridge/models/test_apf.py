"""APF: eq 19 on ρ̃ = ρ/ρ0, Table II limits, the deflection map of eqs 14-16."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from unit_worlds import PROPERTY, make_world

from uavbridge.config import DEFAULT
from uavbridge.leader import ApfController, LeaderContext, field_force
from uavbridge.models.apf import (attractive, clip_norm, deflection_angle, repulsive, repulsive_magnitude, rotate,
                                  tangent_side, tangential)
from uavbridge.models.sensor import perceive, scan_cm
from uavbridge.models.world import surface_distance

APF = DEFAULT.apf  # ρ0 = 50 m, floor 0.02, 800 / 1000 limits


@pytest.mark.parametrize("rho, eta, expected", [
    (25.0, 100.0, 400.0),  # ρ̃ = 0.5: (2 − 1)/0.25 = 4
    (30.0, 50.0, 50.0 * (1 / 0.6 - 1) / 0.36),  # 92.59 at the hazard range
    (10.0, 300.0, 300.0 * (5 - 1) / 0.04),  # ρ̃ = 0.2: 4/0.04 = 100 -> 30000
    (0.5, 1.0, (50 - 1) / 0.0004),  # ρ̃ = 0.01 floored at 0.02: 49/0.0004 = 122500
    (50.0, 300.0, 0.0),  # ρ = ρ0
    (80.0, 300.0, 0.0),  # beyond ρ0
])
def test_eq19_magnitude_hand_values(rho, eta, expected):
    assert repulsive_magnitude(np.array(rho), eta, APF.rho0_m, APF.rho_floor) == pytest.approx(expected, rel=1e-12)


def test_eq19_direction_sum_and_1000_limit():
    rel = np.array([[0.0, 25.0], [25.0, 0.0], [0.0, 0.0]])  # east and north at 25 m, padding
    mask = np.array([True, True, False])
    f = repulsive(rel, mask, 100.0, 0.0, APF)
    assert f == pytest.approx([-400.0, -400.0])  # away from both: south-west
    f = repulsive(rel[:1], mask[:1], 300.0, 0.0, APF)  # 1200 -> limited to 1000
    assert f == pytest.approx([0.0, -1000.0])
    f = repulsive(np.array([[0.0, 25.0], [0.0, 25.0]]), np.array([True, True]), 200.0, 0.0, APF)  # 800 + 800
    assert f == pytest.approx([0.0, -1000.0])  # the limit is on the sum
    assert repulsive(rel, np.zeros(3, bool), 300.0, 0.0, APF) == pytest.approx([0.0, 0.0])


def test_attraction_and_its_800_limit():
    assert attractive(np.array([0.0, 0.0]), np.array([300.0, 400.0]), 1.0, APF) == pytest.approx([300.0, 400.0])
    assert attractive(np.array([100.0, 100.0]), np.array([700.0, 900.0]), 1.5, APF) == pytest.approx([480.0, 640.0])


@pytest.mark.parametrize("a3, a4, theta", [
    (0.0, 0.0, 0.0),  # a fresh actor: no deflection
    (1.0, 0.0, 0.0),
    (0.0, 1.0, math.pi / 4),  # δ at polar angle 90° -> θ = 45°
    (0.0, -1.0, -math.pi / 4),
    (-1.0, 1.0, math.pi / 2),
    (-1.0, -1.0, -math.pi / 2),
    (-1.0, 0.0, 0.0),  # the box corner where atan2 is undefined: θ := 0
    (0.5, 0.5, math.atan2(0.5, 1.5)),
])
def test_deflection_map(a3, a4, theta):
    assert float(deflection_angle(a3, a4)) == pytest.approx(theta, abs=1e-12)


@PROPERTY
@given(phi=st.floats(-math.pi + 1e-6, math.pi - 1e-6))
def test_deflection_is_half_the_polar_angle_on_the_unit_circle(phi):
    assert float(deflection_angle(math.cos(phi), math.sin(phi))) == pytest.approx(phi / 2, abs=1e-9)


@PROPERTY
@given(a3=st.floats(-1, 1), a4=st.floats(-1, 1))
def test_deflection_stays_within_a_quarter_turn(a3, a4):
    assert abs(float(deflection_angle(a3, a4))) <= math.pi / 2 + 1e-12


def test_rotation_is_clockwise_in_ned():
    assert rotate(np.array([1.0, 0.0]), math.pi / 2) == pytest.approx([0.0, 1.0], abs=1e-12)  # north -> east
    assert rotate(np.array([0.0, -400.0]), math.pi / 2) == pytest.approx([400.0, 0.0], abs=1e-12)  # west -> north
    f = repulsive(np.array([[0.0, 25.0]]), np.array([True]), 100.0, math.pi / 2, APF)
    assert f == pytest.approx([400.0, 0.0], abs=1e-9)


vec = st.tuples(st.floats(-60, 60), st.floats(-60, 60))


@PROPERTY
@given(pts=st.lists(vec, min_size=1, max_size=6), k_rep=st.floats(50, 300), theta=st.floats(-math.pi / 2, math.pi / 2))
def test_deflection_preserves_magnitude(pts, k_rep, theta):
    rel = np.array(pts)
    mask = np.ones(len(pts), bool)
    f0 = repulsive(rel, mask, k_rep, 0.0, APF)
    f1 = repulsive(rel, mask, k_rep, theta, APF)
    assert np.linalg.norm(f1) == pytest.approx(np.linalg.norm(f0), rel=1e-9, abs=1e-9)
    assert np.dot(f0, f1) == pytest.approx(math.cos(theta) * np.dot(f0, f0), rel=1e-9, abs=1e-6)


@PROPERTY
@given(d=st.floats(50.0 + 1e-9, 1e4), ang=st.floats(0, 2 * math.pi), k_rep=st.floats(50, 300))
def test_repulsion_is_zero_beyond_rho0(d, ang, k_rep):
    rel = np.array([[d * math.cos(ang), d * math.sin(ang)]])
    assert np.all(repulsive(rel, np.array([True]), k_rep, 0.0, APF) == 0.0)


@PROPERTY
@given(d=st.floats(0.05, 49.9), ang=st.floats(0, 2 * math.pi), k_rep=st.floats(50, 300))
def test_repulsion_from_a_point_points_straight_away(d, ang, k_rep):
    rel = np.array([[d * math.cos(ang), d * math.sin(ang)]])
    f = repulsive(rel, np.array([True]), k_rep, 0.0, APF)
    assert np.linalg.norm(f) > 0
    cos = -np.dot(f, rel[0]) / (np.linalg.norm(f) * d)
    assert cos == pytest.approx(1.0, abs=1e-9)


@PROPERTY
@given(shape=st.sampled_from(["circle", "square"]), ang=st.floats(0, 2 * math.pi), gap=st.floats(1.0, 48.0),
       size=st.floats(2.0, 30.0), k_rep=st.floats(50, 300))
def test_repulsion_from_a_sensed_obstacle_points_away_from_its_surface(shape, ang, gap, size, k_rep):
    """Vehicle -> scan -> perception -> eq 19: the force has a positive component along the
    outward surface normal at the vehicle (and none once the surface is beyond ρ0)."""
    c = np.array([300.0, 300.0])
    world = make_world([(shape, tuple(c), size)])
    # a point at surface distance `gap` in direction `ang` from the obstacle
    u = np.array([math.cos(ang), math.sin(ang)])
    lo, hi = 0.0, 200.0
    for _ in range(60):  # bisection on the distance from the centre
        mid = (lo + hi) / 2
        d, _ = surface_distance((c + mid * u)[None, None], world)
        lo, hi = (mid, hi) if d[0, 0, 0] < gap else (lo, mid)
    p = c + lo * u
    d, n = surface_distance(p[None, None], world)
    rel, mask = perceive(scan_cm(p[None, None], world, DEFAULT.sensor), DEFAULT.sensor)
    f = repulsive(rel[0, 0], mask[0, 0], k_rep, 0.0, APF)
    assert np.dot(f, n[0, 0, 0]) > 0.5 * np.linalg.norm(f) > 0


def test_field_force_and_plain_apf_controller(cfg):
    ctx = LeaderContext(state=np.array([[0.0, 0.0, 0.0, 0.0]]), goal_m=np.array([[300.0, 400.0]]),
                        rel_m=np.array([[[0.0, 25.0]]]), mask=np.array([[True]]),
                        arena_max_m=np.array([[600.0, 600.0]]), arena_min_m=np.array([[-600.0, -600.0]]),
                        max_steps=np.array([800]))
    out = field_force(ctx, np.array([1.0]), np.array([100.0]), np.array([0.0]), cfg.apf)
    assert out.force[0] == pytest.approx([300.0, 0.0])  # (300, 400) + (0, −400)
    ctl = ApfController(cfg, 1.0, 100.0)
    ctl.reset(1)
    assert ctl.act(ctx).force[0] == pytest.approx([300.0, 0.0])


def test_clip_norm_tangent_side_and_tangential():
    assert clip_norm(np.array([[3.0, 4.0], [30.0, 40.0]]), 10.0) == pytest.approx(np.array([[3.0, 4.0], [6.0, 8.0]]))
    f_rep = np.array([0.0, -100.0])  # pushing west
    assert tangent_side(f_rep, np.array([50.0, 10.0])) == 1.0  # attraction leans north: +90° turns west -> north
    assert tangential(f_rep, 1.0) == pytest.approx([1.0, 0.0])
    assert tangent_side(f_rep, np.array([-50.0, 0.0])) == -1.0
    assert tangential(f_rep, -1.0) == pytest.approx([-1.0, 0.0])
    assert tangential(np.zeros(2), 1.0) == pytest.approx([0.0, 0.0])


def test_geofence_pushes_inward_near_walls_only():
    from uavbridge.config import ApfConfig
    from uavbridge.leader import fence_force

    apf = ApfConfig(fence_range_m=20.0, fence_gain=100.0)
    arena = np.array([[600.0, 600.0]])
    # 5 m from the south wall (x = 0): ρ̃ = 0.25 -> 100·(4 − 1)/0.0625 = 4800 -> limited to 1000, north
    zero = np.zeros((1, 2))
    f = fence_force(np.array([[5.0, 300.0]]), zero, arena, apf)
    assert f[0] == pytest.approx([1000.0, 0.0])
    # 10 m from the east wall: ρ̃ = 0.5 -> 100·1/0.25 = 400 pushing west
    f = fence_force(np.array([[300.0, 590.0]]), zero, arena, apf)
    assert f[0] == pytest.approx([0.0, -400.0])
    assert fence_force(np.array([[300.0, 300.0], [21.0, 579.0]]), np.zeros((2, 2)), np.repeat(arena, 2, 0),
                       apf).ravel() == pytest.approx(np.zeros(4))
    # an arena with its origin at (-1000, 2000): the same distances to its walls, the same push
    o = np.array([[-1000.0, 2000.0]])
    f = fence_force(np.array([[-995.0, 2300.0]]), o, o + arena, apf)
    assert f[0] == pytest.approx([1000.0, 0.0])
    f = fence_force(np.array([[-700.0, 2590.0]]), o, o + arena, apf)
    assert f[0] == pytest.approx([0.0, -400.0])


def test_escape_vortex_latches_its_side_holds_and_flips():
    from uavbridge.models.apf import escape_vortex

    rep = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])  # repelled northward (the last: not repelled)
    att = np.array([[0.0, 1.0], [0.0, -1.0], [0.0, 1.0]])  # leaning east / west
    hold, side = np.zeros(3, int), np.ones(3)
    fire = np.array([True, True, True])
    v, hold, side = escape_vortex(fire, rep, att, hold, side, 3, 2.0, 1.0)
    assert side.tolist() == [1.0, -1.0, 1.0]  # the side the attraction leans to (+1: none)
    # |v| = gain·|F_rep| + floor = 3, perpendicular to the repulsion, on the latched sides
    assert np.allclose(v, [[0.0, 3.0], [0.0, -3.0], [0.0, 0.0]]) and hold.tolist() == [3, 3, 3]
    # the side stays latched while the hold counts down, whatever the attraction does now
    v2, hold, side2 = escape_vortex(np.zeros(3, bool), rep, -att, hold, side, 3, 2.0, 1.0)
    assert side2.tolist() == side.tolist() and np.allclose(v2, v) and hold.tolist() == [2, 2, 2]
    for _ in range(2):
        v3, hold, _s = escape_vortex(np.zeros(3, bool), rep, att, hold, side, 3, 2.0, 1.0)
    assert hold.tolist() == [0, 0, 0] and np.all(v3 == 0.0)
    # fired again with flip: the other side than the last, not the attraction's
    v4, _h, side4 = escape_vortex(fire, rep, att, hold, side, 3, 2.0, 1.0, flip=np.array([True, False, False]))
    assert side4[0] == -side[0] and side4[1] == side[1]


def test_wall_normal_points_away_from_the_nearest_points():
    from uavbridge.models.apf import wall_normal

    # a point 10 m north dominates one 40 m east (1/ρ² weights); none: a zero normal, dist inf
    rel = np.array([[[10.0, 0.0], [0.0, 40.0]], [[0.0, 0.0], [0.0, 0.0]]])
    mask = np.array([[True, True], [False, False]])
    n, d = wall_normal(rel, mask)
    w = np.array([-1.0 / 100.0, -1.0 / 1600.0])
    assert n[0] == pytest.approx(w / np.linalg.norm(w)) and d[0] == pytest.approx(10.0)
    assert np.all(n[1] == 0.0) and np.isinf(d[1])


def test_wall_follow_runs_along_the_wall_and_holds_its_standoff():
    from uavbridge.models.apf import wall_follow

    away = np.array([[1.0, 0.0]] * 4)  # the wall lies south
    side = np.array([1.0, -1.0, 1.0, 1.0])
    dist = np.array([20.0, 20.0, 40.0, 10.0])
    u = wall_follow(away, dist, side, 20.0, 1.0)
    # at the standoff: along the wall, east for +1 (the wall on the right in NED), west for −1
    assert u[0] == pytest.approx([0.0, 1.0]) and u[1] == pytest.approx([0.0, -1.0])
    # twice as far: bent toward the wall by 45°; half as near: away from it by 26.6°
    assert u[2] == pytest.approx(np.array([-1.0, 1.0]) / math.sqrt(2.0))
    assert u[3] == pytest.approx(np.array([0.5, 1.0]) / math.sqrt(1.25))
    assert np.all(wall_follow(np.zeros((1, 2)), np.array([np.inf]), np.ones(1), 20.0, 1.0) == 0.0)
