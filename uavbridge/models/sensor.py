"""Range sensor modelled as MAVLink OBSTACLE_DISTANCE, and onboard perception.

Sector k (k = 0..71) is centred on bearing k·5° clockwise from north (MAV_FRAME_LOCAL_NED,
angle_offset 0, increment 5°) and covers bearings [k·5° − 2.5°, k·5° + 2.5°). Its value is
the *exact* minimum distance to any obstacle surface inside that wedge, in cm (floored),
or UINT16_MAX when nothing lies within R_sense. For convex shapes that minimum is either
the shape's nearest point (when its bearing falls in the wedge) or a hit of one of the two
edge rays, so the sensor casts the 72 edge rays and bins the nearest points: it can never
miss an obstacle whose surface is inside R_sense, whatever its size.
"""

from __future__ import annotations

import numpy as np

from uavbridge.config import UINT16_MAX, SensorConfig
from uavbridge.models.world import SQUARE, World, surface_distance


def sector_bearings_rad(sensor: SensorConfig) -> np.ndarray:
    """(72,) centre bearing of each sector, rad, clockwise from north."""
    return np.deg2rad(np.arange(sensor.sectors) * sensor.increment_deg)


def _ray_hits(points_m: np.ndarray, angles: np.ndarray, world: World) -> np.ndarray:
    """Distance along each ray to the first obstacle surface: (B, V, R); inf if none."""
    u = np.stack([np.cos(angles), np.sin(angles)], axis=-1)  # (R, 2)
    q = points_m[:, :, None, None, :] - world.centers_m[:, None, None, :, :]  # (B,V,1,M,2)
    ux, uy = u[None, None, :, None, 0], u[None, None, :, None, 1]
    qx, qy = q[..., 0], q[..., 1]
    h = world.half_m[:, None, None, :]
    # circle: |q + t u|^2 = h^2
    b = qx * ux + qy * uy
    cc = qx * qx + qy * qy - h * h
    disc = b * b - cc
    sq = np.sqrt(np.maximum(disc, 0.0))
    t_c = -b - sq
    t_c = np.where(cc <= 0, 0.0, np.where((disc >= 0) & (t_c >= 0), t_c, np.inf))
    # square: slab method on the box [-h, h]^2 in the obstacle's frame
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_x = np.where(ux != 0, 1.0 / ux, np.inf)
        inv_y = np.where(uy != 0, 1.0 / uy, np.inf)
        t1x, t2x = (-h - qx) * inv_x, (h - qx) * inv_x
        t1y, t2y = (-h - qy) * inv_y, (h - qy) * inv_y
        # a ray parallel to a slab: inside the slab -> (-inf, inf), outside -> empty
        par_x = ux == 0
        par_y = uy == 0
        in_x = np.abs(qx) <= h
        in_y = np.abs(qy) <= h
        lo_x = np.where(par_x, np.where(in_x, -np.inf, np.inf), np.minimum(t1x, t2x))
        hi_x = np.where(par_x, np.where(in_x, np.inf, -np.inf), np.maximum(t1x, t2x))
        lo_y = np.where(par_y, np.where(in_y, -np.inf, np.inf), np.minimum(t1y, t2y))
        hi_y = np.where(par_y, np.where(in_y, np.inf, -np.inf), np.maximum(t1y, t2y))
    t_in = np.maximum(lo_x, lo_y)
    t_out = np.minimum(hi_x, hi_y)
    t_s = np.where((t_out >= np.maximum(t_in, 0.0)), np.maximum(t_in, 0.0), np.inf)
    is_sq = (world.kind == SQUARE)[:, None, None, :]
    t = np.where(is_sq, t_s, t_c)
    t = np.where(world.mask[:, None, None, :], t, np.inf)
    return np.min(t, axis=-1) if t.shape[-1] else np.full(t.shape[:-1], np.inf)


def scan_m(points_m: np.ndarray, world: World, sensor: SensorConfig) -> np.ndarray:
    """(B, V, 72) exact per-sector minimum distance in metres (inf when beyond R_sense)."""
    bsz, nv = points_m.shape[:2]
    ns = sensor.sectors
    if world.centers_m.shape[1] == 0:
        return np.full((bsz, nv, ns), np.inf)
    inc = np.deg2rad(sensor.increment_deg)
    edges = (np.arange(ns) - 0.5) * inc  # edge k is the lower edge of sector k
    edge_t = _ray_hits(points_m, edges, world)  # (B,V,72)
    dist, normal = surface_distance(points_m, world)  # (B,V,M)
    bearing = np.arctan2(-normal[..., 1], -normal[..., 0])  # vehicle -> nearest point
    sector = np.round(bearing / inc).astype(np.int64) % ns
    onehot = sector[..., None] == np.arange(ns)  # (B,V,M,72)
    binned = np.where(onehot, np.maximum(dist, 0.0)[..., None], np.inf).min(axis=-2)
    best = np.minimum(binned, np.minimum(edge_t, np.roll(edge_t, -1, axis=-1)))
    inside = np.any(dist <= 0.0, axis=-1, keepdims=True)
    best = np.where(inside, 0.0, best)
    return np.where(best <= sensor.range_m, best, np.inf)


def scan_cm(points_m: np.ndarray, world: World, sensor: SensorConfig) -> np.ndarray:
    """(B, V, 72) uint16 OBSTACLE_DISTANCE distances: cm (floored), UINT16_MAX = no return."""
    d = scan_m(points_m, world, sensor)
    cm = np.where(np.isfinite(d), np.floor(np.where(np.isfinite(d), d, 0.0) * 100.0), UINT16_MAX)
    return cm.astype(np.uint16)


def max_runs(sensor: SensorConfig) -> int:
    """Most contiguous runs of returns a scan can hold (alternating sectors)."""
    return sensor.sectors // 2


def perceive(scan_distances_cm: np.ndarray, sensor: SensorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Scan -> obstacle points: for each contiguous run of returns, its nearest point.

    scan_distances_cm: (..., 72) uint16 as in OBSTACLE_DISTANCE (values above
    max_distance_cm, i.e. max+1 or UINT16_MAX, are "no return"). Runs wrap around north.
    Returns rel_m (..., K, 2), the NED offset from the vehicle to each run's nearest
    point, and mask (..., K) bool, K = 36; runs are in bearing order of their first sector.
    """
    cm = np.asarray(scan_distances_cm).astype(np.int64)
    ns = sensor.sectors
    if cm.shape[-1] != ns:
        raise ValueError(f"scan has {cm.shape[-1]} sectors, expected {ns}")
    k = max_runs(sensor)
    valid = cm <= sensor.max_distance_cm
    start = valid & ~np.roll(valid, 1, axis=-1)
    label = np.cumsum(start, axis=-1) - 1
    last = label[..., -1:]
    label = np.where(label < 0, last, label)  # sectors before the first start: wrapped run
    label = np.where(np.all(valid, axis=-1, keepdims=True), 0, label)
    big = np.iinfo(np.int64).max
    key = np.where(valid, cm * 128 + np.arange(ns), big)
    per_run = np.where(label[..., None] == np.arange(k), key[..., None], big).min(axis=-2)
    mask = per_run < big
    sec = np.where(mask, per_run % 128, 0)
    d_m = np.where(mask, (per_run // 128) / 100.0, 0.0)
    ang = sec * np.deg2rad(sensor.increment_deg)
    rel = np.stack([d_m * np.cos(ang), d_m * np.sin(ang)], axis=-1)
    return rel, mask


def nearest_obstacle(rel_m: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest perceived point: (rel (..., 2), distance (...)); distance inf when none."""
    d = np.where(mask, np.linalg.norm(rel_m, axis=-1), np.inf)
    i = np.argmin(d, axis=-1)
    rel = np.take_along_axis(rel_m, i[..., None, None], axis=-2)[..., 0, :]
    dmin = np.take_along_axis(d, i[..., None], axis=-1)[..., 0]
    rel = np.where(np.isfinite(dmin)[..., None], rel, 0.0)
    return rel, dmin
