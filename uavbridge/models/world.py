"""Obstacle world: circles, axis-aligned squares, movers bouncing off the arena walls.

A :class:`World` holds a *batch* of B independent worlds (B = 1 for the SITL; B = number
of environments for training and batched evaluation), each padded to M obstacles with
a mask. Circles and squares share one table: ``half_m`` is the radius of a circle or
half the side of a square. Positions are NED metres; the arena of world b spans
x_north in [0, height_b] and y_east in [0, width_b].
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

CIRCLE, SQUARE = 0, 1


@dataclass(frozen=True)
class World:
    """Shapes: centers_m (B, M, 2), half_m (B, M), kind (B, M) int, vel_m_s (B, M, 2),
    mask (B, M) bool, arena_max_m (B, 2) = the north/east upper bounds of the arena (the
    geofence of eq 9), arena_min_m (B, 2) its lower bounds (default 0: an arena [0, X] x [0, Y])."""

    centers_m: np.ndarray
    half_m: np.ndarray
    kind: np.ndarray
    vel_m_s: np.ndarray
    mask: np.ndarray
    arena_max_m: np.ndarray
    arena_min_m: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.arena_min_m is None:
            object.__setattr__(self, "arena_min_m", np.zeros_like(np.asarray(self.arena_max_m, dtype=float)))

    @property
    def batch(self) -> int:
        return self.centers_m.shape[0]

    def take(self, idx: np.ndarray | slice | list[int]) -> "World":
        """Sub-batch of worlds."""
        return World(*(np.asarray(a)[idx] for a in (
            self.centers_m, self.half_m, self.kind, self.vel_m_s, self.mask, self.arena_max_m, self.arena_min_m)))


def empty_world(batch: int, arena_max_m: np.ndarray | tuple[float, float] = (600.0, 600.0),
                arena_min_m: np.ndarray | tuple[float, float] = (0.0, 0.0)) -> World:
    arena = np.broadcast_to(np.asarray(arena_max_m, dtype=float), (batch, 2)).copy()
    lo = np.broadcast_to(np.asarray(arena_min_m, dtype=float), (batch, 2)).copy()
    return World(
        centers_m=np.zeros((batch, 0, 2)), half_m=np.zeros((batch, 0)),
        kind=np.zeros((batch, 0), dtype=np.int8), vel_m_s=np.zeros((batch, 0, 2)),
        mask=np.zeros((batch, 0), dtype=bool), arena_max_m=arena, arena_min_m=lo,
    )


def stack_worlds(worlds: list[World]) -> World:
    """Concatenate worlds along the batch axis, padding obstacles to the largest M."""
    m = max((w.centers_m.shape[1] for w in worlds), default=0)

    def pad(a: np.ndarray, fill: float) -> np.ndarray:
        widths = [(0, 0), (0, m - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
        return np.pad(a, widths, constant_values=fill)

    return World(
        centers_m=np.concatenate([pad(w.centers_m, 0.0) for w in worlds]),
        half_m=np.concatenate([pad(w.half_m, 1.0) for w in worlds]),
        kind=np.concatenate([pad(w.kind, 0) for w in worlds]).astype(np.int8),
        vel_m_s=np.concatenate([pad(w.vel_m_s, 0.0) for w in worlds]),
        mask=np.concatenate([pad(w.mask, False) for w in worlds]).astype(bool),
        arena_max_m=np.concatenate([w.arena_max_m for w in worlds]),
        arena_min_m=np.concatenate([w.arena_min_m for w in worlds]),
    )


def surface_distance(points_m: np.ndarray, world: World) -> tuple[np.ndarray, np.ndarray]:
    """Signed surface distance and outward unit normal from points to every obstacle.

    points_m: (B, V, 2). Returns dist_m (B, V, M) (negative inside, +inf for padding) and
    normal (B, V, M, 2), the unit vector from the obstacle's nearest surface point toward
    the point (eq 19's n_ik).
    """
    qx = points_m[:, :, None, 0] - world.centers_m[:, None, :, 0]  # (B,V,M)
    qy = points_m[:, :, None, 1] - world.centers_m[:, None, :, 1]
    shape = qx.shape
    h = np.broadcast_to(world.half_m[:, None, :], shape)
    is_sq = np.broadcast_to((world.kind == SQUARE)[:, None, :], shape)
    dist, nx, ny = np.empty(shape), np.empty(shape), np.empty(shape)
    # each shape's formula on its own entries only (padding is a unit circle, masked below)
    for sel, fn in ((~is_sq, _circle_sd), (is_sq, _square_sd)):
        if sel.all():
            dist[...], nx[...], ny[...] = fn(qx, qy, h)
        elif sel.any():
            dist[sel], nx[sel], ny[sel] = fn(qx[sel], qy[sel], h[sel])
    dist = np.where(world.mask[:, None, :], dist, np.inf)
    return dist, np.stack([nx, ny], axis=-1)


def _circle_sd(qx: np.ndarray, qy: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed distance and outward normal of circles of radius h at offsets q (centre -> point)."""
    r = np.hypot(qx, qy)
    ok = r > 1e-12
    safe = np.where(ok, r, 1.0)
    return r - h, np.where(ok, qx / safe, 1.0), np.where(ok, qy / safe, 0.0)  # at the centre: north


def _square_sd(qx: np.ndarray, qy: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed distance and outward normal of axis-aligned squares of half side h."""
    ax, ay = np.abs(qx) - h, np.abs(qy) - h
    ox, oy = np.maximum(ax, 0.0), np.maximum(ay, 0.0)
    out = np.hypot(ox, oy)
    outside = out > 0
    d = np.where(outside, out, np.maximum(ax, ay))
    sx, sy = np.where(qx >= 0, 1.0, -1.0), np.where(qy >= 0, 1.0, -1.0)
    safe = np.where(outside, out, 1.0)
    x_major = ax >= ay  # inside: the nearest face is the one of the larger (less negative) axis gap
    nx = np.where(outside, sx * ox / safe, np.where(x_major, sx * 1.0, sx * 0.0))
    ny = np.where(outside, sy * oy / safe, np.where(x_major, sy * 0.0, sy * 1.0))
    return d, nx, ny


def step_obstacles(world: World, dt_s: float) -> World:
    """Move obstacles one Δt; movers bounce (reflect velocity) off the arena walls."""
    c = world.centers_m + world.vel_m_s * dt_s
    v = world.vel_m_s.copy()
    lo = world.half_m[..., None]
    hi = world.arena_max_m[:, None, :] - world.half_m[..., None]
    below, above = c < lo, c > hi
    c = np.where(below, 2 * lo - c, np.where(above, 2 * hi - c, c))
    v = np.where(below | above, -v, v)
    return replace(world, centers_m=c, vel_m_s=v)


def collided(points_m: np.ndarray, world: World, vehicle_radius_m: float) -> np.ndarray:
    """(B, V) bool: a vehicle's disc touches an obstacle (surface distance <= radius)."""
    if world.centers_m.shape[1] == 0:
        return np.zeros(points_m.shape[:2], dtype=bool)
    dist, _ = surface_distance(points_m, world)
    return np.min(dist, axis=-1) <= vehicle_radius_m


def clearance(points_m: np.ndarray, world: World, vehicle_radius_m: float) -> np.ndarray:
    """(B, V) distance from each vehicle's disc to the nearest obstacle surface (inf if none)."""
    if world.centers_m.shape[1] == 0:
        return np.full(points_m.shape[:2], np.inf)
    dist, _ = surface_distance(points_m, world)
    return np.min(dist, axis=-1) - vehicle_radius_m


def out_of_bounds(points_m: np.ndarray, world: World, eps_m: float = 1e-9) -> np.ndarray:
    """(B, V) bool: a vehicle is on the fence of eq 9 (its position was clipped)."""
    lo = world.arena_min_m[:, None, :]
    hi = world.arena_max_m[:, None, :]
    return np.any((points_m <= lo + eps_m) | (points_m >= hi - eps_m), axis=-1)


def vehicle_pair_distance(points_m: np.ndarray) -> np.ndarray:
    """(B, V, V) centre distances between vehicles, +inf on the diagonal."""
    d = np.linalg.norm(points_m[:, :, None, :] - points_m[:, None, :, :], axis=-1)
    v = points_m.shape[1]
    d[:, np.arange(v), np.arange(v)] = np.inf
    return d
