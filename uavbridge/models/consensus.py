"""Second-order consensus for followers, eqs 17-21, plus their own safety terms.

The edge form used everywhere (offline batch and on board one follower):

    u_i = −Σ_j w_ij [k_p (p_i − p_j − (δ_i − δ_j)) + k_v (v_i − v_j)]          (eq 21)

where j runs over the follower's neighbours; the leader is a neighbour with w = d_i and
δ_leader = 0 (eq 18), followers with w = a_ij and δ_ij = δ_i0 − δ_j0 (eq 20).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uavbridge.config import ConsensusConfig, KinematicsConfig
from uavbridge.models.apf import clip_norm, escape_vortex, repulsive_magnitude, rotate, tangent_side
from uavbridge.models.stagnation import StagnationDetector
from uavbridge.models.kinematics import clip_command, norm, velocity_ned


@dataclass(frozen=True)
class Topology:
    """Dense neighbour tables for N vehicles (0-based rows = UAV id − 1).

    nbr (N, J) int neighbour rows (padding: self), weight (N, J) (0 for padding),
    offsets_m (N, 2) δ_i0, leader (row index), edges (E, 2) rows for eq 32.
    """

    nbr: np.ndarray
    weight: np.ndarray
    offsets_m: np.ndarray
    leader: int
    edges: np.ndarray

    @classmethod
    def from_config(cls, cc: ConsensusConfig) -> "Topology":
        n = cc.n_uav
        lists: list[list[tuple[int, float]]] = [[] for _ in range(n)]
        lead = cc.leader_id - 1
        for i in cc.observes_leader:
            lists[i - 1].append((lead, 1.0))
        for i, j in cc.follower_edges:
            lists[i - 1].append((j - 1, 1.0))
            lists[j - 1].append((i - 1, 1.0))
        width = max(1, max(len(x) for x in lists))
        nbr = np.tile(np.arange(n)[:, None], (1, width))
        weight = np.zeros((n, width))
        for i, row in enumerate(lists):
            for k, (j, w) in enumerate(row):
                nbr[i, k], weight[i, k] = j, w
        edges = np.array([(a - 1, b - 1) for a, b in cc.edges()], dtype=int).reshape(-1, 2)
        return cls(nbr=nbr, weight=weight, offsets_m=np.asarray(cc.offsets_ned_m, float), leader=lead, edges=edges)

    def neighbours_of(self, row: int) -> list[tuple[int, float]]:
        """(neighbour row, weight) pairs of one vehicle."""
        return [(int(j), float(w)) for j, w in zip(self.nbr[row], self.weight[row]) if w > 0]


def consensus_accel(
    p_i: np.ndarray, v_i: np.ndarray, off_i: np.ndarray,
    p_j: np.ndarray, v_j: np.ndarray, off_j: np.ndarray, w_ij: np.ndarray,
    k_p: float, k_v: float,
) -> np.ndarray:
    """eq 21 for followers: self (..., 2), neighbours (..., J, 2), weights (..., J)."""
    e_p = (p_i[..., None, :] - p_j) - (off_i[..., None, :] - off_j)
    e_v = v_i[..., None, :] - v_j
    return -(w_ij[..., None] * (k_p * e_p + k_v * e_v)).sum(axis=-2)


def swarm_consensus(pos_m: np.ndarray, vel_m_s: np.ndarray, topo: Topology, cc: ConsensusConfig) -> np.ndarray:
    """eq 21 for all rows at once: pos/vel (..., N, 2) -> u (..., N, 2); leader row is 0."""
    p_j = pos_m[..., topo.nbr, :]  # (..., N, J, 2)
    v_j = vel_m_s[..., topo.nbr, :]
    off_j = topo.offsets_m[topo.nbr]
    u = consensus_accel(pos_m, vel_m_s, topo.offsets_m, p_j, v_j, off_j, topo.weight, cc.k_p, cc.k_v)
    u[..., topo.leader, :] = 0.0
    return u


def obstacle_repulsion(rel_m: np.ndarray, mask: np.ndarray, cc: ConsensusConfig, vel_m_s: np.ndarray | None = None,
                       obs_closing_m_s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A follower's own eq-19 repulsion from its perceived points: (the sum as m/s^2 (..., 2),
    each point's magnitude (..., K)).

    With its velocity (..., 2), eq 19 is evaluated on the look-ahead distance
    ρ − T·max(0, v·r̂) − T_o·c (cc.lookahead_s, cc.obstacle_lookahead_s), never below
    5 % of ρ, with c (..., K) the
    points' own closing speed (:mod:`uavbridge.models.obstacle_motion`; None: 0)."""
    rho = norm(rel_m)
    safe = np.where(rho > 1e-9, rho, 1.0)
    rho_eff = rho
    if vel_m_s is not None:
        closing = np.maximum(0.0, (vel_m_s[..., None, :] * rel_m).sum(axis=-1) / safe)
        ahead = cc.lookahead_s * closing
        if obs_closing_m_s is not None:
            ahead = ahead + cc.obstacle_lookahead_s * obs_closing_m_s
        rho_eff = np.maximum(rho - ahead, 0.05 * rho)
    mag = repulsive_magnitude(rho_eff, cc.k_rep_follower, cc.rho0_follower_m, 0.02)
    mag = np.where(mask & (rho > 1e-9), mag, 0.0)
    return (mag[..., None] * (-rel_m / safe[..., None])).sum(axis=-2), mag


def obstacle_accel(rel_m: np.ndarray, mask: np.ndarray, cc: ConsensusConfig, vel_m_s: np.ndarray | None = None,
                   obs_closing_m_s: np.ndarray | None = None) -> np.ndarray:
    """The sum (..., 2) of :func:`obstacle_repulsion`."""
    return obstacle_repulsion(rel_m, mask, cc, vel_m_s, obs_closing_m_s)[0]


def escape_fan(cc: ConsensusConfig) -> np.ndarray:
    """The escape directions a follower tries from a mover, relative to straight away from
    it (rad): straight away first, then either side in turn, ``cc.mover_escape_fan_step_rad``
    apart, ``cc.mover_escape_fan_steps`` each side (CHOICE: ±30°, ±60°, ±90°)."""
    k = np.arange(1, cc.mover_escape_fan_steps + 1, dtype=float)
    return np.concatenate([[0.0], np.stack([k, -k], axis=-1).ravel()]) * cc.mover_escape_fan_step_rad


def free_length(pos_m: np.ndarray, dirs: np.ndarray, pts_m: np.ndarray, pts_mask: np.ndarray, width_m: float,
                range_m: float, arena_min_m: np.ndarray | None = None,
                arena_max_m: np.ndarray | None = None) -> np.ndarray:
    """(..., D) how far a vehicle at ``pos_m`` (..., 2) can fly along each unit direction
    ``dirs`` (..., D, 2) before a corridor ``width_m`` either side of its path meets one of
    its scan's points ``pts_m`` (..., S, 2) relative to it (mask (..., S)) or, with the
    bounds (..., 2), its geofence; ``range_m`` (the sensor's) where nothing is in the way."""
    a = np.einsum("...dx,...sx->...ds", dirs, pts_m)  # along the path
    e2 = np.sum(pts_m * pts_m, axis=-1)[..., None, :] - a * a  # squared distance off it
    blocked = pts_mask[..., None, :] & (a > 0.0) & (e2 < width_m * width_m)
    at = a - np.sqrt(np.maximum(width_m * width_m - e2, 0.0))
    free = np.min(np.where(blocked, np.maximum(at, 0.0), range_m), axis=-1, initial=range_m)
    if arena_min_m is not None:
        p = np.asarray(pos_m, float)[..., None, :]
        lo = np.asarray(arena_min_m, float)[..., None, :] + width_m
        hi = np.asarray(arena_max_m, float)[..., None, :] - width_m
        with np.errstate(divide="ignore", invalid="ignore"):
            wall = np.where(dirs > 1e-9, (hi - p) / dirs, np.where(dirs < -1e-9, (lo - p) / dirs, np.inf))
        free = np.minimum(free, np.maximum(np.min(wall, axis=-1), 0.0))
    return free


def mover_escape(pos_m: np.ndarray, rel_m: np.ndarray, mask: np.ndarray, obs_closing_m_s: np.ndarray,
                 free: tuple, cc: ConsensusConfig, kin: KinematicsConfig
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """Which followers a mover threatens and how they get away (CHOICE, ``cc.mover_escape``):
    (threatened (...,), escaping sideways (...,), the mover's point index (...,), the way
    out (..., 2): the escape direction where sideways, else straight away from the mover);
    None where no follower is threatened.

    The threat is the perceived point (rel_m (..., K, 2), mask) closing in faster than
    ``cc.mover_escape_closing_m_s`` (``obs_closing_m_s`` (..., K)) that would reach the
    vehicle's disc soonest, within ``cc.mover_escape_horizon_s``. Straight away from it is
    kept (the law's own repulsion does that) when its own scan's points and geofence
    (``free`` = (points (..., S, 2), mask (..., S), arena_min, arena_max (..., 2) or None))
    leave it :func:`free_length` ≥ ``cc.mover_escape_free_m`` that way; otherwise the
    direction of :func:`escape_fan` nearest straight away that does (the longest free
    one when none does) is the escape: out of the mover's line of approach, not into the
    obstacle behind the vehicle. :func:`follower_control` drops, for every threatened
    follower, its formation pull's component against the way out (the pull toward its slot
    held followers in a mover's path, between two movers: validation-0-0094)."""
    rho = np.linalg.norm(rel_m, axis=-1)
    w = np.where(mask, obs_closing_m_s, 0.0)
    movers = w > cc.mover_escape_closing_m_s
    if not movers.any():
        return None
    tau = np.where(movers, np.maximum(rho - kin.vehicle_radius_m, 0.0) / np.where(movers, w, 1.0), np.inf)
    j = np.argmin(tau, axis=-1)
    threat = np.take_along_axis(tau, j[..., None], axis=-1)[..., 0] < cc.mover_escape_horizon_s
    if not threat.any():
        return None
    r = np.take_along_axis(rel_m, j[..., None, None].repeat(2, -1), axis=-2)[..., 0, :]
    rn = np.linalg.norm(r, axis=-1, keepdims=True)
    away = -r / np.where(rn > 1e-9, rn, 1.0)
    dirs = rotate(away[..., None, :], escape_fan(cc))  # (..., D, 2)
    pts, pts_mask, lo, hi = free
    length = free_length(pos_m, dirs, pts, pts_mask, cc.mover_escape_width_m, np.inf, lo, hi)
    ok = length >= cc.mover_escape_free_m
    # the free direction nearest straight away (the longest when none is free)
    pick = np.where(ok.any(axis=-1), np.argmax(ok, axis=-1), np.argmax(length, axis=-1))
    on = threat & ~ok[..., 0] & (pick > 0)
    d = np.take_along_axis(dirs, pick[..., None, None].repeat(2, -1), axis=-2)[..., 0, :]
    return threat, on, j, np.where(on[..., None], d, away)


def separation_accel(p_i: np.ndarray, p_others: np.ndarray, mask: np.ndarray, cc: ConsensusConfig, kin: KinematicsConfig,
                     rel_vel_m_s: np.ndarray | None = None) -> np.ndarray:
    """Inter-vehicle separation in eq-19 form on disc-to-disc distance: (..., 2).

    With the velocities relative to the others (..., L, 2), the gap is the look-ahead gap
    minus T·(closing speed), as for obstacles."""
    rel = p_others - p_i[..., None, :]
    dist = norm(rel)
    gap = dist - 2.0 * kin.vehicle_radius_m
    safe = np.where(dist > 1e-9, dist, 1.0)
    if rel_vel_m_s is not None:
        closing = np.maximum(0.0, (rel_vel_m_s * rel).sum(axis=-1) / safe)
        gap = np.minimum(gap, np.maximum(gap - cc.lookahead_s * closing, 0.05 * gap))
    mag = repulsive_magnitude(np.maximum(gap, 0.0), cc.k_sep, cc.separation_range_m, 0.05)
    mag = np.where(mask & (dist > 1e-9), mag, 0.0)
    return (mag[..., None] * (-rel / safe[..., None])).sum(axis=-2)


def follower_accel(
    consensus: np.ndarray, obstacle: np.ndarray, separation: np.ndarray, cc: ConsensusConfig
) -> np.ndarray:
    """eq 17: u = F_nav + F_form (consensus) + F_avd (+ separation), norm-limited to u_max."""
    return clip_norm(consensus + obstacle + separation, cc.u_max_m_s2)


def accel_to_velocity(vel_m_s: np.ndarray, u: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
    """Second-order model's next velocity v + u·Δt, capped at v_max (the unicycle's target)."""
    return clip_norm(vel_m_s + u * kin.dt_s, kin.v_max_m_s)


def approach_damping(rel_m: np.ndarray, mask: np.ndarray, rel_vel_m_s: np.ndarray, range_m: float, k: float) -> np.ndarray:
    """−k (1 − ρ/range) max(0, v_rel·r̂) r̂ summed over points within range: (..., 2).

    rel_m (..., K, 2) offsets to the points, rel_vel_m_s (..., K, 2) the vehicle's velocity
    relative to each point (closing when along r̂)."""
    rho = norm(rel_m)
    safe = np.where(rho > 1e-9, rho, 1.0)
    r_hat = rel_m / safe[..., None]
    closing = np.maximum(0.0, (rel_vel_m_s * r_hat).sum(axis=-1))
    w = np.where(mask & (rho > 1e-9) & (rho < range_m), k * (1.0 - rho / range_m) * closing, 0.0)
    return -(w[..., None] * r_hat).sum(axis=-2)


def accel_to_command(state: np.ndarray, u: np.ndarray, kin: KinematicsConfig, v_turn_min_m_s: float) -> np.ndarray:
    """Exact unicycle realisation of a planar acceleration u (..., 2) -> [a_c, ω_c].

    a_c = u·t̂ (along the heading), Ω = (u·n̂)/v (lateral acceleration by turning), with
    t̂ = (cos ψ, sin ψ) and n̂ = (−sin ψ, cos ψ) (NED: positive Ω turns clockwise). Below
    v_turn_min the heading servoes toward u and the speed grows only when aligned.
    """
    psi = state[..., 2]
    v = state[..., 3]
    c, s = np.cos(psi), np.sin(psi)
    u_t = u[..., 0] * c + u[..., 1] * s
    u_n = -u[..., 0] * s + u[..., 1] * c
    fast = v >= v_turn_min_m_s
    omega_fast = u_n / np.where(fast, v, 1.0)
    un = norm(u)
    err = np.where(un > 1e-9, np.arctan2(u_n, u_t), 0.0)
    omega_slow = kin.k_heading * err
    a_slow = un * np.maximum(0.0, np.cos(err)) - np.where(np.cos(err) < 0, v / kin.dt_s, 0.0)
    omega = np.where(fast, omega_fast, omega_slow)
    a_c = np.where(fast, u_t, a_slow)
    cmd = np.stack([a_c, omega / kin.k_omega], axis=-1)
    return clip_command(cmd, kin)


def turn_boost(state_i: np.ndarray, u_form: np.ndarray, cmd: np.ndarray, cc: ConsensusConfig,
               kin: KinematicsConfig, free: tuple | None = None, off: np.ndarray | None = None) -> np.ndarray:
    """The follower's turn with its formation pull's lateral part turned harder (CHOICE,
    ``cc.turn_gain`` g > 1; docs/models.md "The final turn"): Ω += (g − 1)·s·(u_form·n̂)/v,
    s = min(1, |u_form| / u_form_max) (the whole gain only for a saturated pull, a follower
    10 m or more from its slot), above v_turn_min only, within Ω_max; its speed command as
    it was. :func:`accel_to_command` realises a lateral acceleration u_n as Ω = u_n / v, and
    the law's caps hold a follower at 20 m/s to 0.4-0.5 rad/s while its leader turns onto
    its goal at up to Ω_max. ``free`` (its scan's points, mask, arena bounds; see
    :func:`follower_control`) with ``cc.turn_clear_m`` > 0: the extra turn only where a
    corridor ``cc.mover_escape_width_m`` either side of the heading it turns to is free for
    ``cc.turn_clear_m`` (:func:`free_length`); none where ``off`` (...,) (with
    ``cc.turn_when_repelled`` off: where a perceived point repels the follower)."""
    psi = state_i[..., 2]
    v = state_i[..., 3]
    n_hat = np.stack([-np.sin(psi), np.cos(psi)], axis=-1)
    u_n = np.sum(u_form * n_hat, axis=-1)
    scale = np.minimum(1.0, norm(u_form) / cc.u_form_max_m_s2)
    fast = v >= cc.v_turn_min_m_s
    extra = np.where(fast, (cc.turn_gain - 1.0) * scale * u_n / np.where(fast, v, 1.0), 0.0)
    if off is not None:
        extra = np.where(off, 0.0, extra)
    if free is not None and cc.turn_clear_m > 0.0 and np.any(extra != 0.0):
        omega = kin.k_omega * cmd[..., 1] + extra
        ahead = psi + np.clip(omega, -kin.omega_max_rad_s, kin.omega_max_rad_s) * cc.turn_clear_s
        dirs = np.stack([np.cos(ahead), np.sin(ahead)], axis=-1)[..., None, :]
        pts, pts_mask, lo, hi = free
        length = free_length(state_i[..., :2], dirs, pts, pts_mask, cc.mover_escape_width_m, np.inf, lo, hi)[..., 0]
        extra = np.where(length >= cc.turn_clear_m, extra, 0.0)
    out = cmd.copy()
    out[..., 1] = cmd[..., 1] + extra / kin.k_omega
    return clip_command(out, kin)


class FollowerEscape:
    """A follower's way out of an APF local minimum (its slot straight behind an obstacle,
    a pocket between two): the leader's apf-escape vortex, on board every follower.

    Stuck = it moved less than ``cc.escape_min_progress_m`` over the last
    ``cc.escape_window_steps`` (the shared :class:`StagnationDetector`) while its formation
    pull is at least ``cc.escape_pull_m_s2`` and an obstacle repels it. Then, for
    ``cc.escape_hold_steps``, a tangential acceleration (``cc.escape_gain``·|F_avd| +
    ``cc.escape_floor_m_s2``)
    along the obstacle, on a side latched when it fires (the side the pull leans to; the
    other side when the last escape ended less than a window ago: that way did not lead
    out), so it cannot dither."""

    def __init__(self, cc: ConsensusConfig) -> None:
        self.cc = cc
        self.detector = StagnationDetector(cc.escape_window_steps, cc.escape_min_progress_m)
        self.hold = np.zeros(0, int)
        self.since = np.zeros(0, int)
        self.side = np.ones(0)

    def forget(self) -> None:
        """Start afresh (a follower that skipped its law)."""
        self.hold = np.zeros(0, int)

    def vortex(self, pos_m: np.ndarray, u_avd: np.ndarray, u_form: np.ndarray) -> np.ndarray:
        """The tangential acceleration (..., 2) to add this step (0 while not escaping)."""
        cc = self.cc
        shape = pos_m.shape[:-1]
        if self.hold.shape != shape:
            self.detector.reset(int(np.prod(shape)))
            self.hold = np.zeros(shape, int)
            self.since = np.full(shape, 1 << 30)
            self.side = np.ones(shape)
        stuck = self.detector.update(pos_m.reshape(-1, 2)).reshape(shape)
        repelled = norm(u_avd) > 0.0
        fire = stuck & repelled & (self.hold == 0) & (norm(u_form) >= cc.escape_pull_m_s2)
        ending = self.hold == 1
        vortex, self.hold, self.side = escape_vortex(fire, u_avd, u_form, self.hold, self.side, cc.escape_hold_steps,
                                                     cc.escape_gain, cc.escape_floor_m_s2,
                                                     flip=self.since < cc.escape_window_steps)
        self.since = np.where(fire, 1 << 30, np.where(ending, 0, self.since + 1))
        return vortex


def mover_sidestep(pos_m: np.ndarray, vel_m_s: np.ndarray, tracks: tuple, pts_m: np.ndarray, pts_mask: np.ndarray,
                   arena: tuple, cc: ConsensusConfig, kin: KinematicsConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """A multicopter follower's step out of a mover's path (CHOICE, ``cc.mover_sidestep``,
    docs/models.md "Airframes", session 13): (on (...,), its acceleration (..., 2)); None
    where no follower steps aside.

    ``tracks`` = (anchor rel (..., K, 2), radius (..., K), velocity V (..., K, 2), scans
    tracked (..., K), each sector's minimum (..., 72)) of :func:`uavbridge.step.mover_tracks`;
    ``pts_m`` / ``pts_mask`` (..., 72) its scan's sector points; ``arena`` = (min, max)
    (..., 2) its geofence or (None, None). A mover is a track known for ``track_min_scans``
    and faster than ``sidestep_mover_m_s``; its path is the band its body sweeps along V̂:
    across V̂ its body spans its sector points (and its circle, where one fits), and it is
    *upstream* while part of it lies behind the follower along V̂ and its front reaches the
    follower within ``sidestep_horizon_s``. A follower no faster than ``sidestep_speed_m_s``
    along V̂ whose disc is within ``sidestep_hold_m`` of that band of an upstream mover steps
    out across V̂ (holonomic: at once), toward the band's nearer edge where its scan (the
    other sectors) and geofence leave it the way free (a corridor ``sidestep_width_m``
    either side; else the other edge; neither: it does not step): its velocity servoes onto
    ``sidestep_clear_m`` outside the band across V̂ (at most ``sidestep_speed_max_m_s``) and
    0 along it, with time constant ``sidestep_tau_s``. The band's edge holds it there until
    the mover has passed; then its law takes it back to its slot."""
    c_rel, radius, vel, count, seg = tracks
    sp = np.linalg.norm(vel, axis=-1)
    mover = (count >= cc.track_min_scans) & (sp > cc.sidestep_mover_m_s)
    if not mover.any():
        return None
    k = mover.shape[-1]
    vh = vel / np.where(sp > 1e-9, sp, 1.0)[..., None]
    # slow along the mover's path (its speed across it is the step itself)
    mover &= np.abs(np.sum(vh * vel_m_s[..., None, :], axis=-1)) <= cc.sidestep_speed_m_s
    nh = np.stack([-vh[..., 1], vh[..., 0]], -1)  # across the path
    mine = (seg[..., None, :] == np.arange(k)[:, None]) & pts_mask[..., None, :]  # (..., K, 72)
    e = np.einsum("...kx,...sx->...ks", nh, pts_m)  # across V̂, of every sector point
    a = np.einsum("...kx,...sx->...ks", vh, pts_m)  # along V̂
    big = 1e9
    e_lo = np.min(np.where(mine, e, big), axis=-1)
    e_hi = np.max(np.where(mine, e, -big), axis=-1)
    a_lo = np.min(np.where(mine, a, big), axis=-1)
    a_hi = np.max(np.where(mine, a, -big), axis=-1)
    circ = radius > 0.0
    ce, ca = np.sum(nh * c_rel, axis=-1), np.sum(vh * c_rel, axis=-1)
    e_lo = np.where(circ, np.minimum(e_lo, ce - radius), e_lo)
    e_hi = np.where(circ, np.maximum(e_hi, ce + radius), e_hi)
    a_lo = np.where(circ, np.minimum(a_lo, ca - radius), a_lo)
    a_hi = np.where(circ, np.maximum(a_hi, ca + radius), a_hi)
    rr = kin.vehicle_radius_m
    # the follower's clearance outside the band (negative: inside it), to either edge
    out_hi, out_lo = -e_hi - rr, e_lo - rr  # stepping to +n̂ leaves the band past e_hi, to −n̂ past e_lo
    clear = np.maximum(out_hi, out_lo)
    t_arr = np.maximum(-a_hi - rr, 0.0) / np.where(sp > 1e-9, sp, 1.0)
    upstream = mover & (a_lo < rr) & (t_arr <= cc.sidestep_horizon_s)
    threat = upstream & (clear < cc.sidestep_hold_m)
    if not threat.any():
        return None
    # the mover that arrives first
    j = np.argmin(np.where(threat, t_arr, np.inf), axis=-1)
    on = np.take_along_axis(threat, j[..., None], -1)[..., 0]

    def pick(q: np.ndarray) -> np.ndarray:
        return np.take_along_axis(q, j[..., None], -1)[..., 0]

    nj = np.take_along_axis(nh, j[..., None, None].repeat(2, -1), axis=-2)[..., 0, :]
    hi_need, lo_need = cc.sidestep_clear_m - pick(out_hi), cc.sidestep_clear_m - pick(out_lo)  # to move, m
    dirs = np.stack([nj, -nj], axis=-2)  # (..., 2, 2): +n̂ (past e_hi), −n̂ (past e_lo)
    need = np.stack([hi_need, lo_need], -1)
    own = np.take_along_axis(mine, j[..., None, None].repeat(mine.shape[-1], -1), axis=-2)[..., 0, :]
    others = pts_mask & ~own  # the rest of its scan: where it can go
    free = free_length(pos_m, dirs, pts_m, others, cc.sidestep_width_m, np.inf, arena[0], arena[1])
    fits = free >= np.maximum(need, 0.0)
    pref = np.where(need[..., 0] <= need[..., 1], 0, 1)
    alt = 1 - pref
    side = np.where(np.take_along_axis(fits, pref[..., None], -1)[..., 0], pref,
                    np.where(np.take_along_axis(fits, alt[..., None], -1)[..., 0], alt, -1))
    on &= side >= 0
    if not on.any():
        return None
    side = np.maximum(side, 0)
    d = np.take_along_axis(dirs, side[..., None, None].repeat(2, -1), axis=-2)[..., 0, :]
    go = np.maximum(np.take_along_axis(need, side[..., None], -1)[..., 0], 0.0)
    v_across = np.minimum(go / cc.sidestep_tau_s, cc.sidestep_speed_max_m_s)
    v_des = d * v_across[..., None]  # and nothing along the path
    u = clip_norm((v_des - vel_m_s) / cc.sidestep_tau_s, kin.multicopter.acc_max_m_s2)
    return on, np.where(on[..., None], u, 0.0)


def follower_control(
    state_i: np.ndarray,
    p_j: np.ndarray, v_j: np.ndarray, off_j: np.ndarray, w_ij: np.ndarray, off_i: np.ndarray,
    rel_m: np.ndarray, mask: np.ndarray,
    p_o: np.ndarray, v_o: np.ndarray, o_mask: np.ndarray,
    cc: ConsensusConfig, kin: KinematicsConfig,
    obs_closing_m_s: np.ndarray | None = None,
    escape: FollowerEscape | None = None,
    guide: tuple[np.ndarray, np.ndarray] | None = None,
    free: tuple | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A follower's whole control law: returns (u (..., 2) m/s^2, cmd (..., 2) [a_c, ω_c]).

    state_i (..., 4) own state; p_j/v_j/off_j (..., J, 2) + w_ij (..., J) its topology
    neighbours (leader: w = d_i, offset 0) and off_i (..., 2) its δ_i0; rel_m/mask (..., K)
    its perceived obstacle points and obs_closing_m_s (..., K) their own closing speeds
    (None: static); p_o/v_o (..., L, 2) + o_mask every other vehicle heard; ``escape`` the
    followers' :class:`FollowerEscape` memory (None, or ``cc.escape`` off: no escape);
    ``guide`` = (u (..., 2), on (...,)): a guidance acceleration that replaces the formation
    pull where on (the leader's trail, :class:`uavbridge.models.trail.LeaderTrail`);
    ``free`` = (its scan's points (..., S, 2), mask (..., S), arena_min, arena_max (..., 2)
    or None): where it can fly, for :func:`mover_escape` (None: no mover escape).

    u = clip(clip(eq 21, u_form_max) + F_avd + damping + separation + damping, u_max)
    """
    p_i = state_i[..., :2]
    v_i = velocity_ned(state_i)
    u_form = clip_norm(consensus_accel(p_i, v_i, off_i, p_j, v_j, off_j, w_ij, cc.k_p, cc.k_v), cc.u_form_max_m_s2)
    if guide is not None:
        u_form = np.where(guide[1][..., None], guide[0], u_form)
    u_avd, mags = obstacle_repulsion(rel_m, mask, cc, v_i, obs_closing_m_s)
    vortex = escape.vortex(p_i, u_avd, u_form) if escape is not None and cc.escape else None
    flee = None
    if cc.mover_escape and free is not None and obs_closing_m_s is not None:
        flee = mover_escape(p_i, rel_m, mask, obs_closing_m_s, free, cc, kin)
    if flee is not None:
        # a mover threatens: the formation pull may not hold the follower against its way out
        threat, on, j, d = flee
        back = np.minimum(np.sum(u_form * d, axis=-1, keepdims=True), 0.0)
        u_form = np.where(threat[..., None], u_form - back * d, u_form)
    if flee is not None and np.any(on):
        # boxed in straight away from it: that mover's repulsion is turned onto the way out
        mag = np.take_along_axis(mags, j[..., None], axis=-1)[..., 0]
        r = np.take_along_axis(rel_m, j[..., None, None].repeat(2, -1), axis=-2)[..., 0, :]
        rn = np.linalg.norm(r, axis=-1, keepdims=True)
        u_avd = np.where(on[..., None], u_avd + mag[..., None] * r / np.where(rn > 1e-9, rn, 1.0), u_avd)
        u_avd = rotate(u_avd, cc.avoid_deflection_rad * tangent_side(u_avd, u_form))
        u_avd = np.where(on[..., None], u_avd + np.maximum(mag, cc.mover_escape_floor_m_s2)[..., None] * d, u_avd)
    else:
        u_avd = rotate(u_avd, cc.avoid_deflection_rad * tangent_side(u_avd, u_form))
    if vortex is not None:
        u_avd = u_avd + vortex
    if guide is not None and np.any(guide[1]):
        # on the trail (known free where the leader flew): static obstacles steer it, never
        # stop it: their repulsion's component against the trail's direction is dropped; a
        # mover's (closing faster than trail_static_m_s) is kept whole
        static = mask if obs_closing_m_s is None else mask & (obs_closing_m_s <= cc.trail_static_m_s)
        g_n = norm(guide[0], keepdims=True)
        g_hat = guide[0] / np.where(g_n > 1e-9, g_n, 1.0)
        u_static = obstacle_accel(rel_m, static, cc, v_i, obs_closing_m_s)
        back = np.minimum((u_static * g_hat).sum(axis=-1, keepdims=True), 0.0)
        u_avd = np.where(guide[1][..., None], u_avd - back * g_hat, u_avd)
    rel_v = np.broadcast_to(v_i[..., None, :], rel_m.shape)
    if obs_closing_m_s is not None:  # a mover closing in adds its speed along the line of sight
        rho = norm(rel_m, keepdims=True)
        rel_v = rel_v + obs_closing_m_s[..., None] * rel_m / np.where(rho > 1e-9, rho, 1.0)
    u_avd = u_avd + approach_damping(rel_m, mask, rel_v, cc.rho0_follower_m, cc.k_damp_obstacle)
    u_sep = separation_accel(p_i, p_o, o_mask, cc, kin, v_i[..., None, :] - v_o)
    rel_o = p_o - p_i[..., None, :]
    u_sep = u_sep + approach_damping(rel_o, o_mask, v_i[..., None, :] - v_o,
                                     cc.separation_range_m + 2.0 * kin.vehicle_radius_m, cc.k_damp_separation)
    u = clip_norm(u_form + u_avd + u_sep, cc.u_max_m_s2)
    cmd = accel_to_command(state_i, u, kin, cc.v_turn_min_m_s)
    if cc.turn_gain > 1.0:
        # with turn_when_repelled off, no extra turn while an obstacle or a mover repels it
        off = None if cc.turn_when_repelled else np.any(mags > 0.0, axis=-1)
        cmd = turn_boost(state_i, u_form, cmd, cc, kin, free, off)
    # speed cap: never accelerate past v_follower_max (eq 3's clip then holds it there)
    cmd[..., 0] = np.minimum(cmd[..., 0], (cc.v_follower_max_m_s - state_i[..., 3]) / kin.k_a)
    return u, cmd


def leader_separation_force(state_l: np.ndarray, p_o: np.ndarray, v_o: np.ndarray, o_mask: np.ndarray,
                            cc: ConsensusConfig, kin: KinematicsConfig) -> np.ndarray:
    """The leader's own separation from the vehicles it hears, in field units (..., 2):
    leader_separation_scale x separation_accel (with look-ahead on the closing speed)."""
    p = state_l[..., :2]
    v = velocity_ned(state_l)
    return cc.leader_separation_scale * separation_accel(p, p_o, o_mask, cc, kin, v[..., None, :] - v_o)


def formation_pace(p_l: np.ndarray, p_f: np.ndarray, off_rel: np.ndarray, mask: np.ndarray,
                   cc: ConsensusConfig, obstacle_m: np.ndarray | None = None,
                   goal_m: np.ndarray | None = None) -> np.ndarray:
    """The leader's speed factor (...,) from its followers: p_l (..., 2) the leader, p_f
    (..., L, 2) the followers heard with their slots off_rel (..., L, 2) relative to the
    leader and mask (..., L): clip(1 − (e − e_lo)/(e_hi − e_lo), pace_min, 1) on the largest
    slot error e (1 with no follower heard, and wherever the leader's nearest perceived
    obstacle ``obstacle_m`` (...,) is nearer than ``cc.pace_clear_m``: a leader is never
    slowed near an obstacle, where its policy flies at its own pace; and 1 wherever the
    leader is farther than ``cc.pace_goal_m`` from its goal ``goal_m`` (..., 2): it waits
    for its formation on the final approach only)."""
    err = norm(p_f - (p_l[..., None, :] + off_rel))
    e = np.max(np.where(mask, err, 0.0), axis=-1, initial=0.0)
    span = max(cc.pace_error_hi_m - cc.pace_error_lo_m, 1e-9)
    pace = np.clip(1.0 - (e - cc.pace_error_lo_m) / span, cc.pace_min, 1.0)
    if obstacle_m is not None:
        pace = np.where(np.asarray(obstacle_m) < cc.pace_clear_m, 1.0, pace)
    if goal_m is not None and cc.pace_goal_m < np.inf:
        pace = np.where(norm(np.asarray(goal_m) - p_l) > cc.pace_goal_m, 1.0, pace)
    return pace


def turn_pace(state_l: np.ndarray, v_des: np.ndarray, on: np.ndarray, cc: ConsensusConfig,
              kin: KinematicsConfig) -> np.ndarray:
    """The leader's desired velocity (..., 2) with its turn bounded where ``on`` (...,)
    (CHOICE, ``cc.turn_lat_max_m_s2``; docs/models.md "The final turn"): a unicycle that
    servoes its heading onto v_des turns at Ω = min(Ω_max, k_ψ|e|) (e: v_des's angle off
    its heading ψ), its lateral acceleration v·Ω; where that exceeds a = turn_lat_max, v_des
    is turned back toward ψ until k_ψ|e'| = a / v (so Ω ≤ a / v) and its speed is capped at
    max(turn_v_min, a / Ω) (Ω of the unbounded turn): it slows into the turn its followers,
    whose lateral acceleration the law caps at u_form_max, can fly with it."""
    psi = state_l[..., 2]
    v = state_l[..., 3]
    speed = norm(v_des)
    psi_d = np.arctan2(v_des[..., 1], v_des[..., 0])
    e = np.arctan2(np.sin(psi_d - psi), np.cos(psi_d - psi))
    a = cc.turn_lat_max_m_s2
    omega = np.minimum(kin.omega_max_rad_s, kin.k_heading * np.abs(e))
    on = on & (speed > 1e-6) & (v * omega > a)
    if not np.any(on):
        return v_des
    e_max = a / (np.maximum(v, 1e-6) * kin.k_heading)
    e_new = np.clip(e, -e_max, e_max)
    cap = np.maximum(cc.turn_v_min_m_s, a / np.maximum(omega, 1e-9))
    s_new = np.minimum(speed, cap)
    out = np.stack([s_new * np.cos(psi + e_new), s_new * np.sin(psi + e_new)], axis=-1)
    return np.where(on[..., None], out, v_des)
