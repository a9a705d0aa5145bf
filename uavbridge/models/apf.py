"""Artificial potential field, eq 19 and Table II, with the deflection of eqs 14-16.

Normalisation (CHOICE, docs/models.md): eq 19 is evaluated on ρ̃ = ρ/ρ0 with ρ0 = 50 m
(the warning range), so |F| = η(1/ρ̃ − 1)/ρ̃² for ρ̃ < 1 and 0 beyond. With η in Table
II's 50..300 this gives 92..556 at the 30 m hazard range and reaches the 1000 limit
(applied to the norm of the summed repulsion) a few metres from a surface.
"""

from __future__ import annotations

import numpy as np

from uavbridge.config import ApfConfig
from uavbridge.models.kinematics import norm


def clip_norm(vec: np.ndarray, max_norm: float) -> np.ndarray:
    """Scale (..., 2) vectors down to at most max_norm."""
    n = norm(vec, keepdims=True)
    scale = np.where(n > max_norm, max_norm / np.where(n > 0, n, 1.0), 1.0)
    return vec * scale


def attractive(pos_m: np.ndarray, goal_m: np.ndarray, k_att: np.ndarray | float, apf: ApfConfig) -> np.ndarray:
    """F_att = k_att (goal − p), its norm limited to 800 (Table II)."""
    f = np.asarray(k_att, dtype=float)[..., None] * (np.asarray(goal_m) - np.asarray(pos_m))
    return clip_norm(f, apf.f_att_max)


def repulsive_magnitude(rho_m: np.ndarray, eta: np.ndarray | float, rho0_m: float, rho_floor: float) -> np.ndarray:
    """eq 19 magnitude η(1/ρ̃ − 1)(1/ρ̃²), ρ̃ = max(ρ/ρ0, floor); zero for ρ >= ρ0."""
    rt = np.maximum(np.asarray(rho_m, dtype=float) / rho0_m, rho_floor)
    mag = np.asarray(eta, dtype=float) * (1.0 / rt - 1.0) / (rt * rt)
    return np.where(np.asarray(rho_m) < rho0_m, mag, 0.0)


def deflection_angle(a3: np.ndarray, a4: np.ndarray) -> np.ndarray:
    """θ from δ_dir = (ã3, ã4) (eqs 14-16): θ = atan2(ã4, 1 + ã3) ∈ [−π/2, π/2].

    CHOICE: the literal θ = atan2(ã4, ã3) is undefined at δ = 0 (where a fresh tanh actor
    sits) and flips the field by π across it. The half-angle form equals half of δ's polar
    angle on the unit circle, is smooth on the action box except its corner (−1, 0)
    (θ := 0 there), gives θ = 0 at δ = 0, and never turns repulsion toward the obstacle.
    """
    a3 = np.asarray(a3, dtype=float)
    a4 = np.asarray(a4, dtype=float)
    c = 1.0 + a3
    corner = (np.abs(c) < 1e-12) & (np.abs(a4) < 1e-12)
    return np.where(corner, 0.0, np.arctan2(a4, np.where(corner, 1.0, c)))


def rotate(vec: np.ndarray, theta: np.ndarray | float) -> np.ndarray:
    """R(θ)·v for (..., 2) NED vectors; positive θ turns north toward east (clockwise)."""
    th = np.asarray(theta, dtype=float)
    c, s = np.cos(th), np.sin(th)
    x, y = vec[..., 0], vec[..., 1]
    out = np.empty(np.broadcast_shapes(np.shape(c), x.shape) + (2,))
    out[..., 0] = c * x - s * y
    out[..., 1] = s * x + c * y
    return out


def repulsive(
    rel_m: np.ndarray,
    mask: np.ndarray,
    k_rep: np.ndarray | float,
    theta: np.ndarray | float,
    apf: ApfConfig,
) -> np.ndarray:
    """Summed eq-19 repulsion from perceived obstacle points, deflected by R(θ).

    rel_m (..., K, 2): offsets vehicle → obstacle point (ρ = its norm, n = −rel/ρ);
    mask (..., K). Returns (..., 2), norm limited to 1000 (Table II). R(θ) is linear, so
    deflecting each radial direction equals deflecting the sum.
    """
    rho = norm(rel_m)
    safe = np.where(rho > 1e-9, rho, 1.0)
    n = -rel_m / safe[..., None]
    eta = np.asarray(k_rep, dtype=float)[..., None]
    mag = repulsive_magnitude(rho, eta, apf.rho0_m, apf.rho_floor)
    mag = np.where(mask & (rho > 1e-9), mag, 0.0)
    f = (mag[..., None] * n).sum(axis=-2)
    return rotate(clip_norm(f, apf.f_rep_max), theta)


def tangent_side(f_rep: np.ndarray, f_att: np.ndarray) -> np.ndarray:
    """+1 or −1: the side of the repulsion the attraction leans to (+1 when collinear)."""
    side = np.sign(-f_rep[..., 1] * f_att[..., 0] + f_rep[..., 0] * f_att[..., 1])  # perp(f_rep)·f_att
    return np.where(side == 0, 1.0, side)


def tangential(f_rep: np.ndarray, side: np.ndarray) -> np.ndarray:
    """Unit vector perpendicular to the repulsion, R(side·π/2)·F̂_rep. Used by apf-escape."""
    perp = np.stack([-f_rep[..., 1], f_rep[..., 0]], axis=-1)
    t = perp * np.asarray(side, dtype=float)[..., None]
    n = norm(t, keepdims=True)
    return np.where(n > 1e-9, t / np.where(n > 1e-9, n, 1.0), 0.0)


def escape_vortex(fire: np.ndarray, f_rep: np.ndarray, f_att: np.ndarray, hold: np.ndarray, side: np.ndarray,
                  hold_steps: int, gain: float, floor: float,
                  flip: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of the apf-escape latch, the leader's (``EscapeController``) and every
    follower's (``consensus.FollowerEscape``): where ``fire`` (...,) (stuck, and not already
    escaping) the turning side is latched — the side of the repulsion the attraction leans
    to (:func:`tangent_side`), or the other side than the last one where ``flip`` — and
    ``hold_steps`` start counting down; while the count runs and something repels, the
    vortex is the tangential (gain·|F_rep| + floor)·R(side·π/2)·F̂_rep. Returns (the vortex
    (..., 2), the hold count, the side)."""
    lean = tangent_side(f_rep, f_att)
    if flip is not None:
        lean = np.where(flip, -side, lean)
    side = np.where(fire, lean, side)
    hold = np.where(fire, hold_steps, np.maximum(hold - 1, 0))
    rep_n = norm(f_rep)
    active = (hold > 0) & (rep_n > 0)
    mag = gain * rep_n + floor
    return np.where(active[..., None], tangential(f_rep, side) * mag[..., None], 0.0), hold, side


def wall_normal(rel_m: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit vector (..., 2) away from the perceived points, 1/ρ²-weighted; 0 where none,
    the nearest point's distance (...,); inf where none) from offsets rel_m (..., K, 2)."""
    rho = norm(rel_m)
    ok = mask & (rho > 1e-9)
    safe = np.where(ok, rho, 1.0)
    away = -np.sum(np.where(ok[..., None], rel_m / (safe ** 3)[..., None], 0.0), axis=-2)
    n = norm(away, keepdims=True)
    unit = np.where(n > 1e-12, away / np.where(n > 1e-12, n, 1.0), 0.0)
    return unit, np.min(np.where(ok, rho, np.inf), axis=-1, initial=np.inf)


def wall_follow(normal: np.ndarray, dist_m: np.ndarray, side: np.ndarray, standoff_m: float,
                gain: float) -> np.ndarray:
    """Unit direction (..., 2) of a wall-follower (bug-like): along the wall, the tangent
    R(side·π/2)·n̂ of the unit normal n̂ pointing away from it (side +1: the wall on the
    right, NED), bent toward the wall where farther than ``standoff_m`` and away where nearer,
    by gain × the relative distance error (clipped to ±1). 0 where the normal is 0."""
    t = rotate(normal, np.asarray(side, dtype=float) * (np.pi / 2))
    err = np.clip((np.asarray(dist_m, dtype=float) - standoff_m) / standoff_m, -1.0, 1.0)
    err = np.where(np.isfinite(err), err, 0.0)
    u = t - gain * err[..., None] * normal
    n = norm(u, keepdims=True)
    return np.where(n > 1e-9, u / np.where(n > 1e-9, n, 1.0), 0.0)
