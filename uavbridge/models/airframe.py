"""The vehicle side's airframe models: the paper's unicycle and a holonomic multicopter.

The shared step pipeline (:func:`uavbridge.step.inner_loop`, :func:`uavbridge.step.advance`)
picks the model in one place, :func:`airframe_of` (``KinematicsConfig.airframe``); the
offline simulator, the RL environment and the SITL's physics fly whatever it returns.

Every model keeps the first four state columns ``[x_north, y_east, heading, speed]`` (heading
= yaw, clockwise from north, in [0, 2π); speed = |horizontal velocity|), so code that reads
positions, yaw or speed is airframe-blind. A model has

* ``width``: state columns; ``cmd_width``: columns of its inner loop's command;
* ``spawn(state4)``: its state from the ``(..., 4)`` rows of :func:`uavbridge.step.spawn_states`;
* ``inner_loop(state, vel, rate, kin, has_rate)``: the flight stack's answer to a velocity
  (+ yaw-rate) setpoint, the command ``step`` flies;
* ``step(state, cmd, kin, lo, hi)``: one Δt, positions clipped to the arena (eq 9);
* ``still(state)``: the state at rest where it is (on the ground, crashed, rebooted);
* ``velocity_ned(state)``, ``yaw_rate(cmd, kin)``: what its telemetry reports;
* ``telemetry_view(state, float32)``: the ``(..., 4)`` state an onboard computer rebuilds from
  LOCAL_POSITION_NED and ATTITUDE (heading = yaw, speed = |(vx, vy)|).

Unicycle (eqs 3-9, :mod:`uavbridge.models.kinematics`): width 4, command [a_c, ω_c].

Multicopter (:class:`uavbridge.config.MulticopterConfig`): width 8, ``[x, y, yaw, speed, vn,
ve, an, ae]``; command ``[vn_sp, ve_sp, yaw_rate]``. Per step, with e = v_sp − v:
a_des = e/τ, its norm capped at min(a_max, sqrt(2 j_max |e|)) (the acceleration a jerk-limited
vehicle can still take back to zero before the error closes), a' = a + clip_norm(a_des − a,
j_max Δt), v' = clip_norm(v + a' Δt, v_max), p' = clip(p + v' Δt) (eq 9); the stored
acceleration is (v' − v)/Δt. The yaw integrates the yaw rate clipped to its limit,
independently of the velocity.
"""

from __future__ import annotations

import numpy as np

from uavbridge.config import MULTICOPTER, UNICYCLE, KinematicsConfig
from uavbridge.models import kinematics as kin_mod
from uavbridge.models.control import mavlink_state_view, setpoint_to_command
from uavbridge.models.kinematics import HEADING, SPEED, TWO_PI, X, Y, wrap_pi

#: multicopter state columns beyond the common four
VN, VE, AN, AE = 4, 5, 6, 7


def clip_norm(vec: np.ndarray, limit: np.ndarray | float) -> np.ndarray:
    """``vec`` (..., 2) scaled down where its norm exceeds ``limit`` (..., or scalar)."""
    n = np.linalg.norm(vec, axis=-1, keepdims=True)
    lim = np.asarray(limit, dtype=float)[..., None] if np.ndim(limit) else float(limit)
    return np.where(n > lim, vec * (lim / np.where(n > 0, n, 1.0)), vec)


class Unicycle:
    """The paper's nonholonomic vehicle: the velocity is along the heading (eq 7)."""

    name = UNICYCLE
    width = 4
    cmd_width = 2

    @staticmethod
    def spawn(state4: np.ndarray) -> np.ndarray:
        return np.asarray(state4, dtype=float)

    @staticmethod
    def inner_loop(state: np.ndarray, vel_ned_m_s: np.ndarray, yaw_rate_rad_s: np.ndarray | None,
                   kin: KinematicsConfig, has_rate: np.ndarray | None = None) -> np.ndarray:
        """[a_c, ω_c]: without a yaw rate (or in rows where ``has_rate`` is False) the heading
        servoes onto the velocity; elsewhere the yaw rate is flown as given."""
        if yaw_rate_rad_s is None or (has_rate is not None and not np.any(has_rate)):
            return setpoint_to_command(state, vel_ned_m_s, kin)
        with_rate = setpoint_to_command(state, vel_ned_m_s, kin, yaw_rate_rad_s)
        if has_rate is None or np.all(has_rate):
            return with_rate
        return np.where(np.asarray(has_rate)[..., None], with_rate, setpoint_to_command(state, vel_ned_m_s, kin))

    @staticmethod
    def step(state: np.ndarray, cmd: np.ndarray, kin: KinematicsConfig, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        return kin_mod.step(state, cmd, kin, lo, hi)

    @staticmethod
    def still(state: np.ndarray) -> np.ndarray:
        return np.asarray(state, dtype=float) * np.array([1.0, 1.0, 1.0, 0.0])

    @staticmethod
    def velocity_ned(state: np.ndarray) -> np.ndarray:
        return kin_mod.velocity_ned(state)

    @staticmethod
    def yaw_rate(cmd: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
        return np.asarray(cmd)[..., 1] * kin.k_omega

    @staticmethod
    def telemetry_view(state: np.ndarray, float32: bool = True) -> np.ndarray:
        return mavlink_state_view(state) if float32 else np.asarray(state, dtype=float)


class Multicopter:
    """A holonomic multicopter: tracks a NED velocity with acceleration and jerk limits and
    yaws independently (module docstring)."""

    name = MULTICOPTER
    width = 8
    cmd_width = 3

    @staticmethod
    def spawn(state4: np.ndarray) -> np.ndarray:
        """At rest (speed 0 in the rows given: the velocity is the unicycle's v along ψ)."""
        state4 = np.asarray(state4, dtype=float)
        out = np.zeros(state4.shape[:-1] + (8,))
        out[..., :4] = state4
        out[..., VN:VE + 1] = kin_mod.velocity_ned(state4)
        return out

    @staticmethod
    def inner_loop(state: np.ndarray, vel_ned_m_s: np.ndarray, yaw_rate_rad_s: np.ndarray | None,
                   kin: KinematicsConfig, has_rate: np.ndarray | None = None) -> np.ndarray:
        """[vn_sp, ve_sp, r]: the velocity setpoint within the speed limit; the yaw rate as
        given (clipped to its limit), or, without one, the heading servoed onto the
        setpoint's direction with the unicycle's gain k_ψ (0 when the setpoint is zero)."""
        mc = kin.multicopter
        state = np.asarray(state, dtype=float)
        vel = clip_norm(np.asarray(vel_ned_m_s, dtype=float), mc.v_max_m_s)
        psi = state[..., HEADING]
        moving = np.linalg.norm(vel, axis=-1) > 1e-6
        servo = np.where(moving, kin.k_heading * wrap_pi(np.arctan2(vel[..., 1], vel[..., 0]) - psi), 0.0)
        if yaw_rate_rad_s is None:
            rate = servo
        else:
            given = np.broadcast_to(np.asarray(yaw_rate_rad_s, dtype=float), psi.shape)
            rate = given if has_rate is None else np.where(np.asarray(has_rate, bool), given, servo)
        rate = np.clip(rate, -mc.yaw_rate_max_rad_s, mc.yaw_rate_max_rad_s)
        return np.concatenate([vel, rate[..., None]], axis=-1)

    @staticmethod
    def step(state: np.ndarray, cmd: np.ndarray, kin: KinematicsConfig, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        mc = kin.multicopter
        dt = kin.dt_s
        state = np.asarray(state, dtype=float)
        cmd = np.asarray(cmd, dtype=float)
        v = state[..., VN:VE + 1]
        a = state[..., AN:AE + 1]
        err = clip_norm(cmd[..., :2], mc.v_max_m_s) - v
        cap = np.minimum(mc.acc_max_m_s2, np.sqrt(2.0 * mc.jerk_max_m_s3 * np.linalg.norm(err, axis=-1)))
        a_des = clip_norm(err / mc.tau_s, cap)
        a_new = clip_norm(a + clip_norm(a_des - a, mc.jerk_max_m_s3 * dt), mc.acc_max_m_s2)
        v_new = clip_norm(v + a_new * dt, mc.v_max_m_s)
        rate = np.clip(cmd[..., 2], -mc.yaw_rate_max_rad_s, mc.yaw_rate_max_rad_s)
        lo = np.asarray(lo, dtype=float)
        hi = np.asarray(hi, dtype=float)
        out = np.empty(np.broadcast_shapes(state.shape, cmd.shape[:-1] + (8,)), dtype=float)
        out[..., X] = np.clip(state[..., X] + v_new[..., 0] * dt, lo[..., 0], hi[..., 0])
        out[..., Y] = np.clip(state[..., Y] + v_new[..., 1] * dt, lo[..., 1], hi[..., 1])
        out[..., HEADING] = np.mod(state[..., HEADING] + rate * dt, TWO_PI)
        out[..., SPEED] = np.linalg.norm(v_new, axis=-1)
        out[..., VN:VE + 1] = v_new
        out[..., AN:AE + 1] = (v_new - v) / dt
        return out

    @staticmethod
    def still(state: np.ndarray) -> np.ndarray:
        out = np.array(state, dtype=float)
        out[..., SPEED:] = 0.0
        return out

    @staticmethod
    def velocity_ned(state: np.ndarray) -> np.ndarray:
        return np.asarray(state, dtype=float)[..., VN:VE + 1]

    @staticmethod
    def yaw_rate(cmd: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
        mc = kin.multicopter
        return np.clip(np.asarray(cmd)[..., 2], -mc.yaw_rate_max_rad_s, mc.yaw_rate_max_rad_s)

    @staticmethod
    def telemetry_view(state: np.ndarray, float32: bool = True) -> np.ndarray:
        """(..., 4): x, y, heading = yaw, speed = |(vn, ve)|, as the telemetry carries them."""
        state = np.asarray(state, dtype=float)
        out = np.empty(state.shape[:-1] + (4,))
        vel = state[..., VN:VE + 1]
        if float32:
            f32 = np.float32
            out[..., X] = state[..., X].astype(f32)
            out[..., Y] = state[..., Y].astype(f32)
            out[..., HEADING] = np.mod(wrap_pi(state[..., HEADING]).astype(f32).astype(float), TWO_PI)
            vel = vel.astype(f32).astype(float)
        else:
            out[..., :3] = state[..., :3]
        out[..., SPEED] = np.hypot(vel[..., 0], vel[..., 1])
        return out


def lead_setpoint(vel_next: np.ndarray, vel_now: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
    """Onboard (CHOICE, docs/models.md "Airframes"): the velocity setpoint (..., 2) under which
    a multicopter's first-order velocity loop (τ) starts with the acceleration the unicycle
    command asks for, (vel_next − vel_now)/Δt: vel_now + (vel_next − vel_now)·τ/Δt. Without
    it the vehicle gets Δt/τ (0.18) of every commanded acceleration. ``vel_now``: the
    telemetry's velocity (LOCAL_POSITION_NED vx, vy)."""
    vel_now = np.asarray(vel_now, dtype=float)
    return vel_now + (np.asarray(vel_next, dtype=float) - vel_now) * (kin.multicopter.tau_s / kin.dt_s)


_MODELS = {UNICYCLE: Unicycle, MULTICOPTER: Multicopter}


def airframe_of(kin: KinematicsConfig) -> type[Unicycle] | type[Multicopter]:
    """The airframe model ``kin.airframe`` names: the one place the pipeline picks it."""
    return _MODELS[kin.airframe]


__all__ = ["Unicycle", "Multicopter", "airframe_of", "clip_norm", "lead_setpoint", "VN", "VE", "AN", "AE"]
