"""The safety filter (uavbridge/models/safety.py): barriers kept, limits respected, inert far away."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from unit_worlds import PROPERTY, make_world
from uavbridge.config import KinematicsConfig, SafetyConfig, SensorConfig
from uavbridge.models import kinematics as kin_mod
from uavbridge.models.safety import safety_filter, speed_for_distance, stopping_distance
from uavbridge.models.sensor import perceive, scan_cm

KIN = KinematicsConfig()
SF = SafetyConfig()
SENSOR = SensorConfig()
FULL_AHEAD = np.array([KIN.a_max_m_s2, 0.0])  # the worst nominal: full throttle, straight on


def test_stopping_distance_inverse_and_bound():
    v = np.linspace(0.0, KIN.v_max_m_s, 61)
    assert np.allclose(speed_for_distance(stopping_distance(v, KIN), KIN), v)
    # the bound holds for eq 3's discrete stop: fly v this step, then brake at a_max
    for v0 in v:
        s, sp = v0 * KIN.dt_s, v0
        while sp > 0:
            sp = max(0.0, sp - KIN.a_max_m_s2 * KIN.k_a)
            s += sp * KIN.dt_s
        assert s <= stopping_distance(v0, KIN) + 1e-9


def _fly_pairs(state: np.ndarray, steps: int, sf: SafetyConfig = SF) -> np.ndarray:
    """B pairs (B, 2, 4), both commanded full ahead, each filtering against the other as it
    hears it; returns the smallest disc gap of each pair over the flight."""
    gap = np.full(state.shape[0], np.inf)
    lo, hi = np.full(2, -1e6), np.full(2, 1e6)
    for _ in range(steps):
        vel = kin_mod.velocity_ned(state)
        cmd = np.empty(state.shape[:2] + (2,))
        for i in range(2):
            j = 1 - i
            cmd[:, i] = safety_filter(state[:, i], np.broadcast_to(FULL_AHEAD, (state.shape[0], 2)), KIN, sf,
                                      p_o=state[:, j:j + 1, :2], v_o=vel[:, j:j + 1], o_mask=np.ones((state.shape[0], 1), bool))
        state = kin_mod.step(state, cmd, KIN, lo, hi)
        gap = np.minimum(gap, np.linalg.norm(state[:, 0, :2] - state[:, 1, :2], axis=-1) - 2 * KIN.vehicle_radius_m)
    return gap


def test_head_on_pair_keeps_the_margin():
    # 100 m apart, closing at 2 x 25 m/s, both pushed full ahead into each other
    state = np.array([[[0.0, 0.0, 0.0, 25.0], [100.0, 0.0, np.pi, 25.0]]])
    gap = _fly_pairs(state, 200)
    assert gap[0] >= SF.margin_vehicle_m - 1e-6


def test_crossing_pairs_never_touch():
    # a batch of pairs on collision courses at every crossing angle and speed
    rng = np.random.default_rng(3)
    b = 64
    ang = rng.uniform(0.3, 2 * np.pi - 0.3, b)  # not side by side on the same track
    d = rng.uniform(20.0, 120.0, b)
    s0, s1 = rng.uniform(0.0, 25.0, b), rng.uniform(0.0, 25.0, b)
    meet = np.zeros((b, 2))
    p1 = meet - d[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    state = np.zeros((b, 2, 4))
    state[:, 0] = np.c_[-d, np.zeros(b), np.zeros(b), s0]  # north-bound to the origin
    state[:, 1] = np.c_[p1, np.mod(ang, 2 * np.pi), s1]  # toward the origin along ang
    gap = _fly_pairs(state, 150)
    assert np.all(gap >= SF.margin_vehicle_m - 0.05), np.min(gap)


def test_a_vehicle_commanded_into_a_wall_stops_within_its_braking_distance():
    # a wall of squares across the way, 100 m north; the vehicle at 25 m/s is pushed on
    world = make_world([("square", (115.0, y), 15.0) for y in range(-60, 61, 30)])
    face = 100.0
    state = np.array([[[0.0, 0.0, 0.0, 25.0]]])
    first = None
    for _ in range(300):
        rel, mask = perceive(scan_cm(state[..., :2], world, SENSOR), SENSOR)
        cmd = safety_filter(state[:, 0], FULL_AHEAD[None], KIN, SF, rel[:, 0], mask[:, 0])
        if first is None and cmd[0, 0] < FULL_AHEAD[0]:
            first = state[0, 0].copy()  # where the filter first held it back
        state = kin_mod.step(state, cmd[:, None], KIN, np.full(2, -1e6), np.full(2, 1e6))
    x, v = state[0, 0, 0], state[0, 0, 3]
    assert v == 0.0
    clearance = face - x - KIN.vehicle_radius_m
    assert clearance >= SF.margin_obstacle_m - 0.05  # cm flooring of OBSTACLE_DISTANCE
    assert first is not None and x - first[0] <= stopping_distance(first[3], KIN) + 1e-6
    # and it did not stop needlessly early: within 1 m + the margin of the face
    assert clearance <= SF.margin_obstacle_m + 1.0


@PROPERTY
@given(st.integers(0, 2**31 - 1))
def test_limits_always_respected(seed):
    rng = np.random.default_rng(seed)
    b, k, L = 16, 6, 4
    state = np.c_[rng.uniform(-50, 50, (b, 2)), rng.uniform(0, 2 * np.pi, b), rng.uniform(0, KIN.v_max_m_s, b)]
    cmd = rng.uniform(-40.0, 40.0, (b, 2))  # nominals far outside the limits too
    rel = rng.uniform(-30, 30, (b, k, 2))
    mask = rng.random((b, k)) < 0.7
    p_o = state[:, None, :2] + rng.uniform(-30, 30, (b, L, 2))
    v_o = rng.uniform(-25, 25, (b, L, 2))
    out = safety_filter(state, cmd, KIN, SF, rel, mask, p_o, v_o, np.ones((b, L), bool))
    touched = np.any(out != cmd, axis=-1)
    o = out[touched]
    assert np.all(np.abs(o[:, 0]) <= KIN.a_max_m_s2 + 1e-9)
    assert np.all(np.abs(o[:, 1]) <= KIN.omega_max_rad_s / KIN.k_omega + 1e-9)
    v_next = state[touched, 3] + KIN.k_a * o[:, 0]
    assert np.all(v_next <= KIN.v_max_m_s + 1e-9) and np.all(v_next >= KIN.v_min_m_s - 1e-9)
    # a filtered command is never faster than the nominal one
    def flown(c):
        return kin_mod.step(state, c, KIN, np.full(2, -1e6), np.full(2, 1e6))[:, 3]

    assert np.all(flown(out) <= flown(cmd) + 1e-9)


def test_changes_nothing_far_from_everything():
    rng = np.random.default_rng(0)
    b = 32
    state = np.c_[rng.uniform(-10, 10, (b, 2)), rng.uniform(0, 2 * np.pi, b), rng.uniform(0, 30, b)]
    cmd = rng.uniform(-12.0, 12.0, (b, 2))
    rel = rng.uniform(-1, 1, (b, 5, 2))
    rel = 59.0 * rel / np.linalg.norm(rel, axis=-1, keepdims=True)  # obstacle points at the range's edge
    far = state[:, None, :2] + np.array([[[400.0, 0.0], [0.0, -400.0]]])  # vehicles far away, flying at us
    v_far = -np.sign(far - state[:, None, :2]) * 25.0
    out = safety_filter(state, cmd, KIN, SF, rel, np.ones((b, 5), bool), far, v_far, np.ones((b, 2), bool))
    assert np.array_equal(out, cmd)
    # and the switch: off, even a command into a wall is returned as is
    near = np.broadcast_to(np.array([[3.0, 0.0]]), (b, 1, 2))
    off = SafetyConfig(enabled=False)
    assert np.array_equal(safety_filter(state, cmd, KIN, off, near, np.ones((b, 1), bool)), cmd)


def test_a_blocked_turn_is_replaced_by_a_feasible_one():
    # flying 25 m/s alongside a wall 4 m to the east; the nominal turns hard into it
    state = np.array([[0.0, 0.0, 0.0, 25.0]])
    pts = np.array([[[d, 5.0] for d in (-4.0, 0.0, 4.0, 8.0, 12.0, 16.0)]])
    toward = np.array([[0.0, KIN.omega_max_rad_s]])  # clockwise = toward east in NED
    out = safety_filter(state, toward, KIN, SF, pts, np.ones((1, 6), bool))
    assert out[0, 1] < toward[0, 1]  # the turn into the wall is not flown


@given(st.integers(0, 2**31 - 1))
def test_the_unicycle_ignores_the_multicopters_pair_barrier(seed):
    """``pair_vehicles`` (a multicopter leader's, SafetyConfig.leader_pair_vehicles_multicopter)
    leaves the unicycle's filter bit for bit as it was, with and without an acceleration."""
    rng = np.random.default_rng(seed)
    b, k, L = 16, 6, 4
    state = np.c_[rng.uniform(-20, 20, (b, 2)), rng.uniform(0, 2 * np.pi, b), rng.uniform(0, KIN.v_max_m_s, b)]
    cmd = rng.uniform(-12.0, 12.0, (b, 2))
    rel = rng.uniform(-30, 30, (b, k, 2))
    mask = rng.random((b, k)) < 0.7
    p_o = state[:, None, :2] + rng.uniform(-15, 15, (b, L, 2))
    v_o = rng.uniform(-25, 25, (b, L, 2))
    args = (state, cmd, KIN, SF, rel, mask, p_o, v_o, np.ones((b, L), bool))
    acc = rng.uniform(-5, 5, (b, 2))
    for extra in ({}, {"accel_m_s2": acc}):
        assert np.array_equal(safety_filter(*args, pair_vehicles=True, **extra), safety_filter(*args, **extra))
