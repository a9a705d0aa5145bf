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

Onboard (what each vehicle's computer runs, :mod:`uavbridge.step`): a model also realises the
controllers' intent as its own command, in the pipeline's command stage, so the unicycle's
path is the paper's and a multicopter's is holonomic:

* ``velocity_command(view, v_des, kin)``: the leader's (its field's desired velocity);
* ``accel_command(view, u, cmd, kin, v_cap)``: a follower's (its law's acceleration u;
  ``cmd`` is the consensus module's unicycle split of it);
* ``hold_command(view, kin)``: a zero-velocity hold;
* ``command_setpoint(view, cmd, kin, vel, yaw)``: the velocity + yaw-rate setpoint that
  flies it (:func:`uavbridge.step.crossing`).

The unicycle's command is [a_c, ω_c] (control.setpoint_to_command / command_to_setpoint,
consensus.accel_to_command). A multicopter's (CHOICE, docs/models.md "Airframes") is its NED
acceleration [a_n, a_e], |a| ≤ a_max, sent as the setpoint v + a·τ (its velocity loop then
flies a, within the jerk ramp); its onboard heading is its course (:func:`course_heading`).
"""

from __future__ import annotations

import numpy as np

from uavbridge.config import MULTICOPTER, UNICYCLE, KinematicsConfig
from uavbridge.models import kinematics as kin_mod
from uavbridge.models.control import command_to_setpoint, mavlink_state_view, setpoint_to_command
from uavbridge.models.kinematics import HEADING, SPEED, TWO_PI, X, Y, norm, wrap_pi

#: multicopter state columns beyond the common four
VN, VE, AN, AE = 4, 5, 6, 7


def clip_norm(vec: np.ndarray, limit: np.ndarray | float) -> np.ndarray:
    """``vec`` (..., 2) scaled down where its norm exceeds ``limit`` (..., or scalar)."""
    n = norm(vec, keepdims=True)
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

    # -- onboard: the command the controllers realise (module docstring, "Onboard") --------
    @staticmethod
    def velocity_command(view: np.ndarray, v_des: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
        """[a_c, ω_c] that track a desired NED velocity (the leader's field, a hold)."""
        return setpoint_to_command(view, v_des, kin)

    @staticmethod
    def hold_command(view: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
        """The command of a zero-velocity, zero-yaw-rate hold: brake, keep the heading."""
        return setpoint_to_command(view, np.zeros(np.shape(view)[:-1] + (2,)), kin, np.zeros(np.shape(view)[:-1]))

    @staticmethod
    def accel_command(view: np.ndarray, u: np.ndarray, cmd: np.ndarray, kin: KinematicsConfig,
                      v_cap_m_s: float) -> np.ndarray:
        """A follower's command for its acceleration ``u``: the consensus module's exact
        unicycle split ``cmd`` (:func:`uavbridge.models.consensus.accel_to_command`), as is."""
        return cmd

    @staticmethod
    def command_setpoint(view: np.ndarray, cmd: np.ndarray, kin: KinematicsConfig,
                         vel_ned_m_s: np.ndarray | None = None,
                         yaw_rad: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The velocity + yaw-rate setpoint whose tracking reproduces ``cmd`` exactly."""
        return command_to_setpoint(view, cmd, kin)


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
        moving = norm(vel) > 1e-6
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
        cap = np.minimum(mc.acc_max_m_s2, np.sqrt(2.0 * mc.jerk_max_m_s3 * norm(err)))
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
        out[..., SPEED] = norm(v_new)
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
        """(..., 4): x, y, heading = the course (:func:`course_heading` of the velocity and
        the yaw), speed = |(vn, ve)|, as the telemetry carries them: the view's
        ``velocity_ned`` is the vehicle's velocity."""
        state = np.asarray(state, dtype=float)
        out = np.empty(state.shape[:-1] + (4,))
        vel = state[..., VN:VE + 1]
        if float32:
            f32 = np.float32
            out[..., X] = state[..., X].astype(f32)
            out[..., Y] = state[..., Y].astype(f32)
            yaw = np.mod(wrap_pi(state[..., HEADING]).astype(f32).astype(float), TWO_PI)
            vel = vel.astype(f32).astype(float)
        else:
            out[..., :2] = state[..., :2]
            yaw = state[..., HEADING]
        out[..., HEADING] = course_heading(yaw, vel)
        out[..., SPEED] = np.hypot(vel[..., 0], vel[..., 1])
        return out

    # -- onboard (CHOICE, docs/models.md "Airframes"): the command is the NED acceleration --
    @staticmethod
    def velocity_command(view: np.ndarray, v_des: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
        """[a_n, a_e] toward a desired NED velocity: e = clip_norm(v_des, v_max) − v,
        a = e/Δt (reach it this step when the envelope allows) with |a| ≤ a_max and
        |a| ≤ jΔt (√(1/4 + 2|e|/(jΔt²)) − 1/2), j = j_max: the most a vehicle that sheds
        jΔt of acceleration per step can fly and still be back at 0 when the error closes,
        a²/(2j) + aΔt/2 ≤ |e| (no overshoot)."""
        mc = kin.multicopter
        err = clip_norm(np.asarray(v_des, dtype=float), mc.v_max_m_s) - kin_mod.velocity_ned(view)
        step_j = mc.jerk_max_m_s3 * kin.dt_s
        ramp = step_j * (np.sqrt(0.25 + 2.0 * norm(err) / (step_j * kin.dt_s)) - 0.5)
        return clip_norm(err / kin.dt_s, np.minimum(mc.acc_max_m_s2, ramp))

    @staticmethod
    def hold_command(view: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
        """The command of a hold: toward zero velocity (:meth:`velocity_command`)."""
        return Multicopter.velocity_command(view, np.zeros(np.shape(view)[:-1] + (2,)), kin)

    @staticmethod
    def accel_command(view: np.ndarray, u: np.ndarray, cmd: np.ndarray, kin: KinematicsConfig,
                      v_cap_m_s: float) -> np.ndarray:
        """A follower's acceleration ``u`` itself, within a_max, never speeding up past
        ``v_cap_m_s`` (the unicycle split ``cmd`` is not needed: the vehicle is holonomic)."""
        v = kin_mod.velocity_ned(view)
        a = clip_norm(np.asarray(u, dtype=float), kin.multicopter.acc_max_m_s2)
        v_next = clip_norm(v + a * kin.dt_s, np.maximum(v_cap_m_s, norm(v)))
        return (v_next - v) / kin.dt_s

    @staticmethod
    def command_setpoint(view: np.ndarray, cmd: np.ndarray, kin: KinematicsConfig,
                         vel_ned_m_s: np.ndarray | None = None,
                         yaw_rad: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The velocity setpoint under which the first-order velocity loop (τ) flies the
        commanded acceleration: v + a·τ (its error over τ is a; within a_max the inner
        loop's jerk cap never binds), v the telemetry's velocity ``vel_ned_m_s`` (None: the
        view's). Yaw rate: the yaw ``yaw_rad`` (ATTITUDE) servoed onto the next velocity's
        direction with k_ψ, within the yaw-rate limit (0 without a yaw or a velocity)."""
        mc = kin.multicopter
        v = kin_mod.velocity_ned(view) if vel_ned_m_s is None else np.asarray(vel_ned_m_s, dtype=float)
        a = clip_norm(np.asarray(cmd, dtype=float)[..., :2], mc.acc_max_m_s2)
        v_next = v + a * kin.dt_s
        if yaw_rad is None:
            rate = np.zeros(v.shape[:-1])
        else:
            moving = norm(v_next) > 1e-6
            course = np.arctan2(v_next[..., 1], v_next[..., 0])
            rate = np.where(moving, kin.k_heading * wrap_pi(course - np.asarray(yaw_rad, dtype=float)), 0.0)
            rate = np.clip(rate, -mc.yaw_rate_max_rad_s, mc.yaw_rate_max_rad_s)
        return v + a * mc.tau_s, rate


def course_heading(yaw_rad: np.ndarray, vel_ned_m_s: np.ndarray) -> np.ndarray:
    """A multicopter's onboard heading (CHOICE): the course over ground atan2(ve, vn) in
    [0, 2π) where it moves, the yaw where it is at rest. The controllers (the policy's
    observation, the follower law, the safety filter, what the others hear) read a
    vehicle's velocity as its speed along its heading; for a holonomic vehicle that is the
    course, not the yaw."""
    vel = np.asarray(vel_ned_m_s, dtype=float)
    moving = (vel[..., 0] != 0.0) | (vel[..., 1] != 0.0)
    return np.where(moving, np.mod(np.arctan2(vel[..., 1], vel[..., 0]), TWO_PI), np.asarray(yaw_rad, dtype=float))


class AccelEstimate:
    """A vehicle's own acceleration (..., 2) from successive telemetry velocities one control
    step apart (LOCAL_POSITION_NED vx, vy): (v_k − v_{k−1})/Δt. What a multicopter's safety
    filter knows of its jerk ramp (:func:`uavbridge.models.safety.safety_filter`)."""

    def __init__(self) -> None:
        self._prev: np.ndarray | None = None

    def forget(self) -> None:
        """Drop the last velocity (a step skipped, e.g. flown as a hold: the next one is
        not one step after it)."""
        self._prev = None

    def update(self, vel_ned_m_s: np.ndarray, dt_s: float) -> np.ndarray | None:
        """This step's estimate (None on the first velocity, or when the shape changes),
        then remember the velocity."""
        vel = np.array(vel_ned_m_s, dtype=float)
        prev, self._prev = self._prev, vel
        if prev is None or prev.shape != vel.shape:
            return None
        return (vel - prev) / dt_s


_MODELS = {UNICYCLE: Unicycle, MULTICOPTER: Multicopter}


def airframe_of(kin: KinematicsConfig) -> type[Unicycle] | type[Multicopter]:
    """The airframe model ``kin.airframe`` names: the one place the pipeline picks it."""
    return _MODELS[kin.airframe]


__all__ = ["Unicycle", "Multicopter", "AccelEstimate", "airframe_of", "clip_norm", "course_heading", "VN", "VE", "AN", "AE"]
