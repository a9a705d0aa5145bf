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

import math

import numpy as np

from uavbridge.config import ConsensusConfig, SensorConfig
from uavbridge.models.sensor import _roll1, nearest_minimum, perceived_prefix, sector_bearings_rad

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


def minima_circles(scan_cm: np.ndarray, rel_m: np.ndarray, mask: np.ndarray, sensor: SensorConfig,
                   cc: ConsensusConfig) -> tuple[np.ndarray, ...]:
    """The anchor (a circle's centre, or a corner) each local range minimum's face gives
    (CHOICE, docs/models.md "Airframes", session 13): (anchor relative to the vehicle
    (..., K, 2), radius (..., K; 0: a corner), ok (..., K), each sector's minimum (..., 72)
    of :func:`sensor.nearest_minimum`) for the minima rel_m / mask (..., K) of the scan
    (..., 72) cm.

    A sector's value is the exact minimum distance inside its wedge; away from a convex
    face's nearest point that minimum lies on the wedge's edge ray nearer the nearest point
    (the neighbour sector that reads nearer), so every sector but a minimum's gives a surface
    point at an exact bearing. The sectors of each minimum (:func:`sensor.nearest_minimum`)
    are fitted with a circle (algebraic least squares, in coordinates centred on the
    minimum's point); ok where at least 3 points fit, the radius is within
    ``cc.track_radius_m``, the points' rms distance from the circle is ≤ ``cc.track_fit_rms_m``
    and the centre lies behind the face (a flat face, a corner, two obstacles in one segment:
    not ok). The faces: :func:`_face`, ``cc.track_face_sectors`` either side, for the
    ``cc.track_fit_minima`` nearest minima. Where no circle fits
    and the faces either side of the minimum are two straight lines (a polygon seen at a
    corner, :func:`_corner`), the anchor is their intersection (radius 0): a point of the
    body too. A single flat face gives no anchor (its motion along itself is not seen)."""
    cm = np.asarray(scan_cm).astype(np.int64)
    valid = cm <= sensor.max_distance_cm
    out_shape = mask.shape
    k = perceived_prefix(mask)
    centre = np.zeros(out_shape + (2,))
    radius = np.zeros(out_shape)
    ok = np.zeros(out_shape, bool)
    seg = nearest_minimum(scan_cm, rel_m, mask, sensor)  # (..., 72)
    if k == 0:
        return centre, radius, ok, seg
    k = min(k, cc.track_fit_minima)  # the nearest minima (perception's are nearest first)
    d = np.where(valid, cm / 100.0, np.inf)
    inc = np.deg2rad(sensor.increment_deg)
    lower = valid & (_roll1(d, 1) < d)  # sector k-1 nearer: the minimum on the lower edge ray
    upper = valid & ~lower & (_roll1(d, -1) < d)
    ang = sector_bearings_rad(sensor) + np.where(lower, -0.5 * inc, np.where(upper, 0.5 * inc, 0.0))
    use = lower | upper
    dd = np.where(use, d, 0.0)
    px, py = dd * np.cos(ang), dd * np.sin(ang)
    rel, msk = rel_m[..., :k, :], mask[..., :k]
    # each minimum's window of sectors, ±track_face_sectors[0] about its own: (..., S, k)
    ns = d.shape[-1]
    span0 = cc.track_face_sectors[0]
    off = np.arange(-span0, span0 + 1)
    m = np.round(np.mod(np.arctan2(rel[..., 1], rel[..., 0]), 2 * np.pi) / inc).astype(np.int64) % ns  # (..., k)
    idx = (m[..., None, :] + off[:, None]) % ns  # (..., S, k)
    lead = d.shape[:-1]

    def at_(a: np.ndarray) -> np.ndarray:
        return np.take_along_axis(a, idx.reshape(lead + (-1,)), axis=-1).reshape(idx.shape)

    face = _face(d, at_, off, cc.track_face_step_share) & (at_(seg) == np.arange(k)) & msk[..., None, :]
    use_w, up_w, lo_w = at_(use), at_(upper), at_(lower)
    x = at_(px) - rel[..., None, :, 0]
    y = at_(py) - rel[..., None, :, 1]
    rho = np.linalg.norm(rel, axis=-1)
    c_rel, r, fit, corner = None, None, None, None
    for span in cc.track_face_sectors:  # the widest face that fits, then its nearer part
        w = (use_w & face & (np.abs(off) <= span)[:, None]).astype(float)
        c_s, r_s, fit_s = _circle(x, y, w, rel, msk, rho, cc.track_radius_m, cc.track_fit_rms_m)
        cor_s, at_s = _corner(x, y, w * up_w, w * lo_w, rho, inc, cc.track_line_rms_m, cc.track_corner_sin)
        if c_rel is None:
            c_rel, r, fit, corner, at = c_s, r_s, fit_s, cor_s, at_s
        else:
            new_fit, new_at = ~fit & fit_s, ~fit & ~at & ~fit_s & at_s
            c_rel = np.where(new_fit[..., None], c_s, c_rel)
            r = np.where(new_fit, r_s, r)
            corner = np.where(new_at[..., None], cor_s, corner)
            fit, at = fit | fit_s, at | new_at
    # a polygon seen at a corner: the faces either side of the minimum are two lines, and
    # their intersection is the corner (a point of the body, as a circle's centre is)
    at &= msk & ~fit
    c_rel = np.where(fit[..., None], c_rel, rel + corner)
    fit |= at
    centre[..., :k, :] = np.where(fit[..., None], c_rel, 0.0)
    radius[..., :k] = np.where(fit & ~at, r, 0.0)
    ok[..., :k] = fit
    return centre, radius, ok, seg


def _circle(x: np.ndarray, y: np.ndarray, w: np.ndarray, rel: np.ndarray, msk: np.ndarray, rho: np.ndarray,
            radius_m: tuple[float, float], max_rms_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The circle (centre relative to the vehicle (..., k, 2), radius, ok (..., k)) through
    the weighted points x, y (..., 72, k) (coordinates centred on each minimum's point
    rel (..., k, 2)): algebraic least squares, ok as :func:`minima_circles` says."""
    z = x * x + y * y
    n = w.sum(axis=-2)
    sx, sy, sz = (np.sum(w * q, axis=-2) for q in (x, y, z))
    sxx, sxy, syy = (np.sum(w * q, axis=-2) for q in (x * x, x * y, y * y))
    sxz, syz = (np.sum(w * q, axis=-2) for q in (x * z, y * z))
    a = np.stack([np.stack([sxx, sxy, sx], -1), np.stack([sxy, syy, sy], -1), np.stack([sx, sy, n], -1)], -2)
    det = np.linalg.det(a)
    fit = msk & (n >= 3) & (np.abs(det) > 1e-9)
    a = np.where(fit[..., None, None], a, np.eye(3))
    sol = np.linalg.solve(a, -np.stack([sxz, syz, sz], -1)[..., None])[..., 0]
    cx, cy = -0.5 * sol[..., 0], -0.5 * sol[..., 1]
    r2 = cx * cx + cy * cy - sol[..., 2]
    r = np.sqrt(np.maximum(r2, 0.0))
    res = np.sqrt((x - cx[..., None, :]) ** 2 + (y - cy[..., None, :]) ** 2) - r[..., None, :]
    rms = np.sqrt(np.sum(w * res * res, axis=-2) / np.maximum(n, 1.0))
    c_rel = rel + np.stack([cx, cy], -1)
    behind = np.abs(np.linalg.norm(c_rel, axis=-1) - (rho + r)) <= 0.1 * r + 0.5
    fit &= (r2 > 0.0) & (r >= radius_m[0]) & (r <= radius_m[1]) & (rms <= max_rms_m) & behind
    return c_rel, r, fit


def _face(d: np.ndarray, at_, off: np.ndarray, step_share: float) -> np.ndarray:
    """(..., S, k) which sectors of each minimum's window (``at_`` gathers a (..., 72) array
    onto the windows; ``off`` (S,) their offsets from the minimum's sector) are its face:
    those the range profile climbs to from the minimum's sector, sector by sector (or keeps
    level: cm floored), without a step down, nor up by more than ``step_share`` of the
    range + 1 m (a convex face's range grows away from its nearest point; a dip is another obstacle's, a
    jump an obstacle's behind it)."""
    fin = np.isfinite(d)
    dz = np.where(fin, d, 0.0)

    def climb(nb: np.ndarray) -> np.ndarray:  # the step into each sector from its neighbour nb
        nb_fin = np.isfinite(nb)
        nbz = np.where(nb_fin, nb, 0.0)
        return fin & nb_fin & (dz >= nbz) & (dz - nbz <= step_share * nbz + 1.0)

    up_ok, dn_ok = at_(climb(_roll1(d, 1))), at_(climb(_roll1(d, -1)))  # from sector s-1 / s+1
    c = int(np.flatnonzero(off == 0)[0])
    face = np.zeros(up_ok.shape, bool)
    face[..., c, :] = True
    for q in range(c + 1, len(off)):  # right of the minimum: every climb m+1..s
        face[..., q, :] = face[..., q - 1, :] & up_ok[..., q, :]
    for q in range(c - 1, -1, -1):  # left of it: every climb s..m-1
        face[..., q, :] = face[..., q + 1, :] & dn_ok[..., q, :]
    return face


def _line(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, ...]:
    """Total least squares line through the weighted points (..., S, k): (count, mean x,
    mean y, direction x, direction y, rms distance from the line) (..., k)."""
    n = w.sum(axis=-2)
    nn = np.maximum(n, 1.0)
    mx, my = np.sum(w * x, axis=-2) / nn, np.sum(w * y, axis=-2) / nn
    dx, dy = x - mx[..., None, :], y - my[..., None, :]
    sxx, sxy, syy = (np.sum(w * q, axis=-2) / nn for q in (dx * dx, dx * dy, dy * dy))
    half = 0.5 * (sxx + syy)
    disc = np.sqrt(np.maximum(0.25 * (sxx - syy) ** 2 + sxy * sxy, 0.0))
    lo = np.maximum(half - disc, 0.0)  # the smaller eigenvalue: the mean squared distance off the line
    th = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # the principal direction
    return n, mx, my, np.cos(th), np.sin(th), np.sqrt(lo)


def _corner(x: np.ndarray, y: np.ndarray, w_left: np.ndarray, w_right: np.ndarray, rho: np.ndarray, inc: float,
            max_rms_m: float, min_sin: float) -> tuple[np.ndarray, np.ndarray]:
    """The intersection (..., k, 2) (coordinates of x, y) of the lines fitted to each
    minimum's points on either side, and where it is a corner (..., k): both sides lines
    (≥ 2 points each, ≥ 5 in all, rms ≤ ``max_rms_m``) at an angle whose sine is at least
    ``min_sin``, meeting within
    a sector's width of the minimum's point."""
    n1, x1, y1, u1, v1, r1 = _line(x, y, w_left)
    n2, x2, y2, u2, v2, r2 = _line(x, y, w_right)
    cross = u1 * v2 - v1 * u2
    ok = (n1 >= 2) & (n2 >= 2) & (n1 + n2 >= 5) & (r1 <= max_rms_m) & (r2 <= max_rms_m) & (np.abs(cross) >= min_sin)
    t = np.where(ok, ((x2 - x1) * v2 - (y2 - y1) * u2) / np.where(ok, cross, 1.0), 0.0)
    cx, cy = x1 + t * u1, y1 + t * v1
    ok &= np.sqrt(cx * cx + cy * cy) <= rho * math.tan(inc) + 0.5
    return np.stack([cx, cy], -1), ok


class MoverTracks:
    """Movers' velocity vectors on board (CHOICE, docs/models.md "Airframes", session 13):
    the anchors the local minima's faces give (:func:`minima_circles`: a circle's centre, a
    corner), in the mission frame (own position + offset), tracked from scan to scan: each is
    matched to the nearest anchor predicted from the last scan's tracks (anchor +
    velocity·Δt) within ``gate`` m and updated by an expanding-memory α-β filter (least
    squares over its first scans, then fading memory θ: α = 1 − θ², β = (1 − θ)²). A
    minimum whose face gives no anchor this scan (or none that matches) keeps the track of
    the last scan's minimum nearest it (its point predicted on with the track's velocity,
    within ``gate``) for up to ``coast`` scans, the anchor predicted on, its count kept; else
    its track restarts. Per minimum: its anchor, radius (0: a corner), velocity and how many
    scans its track holds. Memory of a batch of vehicles (..., K)."""

    def __init__(self) -> None:
        # anchor (world), velocity, radius, count, the minimum's point (world), scans coasted
        self._prev: tuple[np.ndarray, ...] | None = None

    def forget(self) -> None:
        """Drop the tracks (the next scan starts afresh)."""
        self._prev = None

    def update(self, centre_rel_m: np.ndarray, radius_m: np.ndarray, ok: np.ndarray, pos_m: np.ndarray,
               dt_s: float, gate_m: float, theta: float, point_rel_m: np.ndarray | None = None,
               point_mask: np.ndarray | None = None, coast: int = 0
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """This scan's (anchor relative to the vehicle (..., K, 2), radius (..., K), velocity
        (..., K, 2), scans tracked (..., K), 0 where no track), then remember them.
        ``point_rel_m`` / ``point_mask`` (..., K): the minima themselves (for coasting)."""
        c_new = pos_m[..., None, :] + centre_rel_m
        pt = c_new if point_rel_m is None else pos_m[..., None, :] + point_rel_m
        pmask = ok if point_mask is None else np.asarray(point_mask, bool)
        prev = self._prev
        count = np.where(ok, 1, 0)
        miss = np.zeros(count.shape, int)
        vel = np.zeros(c_new.shape)
        c_out, r_out = c_new, radius_m
        if prev is not None and prev[0].shape == c_new.shape and np.any(prev[3] > 0):
            c0, v0, r0, n0, p0, m0 = prev
            pred = c0 + v0 * dt_s
            hit = np.zeros(ok.shape, bool)
            if np.any(ok):
                j, hit = _nearest(c_new, pred, n0 > 0, gate_m)
                hit &= ok
                pj, vj, rj = _take2(pred, j), _take2(v0, j), np.take_along_axis(r0, j, axis=-1)
                nj = np.take_along_axis(n0, j, axis=-1) + 1
                alpha = np.maximum(1.0 - theta * theta, 2.0 * (2 * nj - 1) / (nj * (nj + 1)))
                beta = np.maximum((1.0 - theta) ** 2, 6.0 / (nj * (nj + 1)))
                resid = c_new - pj
                c_out = np.where(hit[..., None], pj + alpha[..., None] * resid, c_new)
                vel = np.where(hit[..., None], vj + (beta / dt_s)[..., None] * resid, 0.0)
                r_out = np.where(hit, rj + alpha * (radius_m - rj), radius_m)
                count = np.where(hit, nj, count)
            if coast > 0:  # no anchor matched: keep the track of the minimum nearest, predicted on
                lost = pmask & ~hit
                if np.any(lost):
                    jp, near = _nearest(pt, p0 + v0 * dt_s, (n0 > 0) & (m0 < coast), gate_m)
                    near &= lost
                    c_out = np.where(near[..., None], _take2(pred, jp), c_out)
                    vel = np.where(near[..., None], _take2(v0, jp), vel)
                    r_out = np.where(near, np.take_along_axis(r0, jp, axis=-1), r_out)
                    count = np.where(near, np.take_along_axis(n0, jp, axis=-1), count)
                    miss = np.where(near, np.take_along_axis(m0, jp, axis=-1) + 1, miss)
        keep = count > 0
        self._prev = (np.where(keep[..., None], c_out, 0.0), np.where(keep[..., None], vel, 0.0),
                      np.where(keep, r_out, 0.0), count, np.where(keep[..., None], pt, 0.0), miss)
        return c_out - pos_m[..., None, :], r_out, vel, count


def _nearest(q: np.ndarray, ref: np.ndarray, ref_ok: np.ndarray, gate_m: float) -> tuple[np.ndarray, np.ndarray]:
    """For each point q (..., K, 2): the index of the nearest ref (..., K', 2) where ref_ok,
    and whether it lies within ``gate_m``."""
    dx = q[..., :, None, 0] - ref[..., None, :, 0]
    dy = q[..., :, None, 1] - ref[..., None, :, 1]
    dist = np.where(ref_ok[..., None, :], np.sqrt(dx * dx + dy * dy), np.inf)
    j = np.argmin(dist, axis=-1)
    return j, np.take_along_axis(dist, j[..., None], -1)[..., 0] <= gate_m


def _take2(a: np.ndarray, j: np.ndarray) -> np.ndarray:
    """Rows j (..., K) of a (..., K', 2)."""
    return np.take_along_axis(a, j[..., None].repeat(2, -1), axis=-2)


__all__ = ["closing_speed", "ObstacleMotion", "minima_circles", "MoverTracks"]
