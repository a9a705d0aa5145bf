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

import math

import numpy as np

from uavbridge.config import UINT16_MAX, SensorConfig
from uavbridge.models.kinematics import polar as _polar
from uavbridge.models.world import SQUARE, World, surface_distance


_INT64_MAX = int(np.iinfo(np.int64).max)


def _roll1(a: np.ndarray, shift: int) -> np.ndarray:
    """np.roll(a, shift, axis=-1) for shift ±1 (the same array, without np.roll's generic
    index bookkeeping)."""
    if shift == 1:
        return np.concatenate((a[..., -1:], a[..., :-1]), axis=-1)
    return np.concatenate((a[..., 1:], a[..., :1]), axis=-1)


def perceived_prefix(mask: np.ndarray) -> int:
    """1 + the last index along the last axis of ``mask`` (..., K) that is True in some row
    (0: none): perception's points fill a prefix of K, the rest of an array of points is
    padding a computation per point may skip."""
    cols = mask.reshape(-1, mask.shape[-1]).any(axis=0)
    k = cols.shape[0] - int(cols[::-1].argmax())  # the last True (argmax: the first of the reversed)
    return k if cols[k - 1] else 0


def sector_bearings_rad(sensor: SensorConfig) -> np.ndarray:
    """(72,) centre bearing of each sector, rad, clockwise from north."""
    return np.deg2rad(np.arange(sensor.sectors) * sensor.increment_deg)


def _ray_hits_pairs(q: np.ndarray, h: np.ndarray, is_sq: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Distance along each ray to one obstacle's surface, per (vehicle, obstacle) pair.

    q (P, 2) vehicle − obstacle centre, h (P,) radius / half side, is_sq (P,) bool,
    angles (R,). Returns (P, R), inf where the ray misses (t = 0 from inside).
    """
    ux, uy, slab_x, slab_y = _rays(angles)
    t = np.empty((q.shape[0], angles.shape[0]))
    ci = np.flatnonzero(~is_sq)
    if ci.size:  # circle: |q + t u|^2 = h^2
        qx, qy, hc = q[ci, 0:1], q[ci, 1:2], h[ci, None]
        b = qx * ux + qy * uy
        cc = qx * qx + qy * qy - hc * hc
        disc = b * b - cc
        t_c = -b - np.sqrt(np.maximum(disc, 0.0))
        t[ci] = np.where(cc <= 0, 0.0, np.where((disc >= 0) & (t_c >= 0), t_c, np.inf))
    si = np.flatnonzero(is_sq)
    if si.size:  # square: slab method on the box [-h, h]^2 in the obstacle's frame
        qx, qy, hs = q[si, 0:1], q[si, 1:2], h[si, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            lo_x, hi_x = _slab(qx, hs, *slab_x)
            lo_y, hi_y = _slab(qy, hs, *slab_y)
        t_in = np.maximum(np.maximum(lo_x, lo_y), 0.0)
        t_out = np.minimum(hi_x, hi_y)
        t[si] = np.where(t_out >= t_in, t_in, np.inf)
    return t


#: the rays' directions and slab inverses per angles array (they depend on nothing else)
_RAYS: dict[tuple, tuple] = {}


def _rays(angles: np.ndarray) -> tuple:
    """(cos, sin, (parallel, 1/cos), (parallel, 1/sin)) of the rays ``angles`` (R,);
    ``parallel`` is None when no ray is parallel to that axis (u_a == 0)."""
    key = (angles.shape, angles.dtype.str, angles.tobytes())
    rays = _RAYS.get(key)
    if rays is None:
        ux, uy = np.cos(angles), np.sin(angles)
        rays = (ux, uy, _slab_inverse(ux), _slab_inverse(uy))
        if len(_RAYS) < 64:
            _RAYS[key] = rays
    return rays


def _slab_inverse(ua: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
    par = ua == 0  # a ray parallel to the slab
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(par, np.inf, 1.0 / np.where(par, 1.0, ua))
    return (par if par.any() else None), inv


def _slab(qa: np.ndarray, h: np.ndarray, par: np.ndarray | None, inv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry/exit ray parameters of one slab |q_a + t u_a| <= h: (P, 1) x (R,) -> (P, R);
    ``par``/``inv`` of :func:`_slab_inverse` (called with floating-point errors ignored)."""
    t1, t2 = (-h - qa) * inv, (h - qa) * inv
    lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
    if par is not None:  # a ray parallel to the slab: inside it -> (-inf, inf), outside -> empty
        inside = np.abs(qa) <= h
        lo = np.where(par, np.where(inside, -np.inf, np.inf), lo)
        hi = np.where(par, np.where(inside, np.inf, -np.inf), hi)
    return lo, hi


def scan_m(points_m: np.ndarray, world: World, sensor: SensorConfig) -> np.ndarray:
    """(B, V, 72) exact per-sector minimum distance in metres (inf when beyond R_sense)."""
    dist, normal = surface_distance(points_m, world)
    return scan_m_from_surface(points_m, world, sensor, dist, normal)


def scan_m_from_surface(points_m: np.ndarray, world: World, sensor: SensorConfig,
                        dist_m: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """:func:`scan_m` given ``surface_distance(points_m, world)`` (a caller that needs it
    anyway, like the simulator, computes it once per step).

    Only (vehicle, obstacle) pairs whose surface lies within R_sense can return anything
    (a ray's hit is never nearer than the surface distance), so the rays are cast on those
    pairs alone and reduced per vehicle; far obstacles cost one comparison.
    """
    bsz, nv = points_m.shape[:2]
    ns = sensor.sectors
    m = world.centers_m.shape[1]
    out = np.full((bsz * nv, ns), np.inf)
    if m == 0:
        return out.reshape(bsz, nv, ns)
    d_flat = dist_m.reshape(bsz * nv, m)
    n_idx, m_idx = np.nonzero(d_flat <= sensor.range_m + 1e-6)  # padding is +inf: never near
    if n_idx.size:
        b_idx = n_idx // nv
        q = points_m.reshape(bsz * nv, 2)[n_idx] - world.centers_m[b_idx, m_idx]
        inc = np.deg2rad(sensor.increment_deg)
        edges = (np.arange(ns) - 0.5) * inc  # edge k is the lower edge of sector k
        edge_t = _ray_hits_pairs(q, world.half_m[b_idx, m_idx], world.kind[b_idx, m_idx] == SQUARE, edges)
        best = np.minimum(edge_t, _roll1(edge_t, -1))  # (P, 72): both edges of sector k
        d = d_flat[n_idx, m_idx]
        nrm = normal.reshape(bsz * nv, m, 2)[n_idx, m_idx]
        bearing = np.arctan2(-nrm[:, 1], -nrm[:, 0])  # vehicle -> nearest point
        sector = np.round(bearing / inc).astype(np.int64) % ns
        p = np.arange(n_idx.size)
        best[p, sector] = np.minimum(best[p, sector], np.maximum(d, 0.0))
        starts = np.flatnonzero(np.concatenate(([True], n_idx[1:] != n_idx[:-1])))
        out[n_idx[starts]] = np.minimum.reduceat(best, starts, axis=0)
        out[n_idx[d <= 0.0]] = 0.0  # inside an obstacle: every sector reads 0
    out = np.where(out <= sensor.range_m, out, np.inf)
    return out.reshape(bsz, nv, ns)


def scan_cm(points_m: np.ndarray, world: World, sensor: SensorConfig) -> np.ndarray:
    """(B, V, 72) uint16 OBSTACLE_DISTANCE distances: cm (floored), UINT16_MAX = no return."""
    return distances_to_cm(scan_m(points_m, world, sensor))


def distances_to_cm(dist_m: np.ndarray) -> np.ndarray:
    """Metres (inf = no return) -> OBSTACLE_DISTANCE uint16: cm floored, UINT16_MAX = no return."""
    finite = np.isfinite(dist_m)
    cm = np.where(finite, np.floor(np.where(finite, dist_m, 0.0) * 100.0), UINT16_MAX)
    return cm.astype(np.uint16)


def max_runs(sensor: SensorConfig) -> int:
    """Most contiguous runs of returns a scan can hold (alternating sectors)."""
    return sensor.sectors // 2


def _run_labels(valid: np.ndarray) -> np.ndarray:
    """(..., 72) the run (0-based, in bearing order of its first sector) each sector with a
    return belongs to; runs wrap around north (other sectors: meaningless)."""
    start = valid & ~_roll1(valid, 1)
    label = start.cumsum(axis=-1) - 1
    last = label[..., -1:]
    label = np.where(label < 0, last, label)  # sectors before the first start: wrapped run
    return np.where(valid.all(axis=-1, keepdims=True), 0, label)


def sector_runs(scan_distances_cm: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """(..., 72) the index of each sector's run among :func:`perceive`'s points (0 where the
    sector has no return)."""
    valid = np.asarray(scan_distances_cm).astype(np.int64) <= sensor.max_distance_cm
    return np.where(valid, _run_labels(valid), 0)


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
    label = _run_labels(valid)
    big = _INT64_MAX
    key = cm * 128 + np.arange(ns)  # nearest first, then lowest sector
    lead = cm.shape[:-1]
    rows = math.prod(lead)
    slot = (np.arange(rows).reshape(lead + (1,)) * k + label)[valid]
    per_run = np.full(rows * k, big)
    np.minimum.at(per_run, slot, key[valid])
    per_run = per_run.reshape(lead + (k,))
    mask = per_run < big
    sec = np.where(mask, per_run % 128, 0)
    d_m = np.where(mask, (per_run // 128) / 100.0, 0.0)
    ang = sec * np.deg2rad(sensor.increment_deg)
    return _polar(d_m, ang), mask


def local_minima(scan_distances_cm: np.ndarray, sensor: SensorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Scan -> one point per local minimum of the range profile: every sector with a return
    nearer than the sector before it and no farther than the one after it (a sector without
    a return is infinitely far; bearings wrap around north; a ring of returns at one
    distance has sector 0). rel_m (..., K, 2), mask (..., K),
    K = :func:`max_runs` (two adjacent sectors are never both minima), nearest first. Each
    run's nearest point is one of them; so is the nearest point of every convex obstacle in
    front of another (a mover passing a wall), which :func:`perceive` merges into one run."""
    cm = np.asarray(scan_distances_cm).astype(np.int64)
    if cm.shape[-1] != sensor.sectors:
        raise ValueError(f"scan has {cm.shape[-1]} sectors, expected {sensor.sectors}")
    valid = cm <= sensor.max_distance_cm
    far = _INT64_MAX // 4
    d = np.where(valid, cm, far)
    lm = valid & (d < _roll1(d, 1)) & (d <= _roll1(d, -1))
    flat = valid.any(axis=-1) & ~lm.any(axis=-1)  # a ring at one distance: its first sector
    lm[..., 0] |= flat
    order = np.argsort(np.where(lm, d, far), axis=-1, kind="stable")[..., :max_runs(sensor)]
    mask = np.take_along_axis(lm, order, axis=-1)
    d_m = np.where(mask, np.take_along_axis(d, order, axis=-1) / 100.0, 0.0)
    ang = sector_bearings_rad(sensor)[order]
    return _polar(d_m, ang), mask


def point_sectors(rel_m: np.ndarray, sensor: SensorConfig) -> np.ndarray:
    """(..., K) the sector index of each point (..., K, 2) along its bearing."""
    inc = np.deg2rad(sensor.increment_deg)
    first = sector_bearings_rad(sensor)[0]
    return np.round(np.mod(np.arctan2(rel_m[..., 1], rel_m[..., 0]) - first, 2 * np.pi) / inc).astype(np.int64) \
        % sensor.sectors


def nearest_minimum(scan_distances_cm: np.ndarray, rel_m: np.ndarray, mask: np.ndarray,
                    sensor: SensorConfig) -> np.ndarray:
    """(..., 72) for each sector, the index among the :func:`local_minima` points rel_m /
    mask (..., K) of the one nearest in bearing within the sector's run (0 where the sector
    has no return or its run none)."""
    runs = sector_runs(scan_distances_cm, sensor)
    mask = np.asarray(mask, bool)
    if mask.shape == rel_m.shape[:-1]:  # points past the last perceived one never win the argmin below
        k = max(perceived_prefix(mask), 1)
        rel_m, mask = rel_m[..., :k, :], mask[..., :k]
    at = point_sectors(rel_m, sensor)  # (..., K)
    run_of = np.take_along_axis(runs, at, axis=-1)
    ns = sensor.sectors
    gap = np.abs(np.arange(ns)[:, None] - at[..., None, :])
    gap = np.minimum(gap, ns - gap)  # (..., 72, K)
    same = (runs[..., :, None] == run_of[..., None, :]) & mask[..., None, :]
    return np.argmin(np.where(same, gap, ns + 1), axis=-1)


def sector_points(scan_distances_cm: np.ndarray, sensor: SensorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Scan -> one point per sector with a return (no merging into runs): rel_m (..., 72, 2),
    the NED offset of each sector's return along its bearing, and mask (..., 72) bool."""
    cm = np.asarray(scan_distances_cm).astype(np.int64)
    if cm.shape[-1] != sensor.sectors:
        raise ValueError(f"scan has {cm.shape[-1]} sectors, expected {sensor.sectors}")
    mask = cm <= sensor.max_distance_cm
    d_m = np.where(mask, cm / 100.0, 0.0)
    ang = sector_bearings_rad(sensor)
    return _polar(d_m, ang), mask


def nearest_obstacle(rel_m: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Nearest perceived point: (rel (..., 2), distance (...)); distance inf when none."""
    d = np.where(mask, np.linalg.norm(rel_m, axis=-1), np.inf)
    i = np.argmin(d, axis=-1)
    rel = np.take_along_axis(rel_m, i[..., None, None], axis=-2)[..., 0, :]
    dmin = np.take_along_axis(d, i[..., None], axis=-1)[..., 0]
    rel = np.where(np.isfinite(dmin)[..., None], rel, 0.0)
    return rel, dmin
