"""The leader's field controllers (pure; the same objects fly offline, in RL and on board).

A controller maps a :class:`LeaderContext` (what the onboard computer knows: its own
state, the goal, and obstacle points perceived from its own range sensor) to the APF
field force. ``apf`` uses fixed gains; ``apf-escape`` adds a tangential component while a
sliding-window stagnation detector says it is stuck; the TD3 controller (policies/) sets
k_att, k_rep and the deflection θ from the policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

from uavbridge.config import ApfConfig, Config, EscapeConfig
from uavbridge.models.apf import (attractive, clip_norm, escape_vortex, repulsive, repulsive_magnitude, tangent_side,
                                  wall_follow, wall_normal)
from uavbridge.models.stagnation import StagnationDetector


@dataclass
class LeaderContext:
    """Batch of B leaders: what one onboard computer knows at a control step.

    state (B, 4) its own vehicle as MAVLink telemetry reports it; goal_m (B, 2); rel_m
    (B, K, 2) and mask (B, K) the obstacle points perceived from its own range scan;
    arena_min_m / arena_max_m (B, 2) the geofence's [north, east] lower / upper bounds
    (the mission's); max_steps (B,) the mission's step budget (the observation's time_n)."""

    state: np.ndarray
    goal_m: np.ndarray
    rel_m: np.ndarray
    mask: np.ndarray
    arena_max_m: np.ndarray
    arena_min_m: np.ndarray
    max_steps: np.ndarray

    @property
    def pos_m(self) -> np.ndarray:
        return self.state[:, :2]


@dataclass
class FieldOutput:
    """What a controller decided this step, all (B, ...)."""

    force: np.ndarray  # total field force (B, 2)
    f_att: np.ndarray
    f_rep: np.ndarray  # deflected repulsion
    k_att: np.ndarray
    k_rep: np.ndarray
    theta: np.ndarray


def field_force(ctx: LeaderContext, k_att: np.ndarray, k_rep: np.ndarray, theta: np.ndarray, apf: ApfConfig) -> FieldOutput:
    """F = F_att(k_att) + R(θ)·F_rep(k_rep) from perceived points (eq 19, Table II)."""
    f_att = attractive(ctx.pos_m, ctx.goal_m, k_att, apf)
    f_rep = repulsive(ctx.rel_m, ctx.mask, k_rep, theta, apf)
    force = f_att + f_rep
    if apf.fence_range_m > 0:
        force = force + fence_force(ctx.pos_m, ctx.arena_min_m, ctx.arena_max_m, apf)
    return FieldOutput(force, f_att, f_rep, np.asarray(k_att, float), np.asarray(k_rep, float), np.asarray(theta, float))


def fence_force(pos_m: np.ndarray, arena_min_m: np.ndarray, arena_max_m: np.ndarray, apf: ApfConfig) -> np.ndarray:
    """Geofence repulsion (not in the paper; eq 19's form) from the four arena walls of eq 9:
    each wall within fence_range_m pushes inward with fence_gain·(1/ρ̃ − 1)/ρ̃², ρ̃ = d/range;
    the sum is limited to the repulsion limit (Table II)."""
    lo = pos_m - np.asarray(arena_min_m, float)  # distances to the south/west walls
    hi = np.asarray(arena_max_m, float) - pos_m  # to the north/east walls
    push = (repulsive_magnitude(np.maximum(lo, 0.0), apf.fence_gain, apf.fence_range_m, apf.rho_floor)
            - repulsive_magnitude(np.maximum(hi, 0.0), apf.fence_gain, apf.fence_range_m, apf.rho_floor))
    return clip_norm(push, apf.f_rep_max)


class LeaderController(Protocol):
    name: str

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None: ...

    def keep(self, rows: np.ndarray) -> None:
        """Keep only the batch rows ``rows`` (ascending indices; the others' episodes ended):
        the next :meth:`act` gets those rows, in that order, and each goes on as it would have
        in the whole batch."""
        ...

    def act(self, ctx: LeaderContext) -> FieldOutput: ...


@dataclass
class ApfController:
    """Plain APF with fixed gains (θ = 0)."""

    cfg: Config
    k_att: float
    k_rep: float
    name: str = "apf"

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None:
        pass

    def keep(self, rows: np.ndarray) -> None:
        pass

    def act(self, ctx: LeaderContext) -> FieldOutput:
        b = ctx.state.shape[0]
        return field_force(ctx, np.full(b, self.k_att), np.full(b, self.k_rep), np.zeros(b), self.cfg.apf)


@dataclass
class EscapeController:
    """apf-escape: plain APF plus a tangential 'vortex' while stuck (classical, not learned)."""

    cfg: Config
    k_att: float
    k_rep: float
    name: str = "apf-escape"
    detector: StagnationDetector = field(init=False)
    hold: np.ndarray = field(init=False)
    side: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        e: EscapeConfig = self.cfg.escape
        self.detector = StagnationDetector(e.window_steps, e.min_progress_m)
        self.hold = np.zeros(0, dtype=int)
        self.side = np.ones(0)

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None:
        self.detector.reset(batch, rows)
        if rows is None or self.hold.shape[0] != batch:
            self.hold = np.zeros(batch, dtype=int)
            self.side = np.ones(batch)
        else:
            self.hold[rows] = 0

    def keep(self, rows: np.ndarray) -> None:
        self.detector.keep(rows)
        self.hold, self.side = self.hold[rows], self.side[rows]

    def act(self, ctx: LeaderContext) -> FieldOutput:
        e = self.cfg.escape
        b = ctx.state.shape[0]
        out = field_force(ctx, np.full(b, self.k_att), np.full(b, self.k_rep), np.zeros(b), self.cfg.apf)
        stuck = self.detector.update(ctx.pos_m)
        # the vortex's turning side is latched when it fires, so it cannot dither
        extra, self.hold, self.side = escape_vortex(stuck & (self.hold == 0), out.f_rep, out.f_att, self.hold,
                                                    self.side, e.hold_steps, e.tangential_gain, e.tangential_floor)
        out.force = out.force + extra
        out.f_rep = out.f_rep + extra
        return out


class TrapEscape:
    """The leader's trap escape (:class:`~uavbridge.config.LeaderConfig`), a layer after any
    controller's field: a memory of B rows (its goal-distance progress, its mode) that only
    knows what the onboard computer knows.

    Stuck: the goal distance has not beaten its best by ``trap_progress_m`` for
    ``trap_window_steps`` steps while an obstacle point is perceived and the leader is within
    ``trap_box_m`` of where it was a window ago (circling or at rest, not on a detour). Then
    the field is replaced by a wall-follower (:func:`uavbridge.models.apf.wall_follow` on the
    perceived points, plus the geofence's repulsion) on a side latched once: the side the goal
    leans to, or the other side than last time where the last following ran out
    (``trap_max_follow_steps``) or led ``trap_regress_m`` farther from the goal than where it
    got stuck. It leaves
    the wall once the goal is ``trap_leave_m`` nearer than the nearest it had been before
    (Bug2's leave condition, on distance alone), and gives up a following that leads away
    (those two limits). Within ``trap_goal_m`` of the goal it
    neither starts nor keeps following (the last metres are the policy's)."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        lc = cfg.leader
        self.box = StagnationDetector(lc.trap_window_steps, lc.trap_box_m if lc.trap_box_m > 0 else np.inf)
        self.reset(0)

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None:
        self.box.reset(batch, rows)
        if rows is None or self.best_m.shape[0] != batch:
            self.best_m = np.full(batch, np.inf)  # best goal distance of the current window
            self.since = np.zeros(batch, dtype=int)  # steps since it improved
            self.following = np.zeros(batch, bool)
            self.closest_m = np.full(batch, np.inf)  # the nearest it has been to the goal
            self.hit_m = np.full(batch, np.inf)  # closest_m when it got stuck
            self.fire_m = np.full(batch, np.inf)  # the goal distance when it got stuck
            self.follow_steps = np.zeros(batch, dtype=int)
            self.side = np.ones(batch)
            self.ran_out = np.zeros(batch, bool)  # the last following ran out of steps
        else:
            self.best_m[rows] = np.inf
            self.since[rows] = 0
            self.following[rows] = False
            self.closest_m[rows] = np.inf
            self.hit_m[rows] = np.inf
            self.fire_m[rows] = np.inf
            self.follow_steps[rows] = 0
            self.side[rows] = 1.0
            self.ran_out[rows] = False

    def keep(self, rows: np.ndarray) -> None:
        self.box.keep(rows)
        for name in ("best_m", "since", "following", "closest_m", "hit_m", "fire_m", "follow_steps", "side", "ran_out"):
            setattr(self, name, getattr(self, name)[rows])

    def act(self, ctx: LeaderContext, fo: FieldOutput) -> FieldOutput:
        """Update the memory with this step and return ``fo``, its force replaced where following."""
        lc, apf = self.cfg.leader, self.cfg.apf
        b = ctx.state.shape[0]
        if self.best_m.shape[0] != b:
            self.reset(b)
        d = np.linalg.norm(ctx.goal_m - ctx.pos_m, axis=-1)
        better = d < self.best_m - lc.trap_progress_m
        self.best_m = np.where(better, d, self.best_m)
        self.since = np.where(better, 0, self.since + 1)
        self.closest_m = np.minimum(self.closest_m, d)
        boxed = self.box.update(ctx.pos_m)  # within trap_box_m of where it was a window ago
        normal, dist = wall_normal(ctx.rel_m, ctx.mask)
        sees = np.any(ctx.mask, axis=-1)
        far = d > lc.trap_goal_m
        # leave: the goal nearer than where it got stuck (or near), or out of steps
        self.follow_steps = np.where(self.following, self.follow_steps + 1, 0)
        # out of steps, or led too far from the goal (the wall leads away): the other side next time
        out = self.following & ((self.follow_steps > lc.trap_max_follow_steps) | (d > self.fire_m + lc.trap_regress_m))
        leave = self.following & ((d < self.hit_m - lc.trap_leave_m) | ~far | out)
        self.ran_out = np.where(leave, out, self.ran_out)
        self.following = self.following & ~leave
        # a fresh window after each following
        self.best_m = np.where(leave, d, self.best_m)
        self.since = np.where(leave, 0, self.since)
        fire = ~self.following & sees & far & boxed & (self.since >= lc.trap_window_steps)
        lean = tangent_side(normal, ctx.goal_m - ctx.pos_m)
        self.side = np.where(fire, np.where(self.ran_out, -self.side, lean), self.side)
        self.hit_m = np.where(fire, self.closest_m, self.hit_m)
        self.fire_m = np.where(fire, d, self.fire_m)
        self.following = self.following | fire
        u = wall_follow(normal, dist, self.side, lc.trap_standoff_m, lc.trap_radial_gain)
        on = self.following & np.any(u != 0.0, axis=-1)  # a lost wall: the field as it stands
        if np.any(on):
            fence = fence_force(ctx.pos_m, ctx.arena_min_m, ctx.arena_max_m, apf) if apf.fence_range_m > 0 else 0.0
            force = np.where(on[:, None], apf.f_full_speed * u + fence, fo.force)
            fo = replace(fo, force=force, f_rep=np.where(on[:, None], force - fo.f_att, fo.f_rep))
        return fo
