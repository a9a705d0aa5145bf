"""From a field or setpoint to the paper's commands [a_c, ω_c], and back (CHOICE).

The paper is silent on how the APF force drives its nonholonomic vehicle. Here:

* a desired NED velocity v_d (from the field: direction F/|F|, speed v_cruise·min(1,
  |F|/F_full); for followers: v + u·Δt) becomes ω_c = k_ψ·wrap(atan2(v_d) − ψ)/K_ω and
  a_c = (|v_d|·max(0, cos e) − v)/K_a, both then clipped to Table I's limits;
* a MAVLink velocity + yaw-rate setpoint maps back to [a_c, ω_c] exactly: ω_c =
  yaw_rate/K_ω and a_c from the speed error, so a leader that sends
  :func:`command_to_setpoint` of its command is flown identically by the SITL.
"""

from __future__ import annotations

import numpy as np

from uavbridge.config import ApfConfig, KinematicsConfig
from uavbridge.models.kinematics import HEADING, SPEED, clip_command, wrap_pi


def force_to_velocity(force: np.ndarray, apf: ApfConfig, cruise_m_s: float) -> np.ndarray:
    """Desired NED velocity (..., 2) along the field, speed saturating at cruise_m_s."""
    n = np.linalg.norm(force, axis=-1, keepdims=True)
    speed = cruise_m_s * np.minimum(1.0, n / apf.f_full_speed)
    return np.where(n > 1e-9, force / np.where(n > 1e-9, n, 1.0) * speed, 0.0)


def setpoint_to_command(
    state: np.ndarray,
    vel_ned_m_s: np.ndarray,
    kin: KinematicsConfig,
    yaw_rate_rad_s: np.ndarray | None = None,
) -> np.ndarray:
    """[a_c, ω_c] (..., 2) that track a NED velocity (and optionally a yaw rate).

    Without a yaw rate the heading servoes onto the velocity's direction (gain k_ψ);
    with one, it is used as is. The speed target is |v_sp|·max(0, cos e), where e is the
    angle between v_sp and the heading after this step's turn (a unicycle cannot slip).
    """
    state = np.asarray(state, dtype=float)
    vel = np.asarray(vel_ned_m_s, dtype=float)
    psi = state[..., HEADING]
    speed_sp = np.linalg.norm(vel, axis=-1)
    has_dir = speed_sp > 1e-6
    psi_sp = np.where(has_dir, np.arctan2(vel[..., 1], vel[..., 0]), psi)
    if yaw_rate_rad_s is None:
        omega = np.clip(kin.k_heading * wrap_pi(psi_sp - psi), -kin.omega_max_rad_s, kin.omega_max_rad_s)
    else:
        omega = np.clip(np.asarray(yaw_rate_rad_s, dtype=float), -kin.omega_max_rad_s, kin.omega_max_rad_s)
    psi_next = psi + omega * kin.dt_s
    target = speed_sp * np.maximum(0.0, np.cos(wrap_pi(psi_sp - psi_next)))
    a_c = (target - state[..., SPEED]) / kin.k_a
    cmd = np.stack([a_c, omega / kin.k_omega], axis=-1)
    return clip_command(cmd, kin)


def command_to_setpoint(state: np.ndarray, cmd: np.ndarray, kin: KinematicsConfig) -> tuple[np.ndarray, np.ndarray]:
    """The velocity + yaw-rate setpoint whose tracking reproduces ``cmd`` exactly.

    Returns (vel_ned_m_s (..., 2), yaw_rate_rad_s (...)): the velocity the vehicle will
    have after this step (eqs 3-5) and the turn rate Ω of eq 4.
    """
    state = np.asarray(state, dtype=float)
    cmd = clip_command(np.asarray(cmd, dtype=float), kin)
    v_next = np.clip(state[..., SPEED] + kin.k_a * cmd[..., 0], kin.v_min_m_s, kin.v_max_m_s)
    omega = np.clip(kin.k_omega * cmd[..., 1], -kin.omega_max_rad_s, kin.omega_max_rad_s)
    psi_next = state[..., HEADING] + omega * kin.dt_s
    vel = np.stack([v_next * np.cos(psi_next), v_next * np.sin(psi_next)], axis=-1)
    return vel, omega


def mavlink_state_view(state: np.ndarray) -> np.ndarray:
    """The state an onboard computer reconstructs from MAVLink telemetry (float32 fields):
    LOCAL_POSITION_NED x, y, vx, vy and ATTITUDE yaw (in [−π, π)) are float32 on the wire;
    heading = yaw mod 2π, speed = |(vx, vy)|. The offline simulator feeds its controllers this
    view so that it flies exactly what the agents fly against the SITL."""
    state = np.asarray(state, dtype=float)
    f32 = np.float32
    out = np.empty_like(state)
    out[..., 0] = state[..., 0].astype(f32)
    out[..., 1] = state[..., 1].astype(f32)
    yaw = wrap_pi(state[..., HEADING]).astype(f32).astype(float)
    out[..., HEADING] = np.mod(yaw, 2.0 * np.pi)
    v = state[..., SPEED]
    vn = (v * np.cos(state[..., HEADING])).astype(f32).astype(float)
    ve = (v * np.sin(state[..., HEADING])).astype(f32).astype(float)
    out[..., SPEED] = np.hypot(vn, ve)
    return out


def mavlink_setpoint(vel_ned_m_s: np.ndarray, yaw_rate_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SET_POSITION_TARGET_LOCAL_NED carries vx, vy and yaw_rate as float32."""
    return (np.asarray(vel_ned_m_s).astype(np.float32).astype(float),
            np.asarray(yaw_rate_rad_s).astype(np.float32).astype(float))
