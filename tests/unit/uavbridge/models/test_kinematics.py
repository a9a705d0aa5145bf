"""Unicycle kinematics, eqs 3-9, NED form, with hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from unit_worlds import PROPERTY

from uavbridge.models.kinematics import body_velocity, clip_command, step, velocity_ned, wrap_pi
from uavbridge.models.world import empty_world, out_of_bounds

LO, HI = (0.0, 0.0), (600.0, 600.0)


def one(state, cmd, cfg, lo=LO, hi=HI):
    return step(np.array(state, float), np.array(cmd, float), cfg.kin, lo, hi)


def test_eq3_speed_integrates_acceleration(cfg):
    # v' = v + K_a a_c = 10 + 0.1 * 5 = 10.5
    assert one([100, 200, 0.5, 10.0], [5.0, 0.0], cfg)[3] == pytest.approx(10.5, abs=1e-12)


def test_eq3_speed_clipped_to_vmin_vmax_and_accel_to_amax(cfg):
    assert one([100, 200, 0.0, 29.8], [10.0, 0.0], cfg)[3] == pytest.approx(30.0)  # 30.8 -> v_max
    assert one([100, 200, 0.0, 0.5], [-10.0, 0.0], cfg)[3] == 0.0  # -0.5 -> v_min = 0
    assert one([100, 200, 0.0, 0.0], [50.0, 0.0], cfg)[3] == pytest.approx(1.0)  # a_c 50 -> a_max 10


def test_eq4_turn_rate_is_k_omega_times_command_clipped(cfg):
    # Ω = clip(K_ω ω_c, ±2): ω_c = 0.3 -> ψ' = 0.5 + 0.03; ω_c = 5 -> Ω = 2 -> ψ' = 0.5 + 0.2
    assert one([100, 200, 0.5, 10.0], [0.0, 0.3], cfg)[2] == pytest.approx(0.53, abs=1e-12)
    assert one([100, 200, 0.5, 10.0], [0.0, 5.0], cfg)[2] == pytest.approx(0.70, abs=1e-12)
    assert one([100, 200, 0.5, 10.0], [0.0, -5.0], cfg)[2] == pytest.approx(0.30, abs=1e-12)


def test_eq5_heading_wraps_modulo_two_pi(cfg):
    # 6.2 + 2 * 0.1 = 6.4 -> 6.4 - 2π = 0.116814...
    assert one([100, 200, 6.2, 0.0], [0.0, 2.0], cfg)[2] == pytest.approx(6.4 - 2 * math.pi, abs=1e-12)
    assert one([100, 200, 0.05, 0.0], [0.0, -2.0], cfg)[2] == pytest.approx(2 * math.pi - 0.15, abs=1e-12)


def test_eq6_ned_position_uses_new_speed_and_heading(cfg):
    # north: x += v' Δt; east (ψ = π/2): y += v' Δt (NED, no minus sign)
    s = one([100, 200, 0.0, 10.0], [0.0, 0.0], cfg)
    assert s[:2] == pytest.approx([101.0, 200.0], abs=1e-12)
    s = one([100, 200, math.pi / 2, 10.0], [0.0, 0.0], cfg)
    assert s[:2] == pytest.approx([100.0, 201.0], abs=1e-12)
    # v' = 10.5, ψ' = 0.53: x += 1.05 cos 0.53 = 0.905948..., y += 1.05 sin 0.53 = 0.530686...
    s = one([100, 200, 0.5, 10.0], [5.0, 0.3], cfg)
    assert s[0] == pytest.approx(100.0 + 1.05 * 0.8628070705, abs=1e-9)
    assert s[1] == pytest.approx(200.0 + 1.05 * 0.5055333412, abs=1e-9)


@PROPERTY
@given(psi=st.floats(0, 2 * math.pi), v=st.floats(0, 30), a=st.floats(-10, 10), w=st.floats(-2, 2))
def test_eq7_no_lateral_slip(psi, v, a, w):
    from uavbridge.config import DEFAULT

    s0 = np.array([300.0, 300.0, psi, v])
    s1 = step(s0, np.array([a, w]), DEFAULT.kin, LO, HI)
    dx, dy = s1[0] - s0[0], s1[1] - s0[1]
    # ẏ cos ψ − ẋ sin ψ = 0 with the step's displacement and its new heading
    assert dy * math.cos(s1[2]) - dx * math.sin(s1[2]) == pytest.approx(0.0, abs=1e-9)
    vel = velocity_ned(s1)
    assert vel[1] * math.cos(s1[2]) - vel[0] * math.sin(s1[2]) == pytest.approx(0.0, abs=1e-9)
    assert body_velocity(s1)[1] == 0.0 and body_velocity(s1)[0] == s1[3]


@PROPERTY
@given(psi=st.floats(0, 2 * math.pi), v=st.floats(0, 30), a=st.floats(-1e3, 1e3), w=st.floats(-1e3, 1e3))
def test_eq8_speed_and_turn_rate_bounds(psi, v, a, w):
    from uavbridge.config import DEFAULT

    kin = DEFAULT.kin
    s1 = step(np.array([300.0, 300.0, psi, v]), np.array([a, w]), kin, LO, HI)
    assert kin.v_min_m_s <= s1[3] <= kin.v_max_m_s
    assert abs(s1[3] - v) <= kin.k_a * kin.a_max_m_s2 + 1e-12
    assert abs(wrap_pi(s1[2] - psi)) <= kin.omega_max_rad_s * kin.dt_s + 1e-9
    c = clip_command(np.array([a, w]), kin)
    assert abs(c[0]) <= kin.a_max_m_s2 and abs(kin.k_omega * c[1]) <= kin.omega_max_rad_s


def test_eq9_position_clipped_to_the_arena_and_counted_out_of_bounds(cfg):
    s = one([599.5, 300.0, 0.0, 10.0], [0.0, 0.0], cfg)
    assert s[:2] == pytest.approx([600.0, 300.0])
    s2 = one([300.0, 0.5, 3 * math.pi / 2, 10.0], [0.0, 0.0], cfg)  # heading west
    assert s2[:2] == pytest.approx([300.0, 0.0], abs=1e-9)
    w = empty_world(1)
    pts = np.array([[s[:2], s2[:2], [300.0, 300.0]]])
    assert out_of_bounds(pts, w).tolist() == [[True, True, False]]


def test_batched_step_equals_row_by_row(cfg):
    rng = np.random.default_rng(3)
    states = np.column_stack([rng.uniform(10, 590, (5, 2)), rng.uniform(0, 6.28, 5), rng.uniform(0, 30, 5)])
    cmds = np.column_stack([rng.uniform(-20, 20, 5), rng.uniform(-3, 3, 5)])
    batched = step(states.reshape(5, 1, 4), cmds.reshape(5, 1, 2), cfg.kin, LO, HI)
    for i in range(5):
        assert np.array_equal(batched[i, 0], step(states[i], cmds[i], cfg.kin, LO, HI))


def test_wrap_pi_range():
    a = np.array([-3 * math.pi, -math.pi, 0.0, math.pi, 2.5 * math.pi])
    w = wrap_pi(a)
    assert np.all((w >= -math.pi) & (w < math.pi))
    assert w == pytest.approx([-math.pi, -math.pi, 0.0, -math.pi, 0.5 * math.pi])
