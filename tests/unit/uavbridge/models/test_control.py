"""Force -> desired velocity -> [a_c, ω_c], and the setpoint <-> command round trip."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from unit_worlds import PROPERTY

from uavbridge.config import DEFAULT
from uavbridge.models.control import command_to_setpoint, force_to_velocity, setpoint_to_command
from uavbridge.models.kinematics import step

KIN, APF = DEFAULT.kin, DEFAULT.apf  # k_ψ = 4, Ω_max = 2, a_max = 10, K_a = 0.1; F_full = 100


def test_force_to_velocity_scales_with_the_field_and_saturates():
    assert force_to_velocity(np.array([50.0, 0.0]), APF, 20.0) == pytest.approx([10.0, 0.0])  # half of F_full
    assert force_to_velocity(np.array([0.0, 300.0]), APF, 20.0) == pytest.approx([0.0, 20.0])  # saturated
    assert force_to_velocity(np.array([-30.0, 40.0]), APF, 20.0) == pytest.approx([-6.0, 8.0])  # |F| = 50
    assert force_to_velocity(np.array([0.0, 0.0]), APF, 20.0) == pytest.approx([0.0, 0.0])


def test_setpoint_to_command_hand_values():
    st0 = np.array([100.0, 100.0, 0.0, 5.0])  # heading north at 5 m/s
    # straight ahead at 10.5 m/s: a_c = (10.5 − 5)/0.1 = 55 -> 10; no turn
    assert setpoint_to_command(st0, np.array([10.5, 0.0]), KIN) == pytest.approx([10.0, 0.0])
    st1 = np.array([100.0, 100.0, 0.0, 10.0])
    assert setpoint_to_command(st1, np.array([10.5, 0.0]), KIN) == pytest.approx([5.0, 0.0], abs=1e-9)
    # east: error π/2 -> ω = clip(4·π/2, ±2) = 2; after the turn ψ = 0.2, target = 10 cos(π/2 − 0.2)
    # = 10 sin 0.2 = 1.98669; a_c = (1.98669 − 5)/0.1 = −30.1 -> −10
    assert setpoint_to_command(st0, np.array([0.0, 10.0]), KIN) == pytest.approx([-10.0, 2.0])
    # small error: 0.1 rad to the east of north -> ω = 0.4, ψ' = 0.04, target = 6 cos(0.06)
    sp = 6.0 * np.array([math.cos(0.1), math.sin(0.1)])
    st2 = np.array([100.0, 100.0, 0.0, 6.0])
    assert setpoint_to_command(st2, sp, KIN) == pytest.approx([(6 * math.cos(0.06) - 6.0) / 0.1, 0.4], abs=1e-9)
    # behind the vehicle: the unicycle slows down (cos e < 0 -> target 0) while turning
    assert setpoint_to_command(st0, np.array([-10.0, -1e-3]), KIN) == pytest.approx([-10.0, -2.0])
    # zero setpoint: hold heading, brake
    assert setpoint_to_command(st0, np.array([0.0, 0.0]), KIN) == pytest.approx([-10.0, 0.0])


def test_setpoint_with_yaw_rate_uses_it():
    st0 = np.array([100.0, 100.0, 0.0, 6.0])
    sp = np.array([6.0 * math.cos(0.05), 6.0 * math.sin(0.05)])
    cmd = setpoint_to_command(st0, sp, KIN, yaw_rate_rad_s=np.array(0.5))
    assert cmd == pytest.approx([0.0, 0.5], abs=1e-9)  # ψ' = 0.05 = the setpoint's direction
    assert setpoint_to_command(st0, sp, KIN, yaw_rate_rad_s=np.array(9.0))[1] == pytest.approx(2.0)


@PROPERTY
@given(psi=st.floats(0, 2 * math.pi), v=st.floats(0, 30), a=st.floats(-10, 10), w=st.floats(-2, 2))
def test_command_to_setpoint_then_setpoint_to_command_is_the_same_command(psi, v, a, w):
    v_next = v + KIN.k_a * a
    assume(KIN.v_min_m_s + 1e-3 <= v_next <= KIN.v_max_m_s)  # an unclipped speed: a_c is recoverable
    state = np.array([300.0, 300.0, psi, v])
    cmd = np.array([a, w])
    vel, yaw_rate = command_to_setpoint(state, cmd, KIN)
    back = setpoint_to_command(state, vel, KIN, yaw_rate_rad_s=yaw_rate)
    assert back == pytest.approx(cmd, abs=1e-9)
    s1, s2 = step(state, cmd, KIN, (0, 0), (600, 600)), step(state, back, KIN, (0, 0), (600, 600))
    assert s2 == pytest.approx(s1, abs=1e-9)
    assert np.linalg.norm(vel) == pytest.approx(s1[3], abs=1e-9)  # the setpoint is the velocity after the step


def test_command_to_setpoint_hand_values():
    vel, rate = command_to_setpoint(np.array([0.0, 0.0, 0.0, 10.0]), np.array([5.0, 5.0]), KIN)
    # v' = 10.5, Ω clipped to 2, ψ' = 0.2
    assert rate == pytest.approx(2.0) and vel == pytest.approx([10.5 * math.cos(0.2), 10.5 * math.sin(0.2)])


def test_batched_commands_match_single_ones():
    rng = np.random.default_rng(11)
    states = np.column_stack([rng.uniform(0, 600, (6, 2)), rng.uniform(0, 6.28, 6), rng.uniform(0, 30, 6)])
    sps = rng.uniform(-30, 30, (6, 2))
    batched = setpoint_to_command(states, sps, KIN)
    for i in range(6):
        assert np.array_equal(batched[i], setpoint_to_command(states[i], sps[i], KIN))
