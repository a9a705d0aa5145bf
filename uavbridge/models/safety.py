"""The safety filter every vehicle flies: a braking-distance barrier on [a_c, ω_c] (CHOICE).

A command [a_c, ω_c] of any law (the formation's, the policy's) is kept when it is safe,
otherwise replaced by the safe command nearest to it. "Safe" is a discrete-time
control-barrier condition on the *stopping path*: after this step's turn (heading ψ') and
speed change (speed v'), the vehicle can still brake at a_max in a straight line to a stop
without coming within a margin of any hazard it knows of. Its stopping distance from v' is
bounded by

    s(v') = v'·Δt + v'² / (2 a_max)                   (eq 3's discrete braking, a_c = −a_max)

and for a hazard in the unit direction r̂ (from the vehicle) with budget b, the barrier is

    h = b − s(v')·c ≥ 0,   c = max(0, t̂(ψ')·r̂)

(c is the share of the stopping path that goes toward the hazard: for a convex obstacle
the distance to it can shrink by no more than the path's projection on the direction to
its nearest point). The budgets:

* perceived obstacle point at range ρ (the nearest point of a run of OBSTACLE_DISTANCE
  returns): b = ρ − R − margin_obstacle, with c widened by the sector's half-width;
* another vehicle heard over Zenoh at disc gap g with velocity v_j (reciprocal split):
  b = (g − margin_vehicle)/2 − s(|v_j|)·c_j, where c_j = t̂_j·(−r̂) is the other's own
  stopping path toward this vehicle (negative when it flies away): each vehicle takes half
  the gap, and the stopping path of a vehicle flying away from it is credited.

Every hazard bounds the speed only, so for one heading they never conflict: v' is the
smallest bound (v_safe), the nominal speed when it is below. If even full braking
(v − a_max Δt) breaks a barrier at the nominal turn rate, the filter tries turn rates
across [−Ω_max, Ω_max] and keeps the feasible one nearest the nominal; when none is
feasible it takes the one with the most slack and brakes at a_max. A vehicle whose filter
ignores obstacles (the leader, by default) is never turned, only braked. The output is always
within |a_c| ≤ a_max, |ω_c| ≤ Ω_max / K_ω and v' ≤ v_max; a command the filter does not
need to touch is returned bit for bit.

A multicopter (``kin.airframe``) commands its NED acceleration [a_n, a_e] instead; its
barrier is the same on the stopping path along its next velocity v' = v + a·Δt, whose length
adds the jerk ramp to full braking (:func:`_braking`), and the safe command is searched among
next velocities within a_max·Δt of v (:func:`_holonomic_filter`).
"""

from __future__ import annotations

import functools

import numpy as np

from uavbridge.config import MULTICOPTER, KinematicsConfig, SafetyConfig, SensorConfig
from uavbridge.models.airframe import clip_norm
from uavbridge.models.kinematics import HEADING, SPEED, clip_command, norm, velocity_ned


def _braking(kin: KinematicsConfig) -> tuple[float, float, float]:
    """(T, a, s0): the stopping path is s(v) = v·T + v²/(2a) + s0 (s0 for v > 0 only) for
    ``kin``'s airframe. The unicycle: T = Δt, a = a_max, s0 = 0 (eq 3 brakes at once). A
    multicopter (CHOICE): its acceleration is jerk-limited (j), so full braking along the
    velocity starts after the ramp from whatever acceleration it flies, at worst full
    acceleration a toward the hazard: t_r = 2a/j, T = Δt + t_r, and the speed it gains and
    sheds again on the ramp adds s0 = (2/3) a³/j²."""
    if kin.airframe == MULTICOPTER:
        mc = kin.multicopter
        a, j = mc.acc_max_m_s2, mc.jerk_max_m_s3
        return kin.dt_s + 2.0 * a / j, a, 2.0 * a ** 3 / (3.0 * j * j)
    return kin.dt_s, kin.a_max_m_s2, 0.0


def stopping_distance(v_m_s: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
    """s(v) = v·T + v²/(2 a) + s0: the distance a vehicle flying v this step covers until it
    stops, braking at a from the next step on (the unicycle: T = Δt, a = a_max, s0 = 0, an
    upper bound of eq 3's discrete stop; a multicopter adds its jerk ramp, :func:`_braking`)."""
    t, a, s0 = _braking(kin)
    v = np.maximum(np.asarray(v_m_s, float), 0.0)
    return v * t + v * v / (2.0 * a) + np.where(v > 0.0, s0, 0.0)


def stopping_distance_known(v_m_s: np.ndarray, a_along_m_s2: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
    """s(v, a) of a multicopter that knows its acceleration a along its velocity (its own
    telemetry's estimate, :class:`uavbridge.models.airframe.AccelEstimate`): it flies v this
    step, then brakes along its velocity from the next step on, its acceleration ramping at
    j from a to −a_max (t₁ = (a + a_max)/j) and held there until rest:
    s = vΔt + v t₁ + a t₁²/2 − j t₁³/6 + v₁²/(2 a_max), v₁ = v + a t₁ − j t₁²/2, or, when the
    speed runs out inside the ramp (v₁ < 0), the ramp's distance up to its root. a = a_max
    gives :func:`stopping_distance`'s worst case."""
    mc = kin.multicopter
    a_m, j = mc.acc_max_m_s2, mc.jerk_max_m_s3
    v = np.maximum(np.asarray(v_m_s, float), 0.0)
    a = np.maximum(np.asarray(a_along_m_s2, float), -a_m)
    t1 = (a + a_m) / j
    v1 = v + a * t1 - 0.5 * j * t1 * t1
    full = v * t1 + 0.5 * a * t1 * t1 - j * t1 ** 3 / 6.0 + np.maximum(v1, 0.0) ** 2 / (2.0 * a_m)
    ts = (a + np.sqrt(a * a + 2.0 * j * v)) / j
    inside = v * ts + 0.5 * a * ts * ts - j * ts ** 3 / 6.0
    return v * kin.dt_s + np.where(v1 >= 0.0, full, inside)


def speed_for_distance(s_m: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
    """The largest v with s(v) ≤ s_m (0 for s_m ≤ s0): inverse of :func:`stopping_distance`."""
    t, a, s0 = _braking(kin)
    s = np.maximum(np.asarray(s_m, float) - s0, 0.0)
    return a * (np.sqrt(t * t + 2.0 * s / a) - t)


@functools.lru_cache(maxsize=64)
def _turn_rates(w_lim: float, n_turn: int) -> np.ndarray:
    """The candidate turn rates np.linspace(−w_lim, w_lim, n_turn), made once per pair
    (read-only: shared by every call)."""
    out = np.linspace(-w_lim, w_lim, n_turn)
    out.flags.writeable = False
    return out


def _hazards(state: np.ndarray, obs_rel: np.ndarray | None, obs_mask: np.ndarray | None,
             p_o: np.ndarray | None, v_o: np.ndarray | None, o_mask: np.ndarray | None,
             sf: SafetyConfig, kin: KinematicsConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Directions r̂ (..., H, 2), budgets b (..., H), widening half-angles (..., H) and mask
    (..., H) of every hazard a vehicle knows of (obstacle points, then vehicles)."""
    lead = state.shape[:-1]
    dirs, budgets, widen, masks = [], [], [], []
    if obs_rel is not None:
        rho = norm(obs_rel)
        safe = np.where(rho > 1e-9, rho, 1.0)
        dirs.append(obs_rel / safe[..., None])
        budgets.append(rho - kin.vehicle_radius_m - sf.margin_obstacle_m)
        widen.append(np.full(rho.shape, np.deg2rad(sf.sector_half_width_deg)))
        masks.append(np.asarray(obs_mask, bool) & (rho > 1e-9))
    if p_o is not None:
        rel = p_o - state[..., None, :2]
        dist = norm(rel)
        safe = np.where(dist > 1e-9, dist, 1.0)
        r_hat = rel / safe[..., None]
        sp_o = norm(v_o)
        c_o = -(v_o * r_hat).sum(axis=-1) / np.where(sp_o > 1e-9, sp_o, 1.0)  # the other's path toward us
        gap = dist - 2.0 * kin.vehicle_radius_m
        dirs.append(r_hat)
        budgets.append(0.5 * (gap - sf.margin_vehicle_m) - stopping_distance(sp_o, kin) * c_o)
        widen.append(np.zeros(dist.shape))
        masks.append(np.asarray(o_mask, bool) & (dist > 1e-9))
    if not dirs:
        z = np.zeros(lead + (0,))
        return np.zeros(lead + (0, 2)), z, z, z.astype(bool)
    return (np.concatenate(dirs, axis=-2), np.concatenate(budgets, axis=-1), np.concatenate(widen, axis=-1),
            np.concatenate(masks, axis=-1))


def _widening(widen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(cos, sin) (..., 1, H) of the hazards' widening half-angles (..., H), as
    :func:`_path_share` reads them (taken once for the many calls of :func:`_jerk_filter`)."""
    return np.cos(widen)[..., None, :], np.sin(widen)[..., None, :]


def _path_share(psi_next: np.ndarray, dirs: np.ndarray, widening: tuple[np.ndarray, np.ndarray],
                mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(c, ahead) (..., C, H): the share c of a straight stopping path along each candidate
    heading psi_next (..., C) that goes toward each hazard (widened: :func:`_widening`), and
    where c > 0."""
    t = np.empty(np.shape(psi_next) + (2,))  # (..., C, 2)
    t[..., 0], t[..., 1] = np.cos(psi_next), np.sin(psi_next)
    cos_a = np.einsum("...cx,...hx->...ch", t, dirs).clip(-1.0, 1.0)  # (..., C, H)
    # cos(max(angle − widen, 0)): 1 inside the widening, else the cosine of the difference
    cw, sw = widening
    c = np.where(cos_a >= cw, 1.0, cos_a * cw + np.sqrt(1.0 - cos_a * cos_a) * sw)
    return c, mask[..., None, :] & (c > 1e-9)


def _safe_speed(psi_next: np.ndarray, dirs: np.ndarray, budgets: np.ndarray, widen: np.ndarray,
                mask: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
    """v_safe (..., C) for candidate headings psi_next (..., C): the largest speed whose
    stopping path keeps every barrier h ≥ 0 (inf when nothing is ahead)."""
    c, ahead = _path_share(psi_next, dirs, _widening(widen), mask)
    limit = np.where(ahead, budgets[..., None, :] / np.where(ahead, c, 1.0), np.inf)
    s_max = np.min(limit, axis=-1, initial=np.inf)
    finite = np.isfinite(s_max)
    return np.where(finite, speed_for_distance(np.where(finite, s_max, 0.0), kin), np.inf)


def safety_filter(state: np.ndarray, cmd: np.ndarray, kin: KinematicsConfig, sf: SafetyConfig,
                  obs_rel: np.ndarray | None = None, obs_mask: np.ndarray | None = None,
                  p_o: np.ndarray | None = None, v_o: np.ndarray | None = None,
                  o_mask: np.ndarray | None = None, turns: bool = True,
                  accel_m_s2: np.ndarray | None = None, obs_closing_m_s: np.ndarray | None = None,
                  pair_vehicles: bool = False) -> np.ndarray:
    """The safe [a_c, ω_c] (..., 2) nearest ``cmd`` for vehicles in (onboard) ``state`` (..., 4).

    ``obs_rel``/``obs_mask`` (..., K, 2)/(..., K): perceived obstacle points (None: ignore
    obstacles); ``p_o``/``v_o``/``o_mask`` (..., L, 2)/(..., L): the other vehicles heard
    (None: ignore vehicles). ``turns`` False: the nominal turn rate is always kept and the
    filter only brakes (a vehicle that ignores obstacles here must not be steered into
    one). ``accel_m_s2`` (..., 2): a multicopter's own acceleration as its telemetry gives
    it (None: unknown, the worst case is assumed; the unicycle ignores it);
    ``obs_closing_m_s`` (..., K): the obstacle points' closing speeds (None: static; used
    with ``accel_m_s2`` only, :func:`_jerk_filter`); ``pair_vehicles`` (a multicopter that
    knows its acceleration only): the vehicles heard are kept clear of by the pair's closest
    approach while both brake (:func:`_pair_slack`) instead of the reciprocal budgets. See the
    module docstring for the barrier."""
    state = np.asarray(state, float)
    cmd = np.asarray(cmd, float)
    if not sf.enabled:
        return cmd
    by_pair = pair_vehicles and kin.airframe == MULTICOPTER and accel_m_s2 is not None and p_o is not None
    dirs, budgets, widen, mask = _hazards(state, obs_rel, obs_mask, *((None,) * 3 if by_pair else (p_o, v_o, o_mask)),
                                          sf, kin)
    pair = None  # (relative positions, velocities, mask) of the vehicles the pair barrier keeps clear of
    if by_pair and np.asarray(o_mask, bool).any():
        pair = (p_o - state[..., None, :2], np.asarray(v_o, float), np.asarray(o_mask, bool))
    if (mask.shape[-1] == 0 or not mask.any()) and pair is None:
        return cmd
    if kin.airframe == MULTICOPTER and accel_m_s2 is not None:
        closing = np.zeros(mask.shape)
        if obs_closing_m_s is not None and obs_rel is not None:
            closing[..., :obs_rel.shape[-2]] = obs_closing_m_s
        return _jerk_filter(state, cmd, np.asarray(accel_m_s2, float), kin, sf, dirs, budgets, widen, mask, turns,
                            closing, pair)
    if kin.airframe == MULTICOPTER:
        return _holonomic_filter(state, cmd, kin, sf, dirs, budgets, widen, mask, turns)
    nominal = clip_command(cmd, kin)
    v = state[..., SPEED]
    psi = state[..., HEADING]
    w_lim = kin.omega_max_rad_s / kin.k_omega
    v_lo = (v - kin.a_max_m_s2 * kin.k_a).clip(kin.v_min_m_s, kin.v_max_m_s)  # full braking
    v_nom = (v + kin.k_a * nominal[..., 0]).clip(kin.v_min_m_s, kin.v_max_m_s)

    def turned(w: np.ndarray) -> np.ndarray:
        return psi[..., None] + (kin.k_omega * w).clip(-kin.omega_max_rad_s, kin.omega_max_rad_s) * kin.dt_s

    v_safe0 = _safe_speed(turned(nominal[..., 1:2]), dirs, budgets, widen, mask, kin)[..., 0]
    if np.all((v_safe0 >= v_lo) & (v_nom <= v_safe0) & ~np.isnan(nominal[..., 1])):
        return cmd  # the nominal turn feasible and its speed within the bound in every row: `keep` below
    n_turn = sf.turn_candidates
    cand_w = np.concatenate([nominal[..., 1:2], np.broadcast_to(_turn_rates(w_lim, n_turn),
                                                                 v.shape + (n_turn,))], axis=-1)  # (..., C)
    v_safe = np.concatenate([v_safe0[..., None], np.full(v.shape + (n_turn,), -np.inf)], axis=-1)
    stuck = (v_safe0 < v_lo) & turns  # the nominal turn cannot be made safe: try the others (rare)
    if stuck.any():
        v_safe[stuck, 1:] = _safe_speed(turned(cand_w[..., 1:])[stuck], dirs[stuck], budgets[stuck], widen[stuck],
                                        mask[stuck], kin)
    feasible = v_safe >= v_lo[..., None]
    # pick: the nominal turn if feasible, else the feasible turn nearest it, else most slack
    dist_w = np.abs(cand_w - nominal[..., 1:2]) + np.where(feasible, 0.0, np.inf)
    dist_w[..., 0] = np.where(feasible[..., 0], -1.0, np.inf)
    any_ok = feasible.any(axis=-1)
    pick = np.where(any_ok, np.argmin(dist_w, axis=-1), np.argmax(v_safe - v_lo[..., None], axis=-1))
    w_pick = np.take_along_axis(cand_w, pick[..., None], axis=-1)[..., 0]
    vs_pick = np.take_along_axis(v_safe, pick[..., None], axis=-1)[..., 0]
    v_new = np.where(any_ok, np.clip(np.minimum(v_nom, vs_pick), v_lo, None), v_lo)
    out = clip_command(np.stack([(v_new - v) / kin.k_a, w_pick], axis=-1), kin)
    # untouched where the nominal turn is feasible and its speed is within the bound
    keep = any_ok & (pick == 0) & (v_nom <= vs_pick)
    return np.where(keep[..., None], cmd, out)


def fence_points(pos_m: np.ndarray, rel_m: np.ndarray, mask: np.ndarray, arena_min_m: np.ndarray,
                 arena_max_m: np.ndarray, sensor: SensorConfig) -> tuple[np.ndarray, np.ndarray]:
    """A leader's obstacle points (..., K, 2) + mask with its geofence's four walls
    appended (..., K + 4): the nearest point of each wall, relative to ``pos_m`` (..., 2),
    where it is within the sensor's range (the leader knows its fence, docs/models.md
    "Geofence"; a clipped leader is out of bounds, so a wall is a hazard like a surface)."""
    pos = np.asarray(pos_m, float)
    lo = np.broadcast_to(np.asarray(arena_min_m, float), pos.shape) - pos  # (..., 2) to the S / W walls
    hi = np.broadcast_to(np.asarray(arena_max_m, float), pos.shape) - pos  # to the N / E walls
    walls = np.zeros(pos.shape[:-1] + (4, 2))  # S, N, W, E: (lo_n, 0), (hi_n, 0), (0, lo_e), (0, hi_e)
    walls[..., 0, 0], walls[..., 1, 0] = lo[..., 0], hi[..., 0]
    walls[..., 2, 1], walls[..., 3, 1] = lo[..., 1], hi[..., 1]
    near = norm(walls) <= sensor.range_m
    return np.concatenate([rel_m, walls], axis=-2), np.concatenate([np.asarray(mask, bool), near], axis=-1)


def _holonomic_filter(state: np.ndarray, cmd: np.ndarray, kin: KinematicsConfig, sf: SafetyConfig,
                      dirs: np.ndarray, budgets: np.ndarray, widen: np.ndarray, mask: np.ndarray,
                      turns: bool) -> np.ndarray:
    """The barrier for a multicopter, whose command is its NED acceleration [a_n, a_e]
    (CHOICE, docs/models.md "Safety filter"): the candidate next velocity v' = v + a·Δt must
    keep h = b − s(|v'|)·c(v̂') ≥ 0, the stopping path along v' (a holonomic vehicle brakes
    in a straight line along its velocity). Kept bit for bit when the nominal v' does;
    otherwise the feasible candidate nearest the nominal v': the nominal direction at the
    safe speed (when reachable within a_max·Δt), braking along the velocity, and (with
    ``turns``) ``2 × turn_candidates`` full-acceleration changes around the disc of
    reachable velocities; none feasible: the one with the most slack."""
    mc = kin.multicopter
    dt = kin.dt_s
    reach = mc.acc_max_m_s2 * dt
    v = velocity_ned(state)
    v_nom = clip_norm(v + clip_norm(cmd, mc.acc_max_m_s2) * dt, mc.v_max_m_s)

    def v_safe(vel: np.ndarray, rows) -> np.ndarray:
        """(n, C) speed bound along each candidate velocity (..., C, 2) of the rows."""
        psi = np.arctan2(vel[..., 1], vel[..., 0])
        return _safe_speed(psi, dirs[rows], budgets[rows], widen[rows], mask[rows], kin)

    lead = v.shape[:-1]
    every = (slice(None),) * len(lead)
    bound0 = v_safe(v_nom[..., None, :], every)[..., 0]
    speed0 = norm(v_nom)
    bad = speed0 > bound0
    if not bad.any():
        return cmd
    vb, nb, b0 = v[bad], v_nom[bad], bound0[bad]  # (n, 2)
    n = vb.shape[0]
    d_nom = nb / np.maximum(speed0[bad], 1e-12)[:, None]
    scaled = d_nom * np.minimum(speed0[bad], b0)[:, None]
    brake = vb - clip_norm(vb, reach)
    cands = [scaled[:, None], brake[:, None]]
    if turns:
        phi = np.linspace(0.0, 2.0 * np.pi, 2 * sf.turn_candidates, endpoint=False)
        ring = np.stack([np.cos(phi), np.sin(phi)], axis=-1) * reach
        cands.append(clip_norm(vb[:, None, :] + ring[None], mc.v_max_m_s))
    cand = np.concatenate(cands, axis=1)  # (n, C, 2)
    sp = norm(cand)
    bound = v_safe(cand, bad)
    reachable = norm(cand - vb[:, None, :]) <= reach * (1.0 + 1e-9)
    ok = (sp <= bound) & reachable
    near = np.where(ok, norm(cand - nb[:, None, :]), np.inf)
    slack = np.where(reachable, bound - sp, -np.inf)
    pick = np.where(ok.any(axis=-1), np.argmin(near, axis=-1), np.argmax(slack, axis=-1))
    chosen = cand[np.arange(n), pick]
    out = np.array(cmd, dtype=float, copy=True)
    out[bad] = clip_norm((chosen - vb) / dt, mc.acc_max_m_s2)
    return out


def _jerk_filter(state: np.ndarray, cmd: np.ndarray, accel: np.ndarray, kin: KinematicsConfig, sf: SafetyConfig,
                 dirs: np.ndarray, budgets: np.ndarray, widen: np.ndarray, mask: np.ndarray,
                 turns: bool, closing: np.ndarray,
                 pair: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """The barrier of a multicopter that knows its acceleration a₀ (CHOICE, docs/models.md
    "Safety filter"). Its velocity loop moves the acceleration by at most jΔt a step, so this
    step it flies a₁ = clip(a₀ + clip(a − a₀, jΔt), a_max) whatever it commands, and
    v' = v + a₁Δt must keep h = b − s(|v'|, a_e)·c(v̂') ≥ 0 (:func:`stopping_distance_known`)
    with a_e = |a₁ + a_max v̂'| − a_max, the distance in acceleration from a₁ to full braking
    less a_max (≥ a₁'s share along v̂': a ramp at j that reaches full braking no sooner).
    Kept bit for bit when the nominal's a₁ does; otherwise the feasible a₁ nearest the
    nominal's among: the largest step from the ramp toward full braking (the brake) toward
    the nominal's a₁, the brake, and (with ``turns``) ``2 × turn_candidates`` changes at jΔt
    and jΔt/2 around a₀; none feasible: among those that keep the stopping barriers the one
    that flees the movers best (a mover's barrier is a horizon, an obstacle's is physical),
    else the most slack of the stopping barriers. The command sent is the chosen a₁ itself
    (within jΔt of a₀: the loop flies it). ``pair`` = (positions relative to the vehicle
    (..., L, 2), velocities (..., L, 2), mask (..., L)) of the vehicles heard, kept clear of
    by :func:`_pair_slack` among the movers' barriers (a horizon: the others' filters keep
    clear of this vehicle too) instead of the reciprocal budgets in ``dirs``/``budgets``."""
    mc = kin.multicopter
    dt = kin.dt_s
    a_m = mc.acc_max_m_s2
    dj = mc.jerk_max_m_s3 * dt
    v = velocity_ned(state)
    a0 = clip_norm(np.broadcast_to(accel, v.shape), a_m)

    def realised(a_cmd: np.ndarray, a_prev: np.ndarray) -> np.ndarray:
        return clip_norm(a_prev + clip_norm(a_cmd - a_prev, dj), a_m)

    def hazards_of(rows) -> tuple:
        """What :func:`slacks` reads of the rows, taken once per set of rows (it is called
        fifteen times a filter call: the nominal, the brake, the bisection, the candidates)."""
        w = closing[rows][..., None, :]  # a mover: away at its closing speed within the horizon
        movers = bool(np.any(w > 0.0))
        return (v[rows][..., None, :], dirs[rows], budgets[rows][..., None, :], _widening(widen[rows]), mask[rows], w,
                movers, mask[rows][..., None, :] & (w > 0.0) if movers else None,
                None if pair is None else tuple(x[rows] for x in pair))

    def slack(a1: np.ndarray, hz: tuple) -> np.ndarray:
        """(n, C) min over hazards of h for the accelerations a1 (n, C, 2) of the rows."""
        return np.minimum(*slacks(a1, hz))

    def slacks(a1: np.ndarray, hz: tuple) -> tuple[np.ndarray, np.ndarray]:
        """(n, C) each: the stopping barriers' min h and the movers' and the pair's (inf where none)."""
        v_rows, dirs_r, budgets_r, widening, mask_r, w, movers, flees, pair_r = hz
        vn = clip_norm(v_rows + a1 * dt, mc.v_max_m_s)
        sp = norm(vn)
        v_hat = vn / np.where(sp > 1e-9, sp, 1.0)[..., None]
        a_e = np.where(sp > 1e-9, norm(a1 + a_m * v_hat) - a_m, norm(a1))
        stop = stopping_distance_known(sp, a_e, kin)
        c, ahead = _path_share(np.arctan2(vn[..., 1], vn[..., 0]), dirs_r, widening, mask_r)
        h = np.where(ahead & (sp[..., None] > 0.0), budgets_r - stop[..., None] * c, np.inf)
        hard = np.min(h, axis=-1, initial=np.inf)
        soft = np.full(hard.shape, np.inf) if pair_r is None else \
            _pair_slack(stopping_distance(sp, kin)[..., None] * v_hat, *pair_r, sf, kin)
        if not movers:
            return hard, soft
        away = -np.einsum("...cx,...hx->...ch", vn, dirs_r)
        flee = budgets_r - stop[..., None] * np.maximum(c, 0.0) \
            - sf.mover_horizon_s * np.maximum(0.0, w - np.maximum(away, 0.0))
        return hard, np.minimum(soft, np.min(np.where(flees, flee, np.inf), axis=-1, initial=np.inf))

    every = (slice(None),) * (v.ndim - 1)
    a_nom = realised(clip_norm(cmd, a_m), a0)
    bad = slack(a_nom[..., None, :], hazards_of(every))[..., 0] < 0.0
    if not bad.any():
        return cmd
    vb, ab, nb = v[bad], a0[bad], a_nom[bad]  # (n, 2)
    n = vb.shape[0]
    hz = hazards_of(bad)
    sp = norm(vb, keepdims=True)
    brake = realised(np.where(sp > 1e-9, -a_m * vb / np.maximum(sp, 1e-12), 0.0), ab)
    ok_b = slack(brake[:, None], hz)[:, 0] >= 0.0
    lo, hi = np.zeros(n), np.ones(n)  # the largest feasible step from the brake toward the nominal
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        fine = slack((brake + mid[:, None] * (nb - brake))[:, None], hz)[:, 0] >= 0.0
        lo, hi = np.where(fine, mid, lo), np.where(fine, hi, mid)
    cands = [(brake + lo[:, None] * (nb - brake))[:, None], brake[:, None]]
    if turns:
        phi = np.linspace(0.0, 2.0 * np.pi, 2 * sf.turn_candidates, endpoint=False)
        ring = np.stack([np.cos(phi), np.sin(phi)], axis=-1)
        cands += [clip_norm(ab[:, None] + ring[None] * r, a_m) for r in (dj, 0.5 * dj)]
    cand = np.concatenate(cands, axis=1)  # (n, C, 2)
    hard, soft = slacks(cand, hz)
    ok = (hard >= 0.0) & (soft >= 0.0)
    ok[:, 0] &= ok_b
    near = np.where(ok, norm(cand - nb[:, None]), np.inf)
    # none feasible: among those that keep the stopping barriers, the one that flees the
    # movers best; none of those either: the most slack of the stopping barriers
    stops = hard >= 0.0
    fallback = np.where(stops.any(axis=-1), np.argmax(np.where(stops, soft, -np.inf), axis=-1),
                        np.argmax(hard, axis=-1))
    pick = np.where(ok.any(axis=-1), np.argmin(near, axis=-1), fallback)
    out = np.array(cmd, dtype=float, copy=True)
    out[bad] = cand[np.arange(n), pick]
    return out


def _pair_slack(path: np.ndarray, rel: np.ndarray, v_o: np.ndarray, o_mask: np.ndarray, sf: SafetyConfig,
                kin: KinematicsConfig) -> np.ndarray:
    """(n, C) the least, over the vehicles heard, of the pair's closest approach less
    2R + ``margin_vehicle_m`` while both brake to rest (CHOICE, docs/models.md "Airframes",
    session 12): this vehicle along its stopping path ``path`` (n, C, 2) (the candidate's
    next velocity's direction times its worst-case :func:`stopping_distance`), each other
    (at ``rel`` (n, L, 2) from it, flying ``v_o`` (n, L, 2), heard where ``o_mask``) along
    its own velocity by the same :func:`stopping_distance` (one model for both: its
    acceleration is not heard, and a pair at one velocity then stops at one offset). The
    other's position relative to this vehicle runs from rel to rel + s_o·v̂_o − path; it is
    taken on that segment (exact where both stop at one time). Two vehicles side by side at
    one velocity keep their gap, where the reciprocal budgets charge the other's whole
    stopping path toward this vehicle."""
    sp_o = norm(v_o)
    s_o = stopping_distance(sp_o, kin)[..., None] * v_o / np.where(sp_o > 1e-9, sp_o, 1.0)[..., None]
    r0 = rel[..., None, :, :]  # (n, 1, L, 2)
    seg = s_o[..., None, :, :] - path[..., :, None, :]  # (n, C, L, 2)
    ss = np.einsum("...x,...x->...", seg, seg)
    t = np.clip(-np.einsum("...x,...x->...", r0, seg) / np.where(ss > 1e-12, ss, 1.0), 0.0, 1.0)
    closest = norm(r0 + t[..., None] * seg)
    h = closest - 2.0 * kin.vehicle_radius_m - sf.margin_vehicle_m
    return np.min(np.where(o_mask[..., None, :], h, np.inf), axis=-1, initial=np.inf)


__all__ = ["stopping_distance", "stopping_distance_known", "speed_for_distance", "safety_filter", "fence_points"]
