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
from uavbridge.config import MULTICOPTER, KinematicsConfig, SafetyConfig, SensorConfig
from uavbridge.models import kinematics as kin_mod
from uavbridge.models.airframe import AE, AN, VE, VN, Multicopter
from uavbridge.models.safety import fence_points, safety_filter, speed_for_distance, stopping_distance
from uavbridge.models.sensor import perceive, scan_cm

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
