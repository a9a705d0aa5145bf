"""Unicycle kinematics of the paper, eqs 3-9, in the NED frame.

State rows are ``[x_north_m, y_east_m, heading_rad, speed_m_s]`` (eq 1); commands are
``[a_c_m_s2, omega_c_rad_s]`` (eq 2). Heading is yaw, clockwise from north, in [0, 2π).
All functions take arrays with any leading batch shape ``(..., 4)`` / ``(..., 2)``.
"""

from __future__ import annotations

import numpy as np

from uavbridge.config import KinematicsConfig

X, Y, HEADING, SPEED = 0, 1, 2, 3
TWO_PI = 2.0 * np.pi


def wrap_pi(angle: np.ndarray) -> np.ndarray:
    """Wrap angles to [-π, π)."""
    return (np.asarray(angle) + np.pi) % TWO_PI - np.pi


def clip_command(cmd: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
    """Clip [a_c, ω_c] to the actuator limits: |a_c| <= a_max, |K_ω ω_c| <= Ω_max."""
    out = np.empty_like(cmd, dtype=float)
    out[..., 0] = cmd[..., 0].clip(-kin.a_max_m_s2, kin.a_max_m_s2)  # np.clip's ufunc, without its wrapper
    w_lim = kin.omega_max_rad_s / kin.k_omega
    out[..., 1] = cmd[..., 1].clip(-w_lim, w_lim)
    return out


def step(
    state: np.ndarray,
    cmd: np.ndarray,
    kin: KinematicsConfig,
    arena_min: np.ndarray | tuple[float, float],
    arena_max: np.ndarray | tuple[float, float],
) -> np.ndarray:
    """Advance one Δt; returns a new ``(..., 4)`` state.

    eq 3: v' = clip(v + K_a a_c, v_min, v_max)        (a_c first clipped to ±a_max)
    eq 4: Ω = clip(K_ω ω_c, ±Ω_max)
    eq 5: ψ' = mod(ψ + Ω Δt, 2π)
    eq 6 (NED): x' = x + v' cos ψ' Δt,  y' = y + v' sin ψ' Δt
    eq 9: p' = clip(p', p_min, p_max)
    eq 7 holds by construction: the velocity is always along the heading.
    """
    state = np.asarray(state, dtype=float)
    cmd = np.asarray(cmd, dtype=float)
    a_c = np.clip(cmd[..., 0], -kin.a_max_m_s2, kin.a_max_m_s2)
    v_new = np.clip(state[..., SPEED] + kin.k_a * a_c, kin.v_min_m_s, kin.v_max_m_s)
    omega = np.clip(kin.k_omega * cmd[..., 1], -kin.omega_max_rad_s, kin.omega_max_rad_s)
    psi_new = np.mod(state[..., HEADING] + omega * kin.dt_s, TWO_PI)
    x_new = state[..., X] + v_new * np.cos(psi_new) * kin.dt_s
    y_new = state[..., Y] + v_new * np.sin(psi_new) * kin.dt_s
    lo = np.asarray(arena_min, dtype=float)
    hi = np.asarray(arena_max, dtype=float)
    out = np.empty(np.broadcast_shapes(state.shape, cmd.shape[:-1] + (4,)), dtype=float)
    out[..., X] = np.clip(x_new, lo[..., 0], hi[..., 0])
    out[..., Y] = np.clip(y_new, lo[..., 1], hi[..., 1])
    out[..., HEADING] = psi_new
    out[..., SPEED] = v_new
    return out


def norm(vec: np.ndarray, keepdims: bool = False) -> np.ndarray:
    """np.linalg.norm(vec, axis=-1, keepdims=keepdims) of real vectors (..., n), bit for bit:
    the sqrt of the sum of the squares, without its per-call argument handling (a few µs a
    call, dozens of calls a step on (1, ...) arrays). For 2-vectors the sum is x² + y²
    written out: add.reduce over a last axis of 2 runs its inner loop once per vector (~20 ns
    each, 0.9 ms on an offline batch's (200, 6, 36, 2) points against 35 µs), and adds the
    same two non-negative squares (its +0.0 start, where it uses one, changes nothing)."""
    x = np.asarray(vec)
    if x.dtype.kind != "f":
        x = x.astype(float)
    if x.shape[-1:] != (2,):
        return np.sqrt(np.add.reduce(x * x, axis=-1, keepdims=keepdims))
    a, b = x[..., 0], x[..., 1]
    out = np.sqrt(a * a + b * b)
    return out[..., None] if keepdims else out


def polar(r: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """(..., 2) r·[cos ang, sin ang] (float), the two products written in place (what
    np.stack of them gives, without its per-call cost on small arrays)."""
    shape, shape_a = np.shape(r), np.shape(ang)
    out = np.empty((shape if shape == shape_a else np.broadcast_shapes(shape, shape_a)) + (2,))
    np.multiply(r, np.cos(ang), out=out[..., 0])
    np.multiply(r, np.sin(ang), out=out[..., 1])
    return out


def velocity_ned(state: np.ndarray) -> np.ndarray:
    """(..., 2) NED velocity of the unicycle: v·[cos ψ, sin ψ]."""
    state = np.asarray(state, dtype=float)
    return polar(state[..., SPEED], state[..., HEADING])


def body_velocity(state: np.ndarray) -> np.ndarray:
    """(..., 2) velocity in the body frame (forward, right). Lateral is 0 by eq 7."""
    state = np.asarray(state, dtype=float)
    return np.stack([state[..., SPEED], np.zeros_like(state[..., SPEED])], axis=-1)
