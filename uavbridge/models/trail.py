"""A follower's way around what its formation pull cannot pass: the leader's own trail.

The consensus law (eq 21) pulls a follower straight at its slot; an obstacle between the
two makes that a local field problem (a local minimum behind a block, a slow crawl through
clutter where the leader flew through at cruise). The leader has just flown a free path to
where the slot is: each follower remembers where it heard the leader, one point every
``spacing`` m (its own breadcrumb trail, from its own Zenoh samples), and when its slot is
far and the straight line to it is blocked in its own range scan, it flies the trail
instead: toward the farthest point of the trail ahead of it that it sees a free corridor to
(a pure pursuit that cuts corners only where the scan says it can), at its top speed. Its
obstacle repulsion and separation and the safety filter still act on top. It leaves the
trail once the line to its slot has been free for a few steps in a row, or near its slot,
and the consensus law takes over again.

Shapes: ``...`` any batch of followers (offline (B, V), one agent (1,)); a trail holds up to
T points per follower, (..., T, 2), grown as needed.
"""

from __future__ import annotations

import numpy as np

from uavbridge.config import ConsensusConfig
from uavbridge.models.apf import clip_norm


def corridor_blocked(rel_m: np.ndarray, mask: np.ndarray, to_m: np.ndarray, half_width_m: float) -> np.ndarray:
    """(..., Q) bool: some perceived point (rel_m (..., K, 2) from the vehicle, mask (..., K))
    lies within ``half_width_m`` of the segment from the vehicle to each of the targets
    ``to_m`` (..., Q, 2) (relative, m) and not behind the vehicle."""
    dx, dy = to_m[..., :, None, 0], to_m[..., :, None, 1]  # (..., Q, 1)
    rx, ry = rel_m[..., None, :, 0], rel_m[..., None, :, 1]  # (..., 1, K)
    # the sums and the norm over the last axis of 2 as np.sum / np.linalg.norm compute them
    # (a sum starts from +0.0: "+ 0.0" keeps its sign of zero)
    dd = dx * dx + dy * dy
    along = rx * dx + ry * dy + 0.0
    t = np.clip(along / np.where(dd > 1e-12, dd, 1.0), 0.0, 1.0)
    gx, gy = rx - t * dx, ry - t * dy
    gap = np.sqrt(gx * gx + gy * gy)
    hit = mask[..., None, :] & (along > 0.0) & (gap < half_width_m)
    return hit.any(axis=-1)


def _norm2(a: np.ndarray) -> np.ndarray:
    """np.linalg.norm(a, axis=-1) of (..., 2) vectors, as it computes it: sqrt(x·x + y·y)."""
    x, y = a[..., 0], a[..., 1]
    return np.sqrt(x * x + y * y)


class LeaderTrail:
    """One follower's (a batch's) memory of the leader's path and its trail-following state.

    ``update`` is called once per step, every step the follower runs its law: it records the
    leader where heard, decides whether the follower flies the trail, and returns the
    guidance acceleration (..., 2) that replaces the formation pull, and where it does
    (..., ) bool."""

    def __init__(self, cc: ConsensusConfig) -> None:
        self.cc = cc
        self.shape: tuple[int, ...] | None = None

    def _reset(self, shape: tuple[int, ...]) -> None:
        self.shape = shape
        self.pts = np.zeros(shape + (64, 2))
        self.n = np.zeros(shape, int)
        self.prog = np.zeros(shape, int)
        self.on = np.zeros(shape, bool)
        self.clear_n = np.zeros(shape, int)
        self.err = np.full(shape + (self.cc.trail_closing_steps,), np.nan)  # slot errors, a ring
        self.k = 0

    def forget(self) -> None:
        """A follower that skipped its law keeps the trail (the leader's path is still free)
        but leaves trail-following: the next step decides afresh."""
        if self.shape is not None:
            self.on[...] = False
            self.clear_n[...] = 0

    def _record(self, leader_m: np.ndarray, seen: np.ndarray) -> None:
        pts = self.pts
        rows = pts.reshape((-1,) + pts.shape[-2:])
        last = rows[np.arange(rows.shape[0]), np.maximum(self.n - 1, 0).reshape(-1)].reshape(pts.shape[:-2] + (2,))
        add = seen & ((self.n == 0) | (_norm2(leader_m - last) >= self.cc.trail_spacing_m))
        if not add.any():
            return
        if int(self.n.max()) + 1 > self.pts.shape[-2]:
            grown = np.zeros(self.pts.shape[:-2] + (2 * self.pts.shape[-2], 2))
            grown[..., :self.pts.shape[-2], :] = self.pts
            self.pts = grown
        idx = np.nonzero(add)
        self.pts[idx + (self.n[idx],)] = leader_m[idx]
        self.n = np.where(add, self.n + 1, self.n)

    def update(self, pos_m: np.ndarray, vel_m_s: np.ndarray, leader_m: np.ndarray, slot_m: np.ndarray,
               seen: np.ndarray, scan_rel_m: np.ndarray, scan_mask: np.ndarray,
               radius_m: float, v_max_m_s: float, end_at_slot: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
        """pos/vel (..., 2) the follower's own; leader_m, slot_m (..., 2) where it hears the
        leader and where its slot is then (``seen`` (...,) False: not heard, ignored);
        scan points (..., K, 2) / mask of its range scan (every sector); ``end_at_slot``:
        the trail ends at its point nearest the slot (None: ``cc.trail_end_at_slot``).
        Returns (u (..., 2) m/s^2, on (...,) bool)."""
        cc = self.cc
        shape = pos_m.shape[:-1]
        if self.shape != shape:
            self._reset(shape)
        self._record(leader_m, seen)
        u = np.zeros(shape + (2,))
        to_slot = np.where(seen[..., None], slot_m - pos_m, 0.0)
        slot_dist = _norm2(to_slot)
        e = np.where(seen, slot_dist, np.nan)
        # not closing in on its slot: less than trail_min_closing_m nearer than
        # trail_closing_steps ago (a follower the field brings in is left to it)
        j = self.k % cc.trail_closing_steps
        e_old, self.err[..., j] = self.err[..., j].copy(), e
        self.k += 1
        stalled = ~(e_old - e >= cc.trail_min_closing_m)  # NaN (not yet known): stalled
        far = seen & (e > cc.trail_engage_m) & stalled
        # only followers whose slot is far ever look at the trail: the rest cost nothing
        cand = far | self.on
        if not cand.any():
            self.on[...] = False
            self.clear_n[...] = 0
            return u, self.on.copy()
        half = radius_m + cc.trail_corridor_m
        ix = np.nonzero(cand)
        p, v = pos_m[ix], vel_m_s[ix]
        rel, msk = scan_rel_m[ix], scan_mask[ix]
        blocked = corridor_blocked(rel, msk, to_slot[ix][:, None, :], half)[:, 0]
        on, clear_n, prog = self.on[ix], self.clear_n[ix], self.prog[ix]
        pts, n = self.pts[ix], self.n[ix]
        clear_n = np.where(blocked, 0, clear_n + 1)
        near_slot = slot_dist[ix] < cc.trail_release_m
        # the trail's last trail_engage_m lead to the leader itself, not to the slot: never
        # flown (the follower leaves the trail there, its slot is near)
        usable = np.maximum(n - 1 - int(np.ceil(cc.trail_engage_m / cc.trail_spacing_m)), 0)
        # only the points up to the last usable one of any candidate are ever read
        pts = pts[:, :int(usable.max()) + 1]
        t_idx = np.arange(pts.shape[-2])
        dist = _norm2(pts - p[:, None, :])  # (C, T)
        dist = np.where(t_idx[None] <= usable[:, None], dist, np.inf)
        c_idx = np.arange(pts.shape[0])[:, None]
        if cc.trail_end_at_slot if end_at_slot is None else end_at_slot:
            # nor past its point nearest the slot, ahead of where it is on the trail: beyond
            # it the trail leads away from the slot (dyn-0-001: a follower flew it on from 41
            # to 53 m out)
            start = np.where(on, prog, np.argmin(dist, axis=-1))
            d_slot = _norm2(pts - slot_m[ix][:, None, :])
            d_slot = np.where((t_idx[None] >= start[:, None]) & (t_idx[None] <= usable[:, None]), d_slot, np.inf)
            end = np.argmin(d_slot, axis=-1)
            # only where that point is near the slot (a wide wedge's wing slot lies far off
            # the trail: leaving the trail there is leaving it in the clutter it went round)
            near_end = np.take_along_axis(d_slot, end[:, None], axis=-1)[:, 0] <= cc.trail_end_within_m
            usable = np.where(near_end, np.minimum(usable, end), usable)
            dist = np.where(t_idx[None] <= usable[:, None], dist, np.inf)
        leave = on & (near_slot | (clear_n >= cc.trail_release_steps) | ~seen[ix] | (prog >= usable))
        engage = ~on & far[ix] & blocked & (usable >= 2)
        prog = np.where(engage, np.argmin(dist, axis=-1), prog)
        on = (on & ~leave) | (engage & (prog < usable))
        # progress along the trail: the nearest point of the window ahead (never back)
        w = cc.trail_window
        win = np.minimum(prog[:, None] + np.arange(w)[None], usable[:, None])  # (C, W)
        d_win = dist[c_idx, win]
        prog = np.where(on, win[c_idx[:, 0], np.argmin(d_win, axis=-1)], prog)
        win = np.minimum(prog[:, None] + 1 + np.arange(w)[None], usable[:, None])
        ahead = pts[c_idx, win] - p[:, None, :]  # (C, W, 2)
        free = np.zeros(win.shape, bool)
        if on.any():  # the window's corridors of the followers on the trail only
            free[on] = ~corridor_blocked(rel[on], msk[on], ahead[on], half)
        # the farthest free point of the window; none free (something came onto the trail
        # since the leader passed, a mover): off the trail, the field's avoidance handles it
        on = on & free.any(-1)
        k = w - 1 - np.argmax(free[:, ::-1], axis=-1)
        aim = ahead[c_idx[:, 0], k]
        a_n = _norm2(aim)[:, None]
        v_des = v_max_m_s * aim / np.where(a_n > 1e-9, a_n, 1.0)
        u_c = clip_norm(cc.k_v * (v_des - v), cc.u_form_max_m_s2)
        u[ix] = np.where(on[:, None], u_c, 0.0)
        self.on[ix], self.clear_n[ix], self.prog[ix] = on, clear_n, prog
        rest = ~cand
        self.on[rest], self.clear_n[rest] = False, 0
        return u, self.on.copy()


__all__ = ["corridor_blocked", "LeaderTrail"]
