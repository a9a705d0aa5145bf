"""Obstacle motion estimated on board from successive range scans (eq 10 lets a UAV observe
obstacle velocities; our OBSTACLE_DISTANCE carries distances only).

What a follower needs of a mover is how fast it closes in: the component of its velocity
along the line of sight. For the nearest point of a convex obstacle the line of sight is the
surface normal, so that point only slides along the surface as the vehicle moves and the
range ρ changes by the motion along the normal alone:

    r̂·v_obstacle = dρ/dt + r̂·v_vehicle

Each perceived point (a run's nearest return) is matched to the nearest point of the last
scan, both in the mission frame (own position + offset), within ``gate`` m; its closing
speed is c = max(0, −(ρ − ρ' + r̂·(p − p'))/Δt) with ρ' the matched point's range from the
last own position p' (the own displacement, not the velocity, so a vehicle accelerating
inside the step adds no error); static obstacles give c ≈ 0, unmatched points 0.
"""

from __future__ import annotations

import numpy as np

from uavbridge.models.sensor import perceived_prefix

#: OBSTACLE_DISTANCE's resolution (distances in cm, floored)
RANGE_RESOLUTION_M = 0.01


def closing_speed(rel_m: np.ndarray, mask: np.ndarray, pos_m: np.ndarray, prev_world_m: np.ndarray,
                  prev_mask: np.ndarray, prev_pos_m: np.ndarray, dt_s: float, gate_m: float,
                  cap_m_s: float, bearing_tol_rad: float = 0.0) -> np.ndarray:
    """(..., K) closing speed (m/s, ≥ 0, ≤ ``cap_m_s``) of the perceived points rel_m
    (..., K, 2) / mask (..., K) of vehicles at pos_m (..., 2), given the last scan's points
    in the mission frame prev_world_m (..., K', 2) / prev_mask and the position then.
    A point's bearing is known to ``bearing_tol_rad`` (half a sector), so the own motion's
    share is uncertain by |p − p'|·sin(tol), and both ranges are floored to the cm: that
    much is taken off as noise."""
    out_shape = rel_m.shape[:-1]
    if mask.shape != out_shape or prev_mask.shape != prev_world_m.shape[:-1]:
        return _closing_speed(rel_m, mask, pos_m, prev_world_m, prev_mask, prev_pos_m, dt_s, gate_m, cap_m_s,
                              bearing_tol_rad)
    # Only the points up to the last one perceived in any row can close in (a masked point's
    # speed is 0), and only the last scan's points up to its last perceived one can be
    # matched (a masked one is infinitely far): perception's points are a prefix of K, so
    # the (..., K, K') matching shrinks to (..., k, k'); every kept entry is computed as on
    # the whole arrays, the rest is 0.
    k = perceived_prefix(mask)
    if k == 0:
        return np.zeros(out_shape)
    kp = max(perceived_prefix(prev_mask), 1)  # none perceived: one column, inf, matches nothing as before
    c = _closing_speed(rel_m[..., :k, :], mask[..., :k], pos_m, prev_world_m[..., :kp, :], prev_mask[..., :kp],
                       prev_pos_m, dt_s, gate_m, cap_m_s, bearing_tol_rad)
    if k == out_shape[-1]:
        return c
    out = np.zeros(out_shape)
    out[..., :k] = c
    return out


def _closing_speed(rel_m: np.ndarray, mask: np.ndarray, pos_m: np.ndarray, prev_world_m: np.ndarray,
                   prev_mask: np.ndarray, prev_pos_m: np.ndarray, dt_s: float, gate_m: float,
                   cap_m_s: float, bearing_tol_rad: float) -> np.ndarray:
    """:func:`closing_speed` on whole arrays. The norms over the last axis of 2 are written
    out as np.linalg.norm computes them, sqrt(x·x + y·y), without its temporaries."""
    world = pos_m[..., None, :] + rel_m
    dx = world[..., :, None, 0] - prev_world_m[..., None, :, 0]  # (..., K, K')
    dy = world[..., :, None, 1] - prev_world_m[..., None, :, 1]
    d = np.sqrt(dx * dx + dy * dy)
    d = np.where(prev_mask[..., None, :], d, np.inf)
    j = np.argmin(d, axis=-1)
    ok = mask & (np.take_along_axis(d, j[..., None], -1)[..., 0] <= gate_m)
    prev_pt = np.take_along_axis(prev_world_m, j[..., None].repeat(2, -1), axis=-2)
    rx, ry = rel_m[..., 0], rel_m[..., 1]
    rho = np.sqrt(rx * rx + ry * ry)
    px, py = prev_pt[..., 0] - prev_pos_m[..., None, 0], prev_pt[..., 1] - prev_pos_m[..., None, 1]
    rho_prev = np.sqrt(px * px + py * py)
    r_hat = rel_m / np.where(rho > 1e-9, rho, 1.0)[..., None]
    step = pos_m - prev_pos_m
    own = np.sum(r_hat * step[..., None, :], axis=-1)
    sx, sy = step[..., 0], step[..., 1]
    noise = np.sqrt(sx * sx + sy * sy)[..., None] * np.sin(bearing_tol_rad) + 2 * RANGE_RESOLUTION_M
    c = -(rho - rho_prev + own) / dt_s - noise / dt_s
    return np.where(ok, np.clip(c, 0.0, cap_m_s), 0.0)


class ObstacleMotion:
    """The memory of :func:`closing_speed`: the last scan's points (mission frame) and the
    position they were seen from, for a batch of vehicles (..., K)."""

    def __init__(self) -> None:
        self._prev: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def forget(self) -> None:
        """Drop the last scan: the next one is compared with nothing (a vehicle that skipped
        its law for a step or more, e.g. a follower holding, would otherwise compare scans
        more than Δt apart as if they were one step apart)."""
        self._prev = None

    def update(self, rel_m: np.ndarray, mask: np.ndarray, pos_m: np.ndarray, dt_s: float, gate_m: float,
               cap_m_s: float, bearing_tol_rad: float = 0.0) -> np.ndarray:
        """This scan's closing speeds (zeros on the first scan, or when the shape changes),
        then remember it."""
        prev = self._prev
        if prev is None or prev[0].shape != rel_m.shape:
            c = np.zeros(mask.shape)
        else:
            c = closing_speed(rel_m, mask, pos_m, prev[0], prev[1], prev[2], dt_s, gate_m, cap_m_s, bearing_tol_rad)
        self._prev = (pos_m[..., None, :] + rel_m, np.asarray(mask, bool).copy(), np.asarray(pos_m, float).copy())
        return c


__all__ = ["closing_speed", "ObstacleMotion"]
