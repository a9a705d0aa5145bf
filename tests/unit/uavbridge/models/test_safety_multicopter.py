"""The safety filter of a multicopter (uavbridge/models/safety.py, holonomic barrier): its
command is the NED acceleration, its stopping path is along its velocity after the jerk
ramp; flown through the onboard pipeline (view, crossing) and the vehicle side."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from unit_worlds import PROPERTY, make_world
from uavbridge import step as S
from uavbridge.config import MULTICOPTER, Config, KinematicsConfig, SafetyConfig, SensorConfig
from uavbridge.models import kinematics as kin_mod
from uavbridge.models.airframe import AE, AN, VE, VN, AccelEstimate, Multicopter, clip_norm
from uavbridge.models.safety import (fence_points, safety_filter, speed_for_distance, stopping_distance,
                                     stopping_distance_known)
from uavbridge.models.sensor import perceive, scan_cm, sector_points

MC = replace(KinematicsConfig(), airframe=MULTICOPTER)
A_MAX = MC.multicopter.acc_max_m_s2
SF = SafetyConfig()
SENSOR = SensorConfig()
FAR = np.full(2, 1e6)


def _vehicle(pos, vel, acc=(0.0, 0.0)):
    st_ = Multicopter.spawn(np.array([pos[0], pos[1], 0.0, 0.0]))
    st_[VN:VE + 1] = vel
    st_[3] = np.linalg.norm(vel)
    st_[AN:AE + 1] = acc
    return st_


def _step(state, cmd):
    """One step of (B, 8) multicopters flying the onboard commands (B, 2)."""
    view = S.telemetry_view(state, False, MC)
    vel, rate = S.crossing(view, cmd, MC, False, Multicopter.velocity_ned(state), state[:, 2])
    return Multicopter.step(state, Multicopter.inner_loop(state, vel, rate, MC), MC, -FAR, FAR)


@pytest.mark.parametrize("a0", [A_MAX, 0.0, -A_MAX])
def test_stopping_distance_bounds_the_jerk_limited_stop(a0):
    """From any speed and any acceleration along the velocity (at worst full acceleration
    toward the hazard), braking along the velocity stops within s(v)."""
    v = np.linspace(0.0, MC.multicopter.v_max_m_s, 31)
    assert np.allclose(speed_for_distance(stopping_distance(v, MC), MC), v)
    assert np.all(speed_for_distance(stopping_distance(v, MC) - 1e-6, MC) < v + 1e-12)
    state = np.array([_vehicle((0.0, 0.0), (v0, 0.0), (a0 if v0 > 0 else 0.0, 0.0)) for v0 in v])
    for _ in range(200):
        vel = Multicopter.velocity_ned(state)
        state = _step(state, -vel / np.maximum(np.linalg.norm(vel, axis=-1, keepdims=True), 1e-12)
                      * np.minimum(A_MAX, np.linalg.norm(vel, axis=-1, keepdims=True) / MC.dt_s))
    assert np.all(state[:, 3] < 1e-3)
    assert np.all(state[:, 0] <= stopping_distance(v, MC) + 1e-9)


@pytest.mark.parametrize("v0,a0", [(25.0, A_MAX), (25.0, 0.0), (30.0, A_MAX), (8.0, A_MAX)])
def test_a_multicopter_pushed_into_a_wall_stops_at_the_margin(v0, a0):
    world = make_world([("square", (115.0, y), 15.0) for y in range(-60, 61, 30)])
    face = 100.0
    state = _vehicle((0.0, 0.0), (v0, 0.0), (a0, 0.0))[None]
    clear = np.inf
    for _ in range(300):
        rel, mask = perceive(scan_cm(state[:, None, :2], world, SENSOR), SENSOR)
        view = S.telemetry_view(state, False, MC)
        cmd = safety_filter(view, np.array([[A_MAX, 0.0]]), MC, SF, rel[:, 0], mask[:, 0])
        assert np.linalg.norm(cmd) <= A_MAX + 1e-9
        state = _step(state, cmd)
        clear = min(clear, face - state[0, 0] - MC.vehicle_radius_m)
    assert state[0, 3] < 1e-3
    assert clear >= SF.margin_obstacle_m - 0.05  # cm flooring of OBSTACLE_DISTANCE
    # not needlessly early: within 1 m of the margin plus the ramp's s0 (a vehicle at rest
    # moves toward a hazard only with that much budget)
    s0 = float(stopping_distance(1e-12, MC))
    assert face - state[0, 0] - MC.vehicle_radius_m <= SF.margin_obstacle_m + s0 + 1.0


def test_a_multicopter_pushed_sideways_into_a_wall_slides_along_it():
    """Flying north at 20 m/s, 12 m west of a long wall running north, commanded hard
    north-east into it: it keeps its clearance and goes on north at speed."""
    world = make_world([("square", (x, 19.5), 15.0) for x in range(-30, 400, 15)])
    state = _vehicle((0.0, 0.0), (20.0, 0.0))[None]
    push = np.array([[0.2, 1.0]]) / np.hypot(0.2, 1.0) * A_MAX
    for _ in range(60):
        rel, mask = perceive(scan_cm(state[:, None, :2], world, SENSOR), SENSOR)
        view = S.telemetry_view(state, False, MC)
        state = _step(state, safety_filter(view, push, MC, SF, rel[:, 0], mask[:, 0]))
        assert 12.0 - state[0, 1] - MC.vehicle_radius_m >= SF.margin_obstacle_m - 0.05
    assert state[0, VN] > 15.0


@PROPERTY
@given(st.integers(0, 2**31 - 1))
def test_limits_always_respected(seed):
    rng = np.random.default_rng(seed)
    b, k, L = 16, 6, 4
    vel = rng.uniform(-20, 20, (b, 2))
    state = np.array([_vehicle(p, v) for p, v in zip(rng.uniform(-50, 50, (b, 2)), vel)])
    view = S.telemetry_view(state, False, MC)
    cmd = rng.uniform(-40.0, 40.0, (b, 2))  # nominals far outside the limits too
    rel = rng.uniform(-30, 30, (b, k, 2))
    mask = rng.random((b, k)) < 0.7
    p_o = view[:, None, :2] + rng.uniform(-30, 30, (b, L, 2))
    v_o = rng.uniform(-25, 25, (b, L, 2))
    for turns in (True, False):
        out = safety_filter(view, cmd, MC, SF, rel, mask, p_o, v_o, np.ones((b, L), bool), turns=turns)
        touched = np.any(out != cmd, axis=-1)
        assert np.all(np.linalg.norm(out[touched], axis=-1) <= A_MAX + 1e-9)
        v_next = np.linalg.norm(kin_mod.velocity_ned(view) + out * MC.dt_s, axis=-1)
        assert np.all(v_next[touched] <= MC.multicopter.v_max_m_s + 1e-9)


def test_changes_nothing_far_from_everything():
    """Returned bit for bit: obstacle points at the sensor's edge for a slow vehicle (its
    stopping path stays short of them), vehicles far away flying at it."""
    rng = np.random.default_rng(0)
    b = 32
    rel = rng.uniform(-1, 1, (b, 5, 2))
    rel = 59.0 * rel / np.linalg.norm(rel, axis=-1, keepdims=True)
    slow = S.telemetry_view(np.array([_vehicle((0.0, 0.0), (1.0, 0.0))] * b), False, MC)
    cmd = rng.uniform(-1.0, 1.0, (b, 2))
    assert np.array_equal(safety_filter(slow, cmd, MC, SF, rel, np.ones((b, 5), bool)), cmd)
    state = np.array([_vehicle(p, v) for p, v in zip(rng.uniform(-10, 10, (b, 2)), rng.uniform(-20, 20, (b, 2)))])
    view = S.telemetry_view(state, False, MC)
    cmd = rng.uniform(-12.0, 12.0, (b, 2))
    far = view[:, None, :2] + np.array([[[400.0, 0.0], [0.0, -400.0]]])
    v_far = -np.sign(far - view[:, None, :2]) * 25.0
    assert np.array_equal(safety_filter(view, cmd, MC, SF, None, None, far, v_far, np.ones((b, 2), bool)), cmd)
    # and a point in the way does change it (the test can fail)
    ahead = kin_mod.velocity_ned(view)[:, None, :] * 0.3
    assert not np.array_equal(safety_filter(view, cmd, MC, SF, ahead, np.ones((b, 1), bool)), cmd)


def test_the_fence_is_a_hazard_of_the_leaders_filter():
    lo, hi = np.array([[0.0, 0.0]]), np.array([[600.0, 600.0]])
    rel, mask = fence_points(np.array([[590.0, 20.0]]), np.zeros((1, 0, 2)), np.zeros((1, 0), bool), lo, hi, SENSOR)
    assert rel.shape == (1, 4, 2)
    assert np.array_equal(rel[0], [[-590.0, 0.0], [10.0, 0.0], [0.0, -20.0], [0.0, 580.0]])
    assert mask[0].tolist() == [False, True, True, False]
    # flown: pushed north at the fence, it stops inside it
    state = _vehicle((500.0, 300.0), (25.0, 0.0), (A_MAX, 0.0))[None]
    for _ in range(200):
        view = S.telemetry_view(state, False, MC)
        r, m = fence_points(view[:, :2], np.zeros((1, 0, 2)), np.zeros((1, 0), bool), lo, hi, SENSOR)
        state = _step(state, safety_filter(view, np.array([[A_MAX, 0.0]]), MC, SF, r, m))
    assert state[0, 3] < 1e-3 and 600.0 - state[0, 0] >= MC.vehicle_radius_m + SF.margin_obstacle_m - 1e-6


# -- the filter of a multicopter that knows its acceleration (AccelEstimate, _jerk_filter) --
def _fly_known(state, push, world, steps, cmd_of=None):
    """Fly (1, 8) under the filter with its telemetry's acceleration estimate and every
    sector's return (step.filter_hazards); returns the states flown."""
    cfg_mc = Config(kin=MC, sensor=replace(SENSOR, motion_points="runs"))  # the runs: perceive() below
    mem = AccelEstimate()
    mem.update(Multicopter.velocity_ned(state) - state[:, AN:AE + 1] * MC.dt_s, MC.dt_s)  # as if flown before
    out = []
    for _ in range(steps):
        scan = scan_cm(state[:, None, :2], world, SENSOR)[:, 0]
        rel, mask = perceive(scan, SENSOR)
        view = S.telemetry_view(state, False, MC)
        pts, valid, _ = S.filter_hazards(scan, rel, mask, cfg_mc)
        acc = S.own_acceleration(mem, view, cfg_mc)
        cmd = safety_filter(view, push if cmd_of is None else cmd_of(view), MC, SF, pts, valid, accel_m_s2=acc)
        assert np.linalg.norm(cmd) <= A_MAX + 1e-9
        state = _step(state, cmd)
        out.append(state[0].copy())
    return np.array(out)


def test_the_acceleration_estimate_is_the_flown_one():
    """From successive telemetry velocities: the acceleration the vehicle flew (its state's
    AN/AE), None on the first velocity and after forget."""
    cfg_mc = Config(kin=MC, sensor=replace(SENSOR, motion_points="runs"))  # the runs: perceive() below
    state = _vehicle((0.0, 0.0), (3.0, -1.0))[None]
    mem = AccelEstimate()
    assert S.own_acceleration(mem, S.telemetry_view(state, False, MC), cfg_mc) is None
    for k in range(15):
        state = _step(state, np.array([[A_MAX * np.cos(k), A_MAX * np.sin(k)]]))
        est = S.own_acceleration(mem, S.telemetry_view(state, False, MC), cfg_mc)
        assert np.allclose(est, state[:, AN:AE + 1], atol=1e-9)
    mem.forget()
    assert S.own_acceleration(mem, S.telemetry_view(state, False, MC), cfg_mc) is None
    assert S.own_acceleration(AccelEstimate(), S.telemetry_view(state, False, MC), Config()) is None  # the unicycle


@pytest.mark.parametrize("a0", [(A_MAX, 0.0), (0.0, 0.0), (-A_MAX, 0.0), (5.0, 8.0), (-3.0, -9.0)])
def test_the_known_stopping_distance_bounds_the_flown_stop(a0):
    """From any speed and a known acceleration (lateral parts included), braking along the
    velocity gets no farther along it than s(v, a_e), a_e = |a + a_max v̂| − a_max; with a = a_max along the
    velocity it is the worst case of stopping_distance."""
    v = np.linspace(0.5, MC.multicopter.v_max_m_s, 30)
    a0 = np.asarray(a0, float)
    a_e = np.linalg.norm(a0 + np.array([A_MAX, 0.0])) - A_MAX
    if np.array_equal(a0, [A_MAX, 0.0]):
        assert np.allclose(stopping_distance_known(v, a_e, MC), stopping_distance(v, MC))
    state = np.array([_vehicle((0.0, 0.0), (v0, 0.0), a0) for v0 in v])
    path = [state[:, :2]]
    for _ in range(300):
        vel = Multicopter.velocity_ned(state)
        state = _step(state, -vel / np.maximum(np.linalg.norm(vel, axis=-1, keepdims=True), 1e-12)
                      * np.minimum(A_MAX, np.linalg.norm(vel, axis=-1, keepdims=True) / MC.dt_s))
        path.append(state[:, :2])
    assert np.all(state[:, 3] < 1e-2)
    reach = np.array(path)[..., 0].max(axis=0)  # the farthest it got along its velocity
    assert np.all(reach <= stopping_distance_known(v, a_e, MC) + 1e-9)
    # and it is not the worst case (the test can tell them apart)
    if a_e < 0.0:
        assert np.all(stopping_distance_known(v, a_e, MC) < stopping_distance(v, MC) - 1.0)


@pytest.mark.parametrize("v0,a0", [(25.0, A_MAX), (25.0, 0.0), (30.0, A_MAX), (8.0, A_MAX), (15.0, -A_MAX)])
def test_knowing_its_acceleration_it_stops_at_the_margin(v0, a0):
    """Pushed into a wall: it stops outside the margin, and closer to it than the worst
    case allows (no s0 of the ramp: within 0.3 m of the margin)."""
    world = make_world([("square", (115.0, y), 15.0) for y in range(-60, 61, 30)])
    path = _fly_known(_vehicle((0.0, 0.0), (v0, 0.0), (a0, 0.0))[None], np.array([[A_MAX, 0.0]]), world, 300)
    gap = 100.0 - path[:, 0] - MC.vehicle_radius_m
    assert path[-1, 3] < 0.5  # it holds there (pushed on, it dithers at the margin)
    assert gap.min() >= SF.margin_obstacle_m - 0.05  # cm flooring of OBSTACLE_DISTANCE
    assert gap[-1] <= SF.margin_obstacle_m + 0.3


def test_every_sector_is_a_hazard_of_the_multicopters_filter():
    """Flying east along a wall 8 m to its north toward a block ahead that is one run of
    returns with the wall: the run's nearest point is the wall's, so a filter on the runs
    does not see the block; on every sector it stops short of it."""
    wall = [("square", (-20.0, x), 11.0) for x in range(-40, 100, 20)]
    world = make_world(wall + [("square", (0.0, 60.0), 10.0)])
    rel, mask = perceive(scan_cm(np.zeros((1, 1, 2)), world, SENSOR), SENSOR)
    pts, valid = sector_points(scan_cm(np.zeros((1, 1, 2)), world, SENSOR), SENSOR)
    assert mask.sum() < valid.sum()
    assert not np.any(mask[0, 0] & (np.abs(rel[0, 0, :, 0]) < 5.0) & (rel[0, 0, :, 1] > 40.0))  # the block hidden
    assert np.any(valid[0, 0] & (np.abs(pts[0, 0, :, 0]) < 5.0) & (pts[0, 0, :, 1] > 40.0))
    path = _fly_known(_vehicle((0.0, 0.0), (0.0, 20.0))[None], np.array([[0.0, A_MAX]]), world, 150)
    assert path[-1, 3] < 0.5  # it holds there (pushed on, it dithers at the margin)
    assert 50.0 - path[:, 1].max() - MC.vehicle_radius_m >= SF.margin_obstacle_m - 0.05


def test_a_multicopter_at_rest_gets_out_of_a_movers_way():
    """A block closing in at 5 m/s (its closing speed from the scan, obstacle_motion):
    a hovering multicopter is not safe where it is; the filter moves it away."""
    cfg_mc = Config(kin=MC, sensor=replace(SENSOR, motion_points="runs"))  # the runs: perceive() below
    state = _vehicle((0.0, 0.0), (0.0, 0.0))[None]
    world = make_world([("square", (12.0, 0.0), 5.0)], velocities=[(-5.0, 0.0)])
    scan = scan_cm(state[:, None, :2], world, SENSOR)[:, 0]
    rel, mask = perceive(scan, SENSOR)
    closing = np.where(mask, 5.0, 0.0)
    pts, valid, w = S.filter_hazards(scan, rel, mask, cfg_mc, closing)
    assert w[valid].min() == 5.0
    view = S.telemetry_view(state, False, MC)
    out = safety_filter(view, np.zeros((1, 2)), MC, SF, pts, valid, accel_m_s2=np.zeros((1, 2)), obs_closing_m_s=w)
    assert out[0, 0] < -1.0  # away from it (south)
    # static, the same block leaves it alone
    assert np.array_equal(safety_filter(view, np.zeros((1, 2)), MC, SF, pts, valid, accel_m_s2=np.zeros((1, 2)),
                                        obs_closing_m_s=np.zeros_like(w)), np.zeros((1, 2)))


def _filtered_pair(sf, a, b, v_des, steps):
    """Fly two multicopters (each knows its acceleration, hears the other) toward their
    velocities v_des (2, 2) under the filter; the smallest disc gap flown."""
    state, gap = np.array([a, b]), np.inf
    for _ in range(steps):
        view = S.telemetry_view(state, False, MC)
        vel = kin_mod.velocity_ned(view)
        nominal = clip_norm((v_des - vel) / MC.dt_s, A_MAX)
        cmd = safety_filter(view, nominal, MC, sf, None, None, view[::-1, None, :2], vel[::-1, None],
                            np.ones((2, 1), bool), accel_m_s2=state[:, AN:AE + 1])
        state = _step(state, cmd)
        gap = min(gap, np.linalg.norm(state[0, :2] - state[1, :2]) - 2.0 * MC.vehicle_radius_m)
    return gap


@pytest.mark.parametrize("angle_deg", [180.0, 90.0, 45.0])
@pytest.mark.parametrize("v0", [5.0, 15.0, 25.0])
def test_two_multicopters_on_a_collision_course_keep_apart(v0, angle_deg):
    """Both flying at v0 for the same point, 100 m out, each holding its course: the
    vehicle barrier keeps them from touching; the same flight without the filter collides
    (the test can fail)."""
    th = np.deg2rad(angle_deg)
    a = _vehicle((-100.0, 0.0), (v0, 0.0))
    b = _vehicle((-100.0 * np.cos(th), -100.0 * np.sin(th)), (v0 * np.cos(th), v0 * np.sin(th)))
    v_des = np.array([[v0, 0.0], [v0 * np.cos(th), v0 * np.sin(th)]])
    assert _filtered_pair(SF, a, b, v_des, 250) > 0.0
    off = replace(SF, enabled=False)
    assert _filtered_pair(off, a, b, v_des, 250) < 0.0



def _leader_cmd(sf, leader, follower, nominal, pair):
    """The filtered command (1, 2) of a multicopter leader (knows its acceleration) that hears
    one follower, with or without ``pair_vehicles``."""
    view = S.telemetry_view(np.array([leader]), False, MC)
    fview = S.telemetry_view(np.array([follower]), False, MC)
    return safety_filter(view, nominal, MC, sf, None, None, fview[:, None, :2],
                         kin_mod.velocity_ned(fview)[:, None], np.ones((1, 1), bool),
                         accel_m_s2=np.zeros((1, 2)), pair_vehicles=pair)


def test_a_multicopter_leader_turns_toward_a_follower_flying_beside_it():
    """A leader turning west (course −45°, 14 m/s) with a follower 12 m west of it still
    flying north at 14 m/s: while both brake to rest the pair stays apart, so the leader may
    go on turning west at a_max (pair_vehicles); the reciprocal budget charges the
    follower's whole stopping path toward the leader (about 27 m) and forbids it (the test
    can fail)."""
    c = 14.0 * np.cos(np.pi / 4)
    leader = _vehicle((0.0, 0.0), (c, -c))
    follower = _vehicle((0.0, -12.0), (14.0, 0.0))
    west = np.array([[0.0, -A_MAX]])
    assert np.array_equal(_leader_cmd(SF, leader, follower, west, True), west)
    assert _leader_cmd(SF, leader, follower, west, False)[0, 1] > 0.0
    # a follower 12 m ahead flying at the leader still bounds it: the pair would meet while
    # both brake, and the filter changes the command
    at_it = _vehicle((12.0 * np.cos(np.pi / 4), -12.0 * np.cos(np.pi / 4)), (-c, c))
    assert not np.array_equal(_leader_cmd(SF, leader, at_it, west, True), west)


@pytest.mark.parametrize("angle_deg", [180.0, 90.0, 45.0])
@pytest.mark.parametrize("v0", [5.0, 15.0, 25.0])
def test_a_pair_barrier_leader_and_a_reciprocal_follower_on_a_collision_course_keep_apart(v0, angle_deg):
    """The course of test_two_multicopters_on_a_collision_course_keep_apart with vehicle 0
    a leader on the pair's barrier (pair_vehicles) and vehicle 1 on the reciprocal budgets:
    they do not touch."""
    th = np.deg2rad(angle_deg)
    state = np.array([_vehicle((-100.0, 0.0), (v0, 0.0)),
                      _vehicle((-100.0 * np.cos(th), -100.0 * np.sin(th)), (v0 * np.cos(th), v0 * np.sin(th)))])
    v_des = np.array([[v0, 0.0], [v0 * np.cos(th), v0 * np.sin(th)]])
    gap = np.inf
    for _ in range(250):
        view = S.telemetry_view(state, False, MC)
        vel = kin_mod.velocity_ned(view)
        nominal = clip_norm((v_des - vel) / MC.dt_s, A_MAX)
        cmd = np.concatenate([
            safety_filter(view[i:i + 1], nominal[i:i + 1], MC, SF, None, None, view[None, 1 - i:2 - i, :2],
                          vel[None, 1 - i:2 - i], np.ones((1, 1), bool), accel_m_s2=state[i:i + 1, AN:AE + 1],
                          pair_vehicles=i == 0) for i in range(2)])
        state = _step(state, cmd)
        gap = min(gap, np.linalg.norm(state[0, :2] - state[1, :2]) - 2.0 * MC.vehicle_radius_m)
    assert gap > 0.0
