"""The one per-step pipeline: every part of a world step, in its one order, batched.

Everything that flies calls these functions and nothing else re-implements a part of
them: the offline simulator (:mod:`uavbridge.sim`), the RL environment
(:mod:`policies.env`), the SITL's physics (:mod:`sim_sitl.physics`) and the agents'
decision cores (:mod:`uavbridge.runtime.cores`). Shapes: B batch rows (scenarios), V
vehicles per row; a row is ``(..., 4)`` state ``[x_north, y_east, heading, speed]`` (the
unicycle; the multicopter airframe appends columns, :mod:`uavbridge.models.airframe`).

One step k, onboard side (what each vehicle's computer runs, from its own telemetry):

1. :func:`perception` — OBSTACLE_DISTANCE (cm) -> perceived obstacle points;
2. leader: :func:`leader_command` — the controller (observation memory -> gains -> APF
   field; :class:`uavbridge.policy_leader.PolicyController` owns the memory and is fed the
   mission's max_steps and arena bounds through :class:`uavbridge.leader.LeaderContext`)
   + separation from the vehicles it hears -> ``force_to_velocity`` -> [a_c, ω_c];
   follower: :func:`follower_command` (eq 21 + own obstacle avoidance + separation);
3. :func:`crossing` — [a_c, ω_c] -> the velocity + yaw-rate setpoint as MAVLink carries it
   (float32).

Vehicle side (the flight stack's inner loop and the world; what the SITL runs):

4. :func:`inner_loop` — the setpoint against the vehicle's true state -> [a_c, ω_c] (the
   airframe's command: ``KinematicsConfig.airframe``, :mod:`uavbridge.models.airframe`);
5. :func:`advance` — the airframe's kinematics (the unicycle's eqs 3-9; clipped to the
   arena's bounds) and the movers;
6. :func:`contacts` / :func:`touching` — obstacle and inter-vehicle contact;
7. :func:`outcome` — the leader's verdict in the one priority
   (collision > success > out of bounds > timeout).

:func:`spawn_states` places a scenario's vehicles before step 0 (offline and SITL alike).
Onboard computers see their own vehicle through :func:`telemetry_view` (MAVLink's float32
fields): the offline simulator and the environment feed their controllers that view, so
they fly what the agents fly against the SITL.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from uavbridge.config import MULTICOPTER, Config, ConsensusConfig, KinematicsConfig, SafetyConfig, SensorConfig
from uavbridge.leader import FieldOutput, LeaderContext, LeaderController
from uavbridge.models import consensus as cons
from uavbridge.models.airframe import AccelEstimate, Unicycle, airframe_of
from uavbridge.models.control import force_to_velocity, mavlink_setpoint
from uavbridge.models.kinematics import velocity_ned, wrap_pi
from uavbridge.models.obstacle_motion import MoverTracks, ObstacleMotion, minima_circles
from uavbridge.models.safety import fence_points, safety_filter
from uavbridge.models.trail import LeaderTrail  # noqa: F401 (S.LeaderTrail for the callers)
from uavbridge.models.metrics import COLLISION, OUT_OF_BOUNDS, RUNNING, SUCCESS, TIMEOUT
from uavbridge.models.sensor import (local_minima, nearest_minimum, perceive, point_sectors, sector_points,
                                     sector_runs)
from uavbridge.models.world import World, step_obstacles, surface_distance, vehicle_pair_distance
from uavbridge.scenario import Scenario

#: spacing (m) of the grid a SITL swarm whose size differs from the scenario's formation spawns on
GRID_SPACING_M = 10.0


# ---------------------------------------------------------------------------- spawn
def spawn_states(sc: Scenario, n: int, cfg: Config) -> np.ndarray:
    """(n, 4) initial states of a scenario's vehicles, at rest, heading as the scenario says.

    n equal to the scenario's formation: its formation starts with the leader on the
    scenario's start; n = 1: the start; otherwise the start plus a square grid."""
    cc = sc.consensus(cfg.consensus)
    if n == cc.n_uav:
        pos = np.asarray(sc.formation_starts(cc), float).copy()
        pos[cc.leader_id - 1] = sc.start_m
    elif n == 1:
        pos = np.asarray([sc.start_m], float)
    else:
        cols = int(math.ceil(math.sqrt(n)))
        grid = np.array([[-(i // cols) * GRID_SPACING_M, (i % cols) * GRID_SPACING_M] for i in range(n)])
        pos = np.asarray(sc.start_m, float) + grid
    st = np.zeros((n, 4))
    st[:, :2] = pos
    st[:, 2] = sc.heading_rad
    return st


# ---------------------------------------------------------------------------- onboard side
def telemetry_view(state: np.ndarray, float32: bool = True, kin: KinematicsConfig | None = None) -> np.ndarray:
    """The (..., 4) state an onboard computer reconstructs from its telemetry (float32
    fields), or the true one when ``float32`` is off, of ``kin``'s airframe (None: the
    unicycle)."""
    return (Unicycle if kin is None else airframe_of(kin)).telemetry_view(state, float32)


def perception(scan_cm: np.ndarray, sensor: SensorConfig) -> tuple[np.ndarray, np.ndarray]:
    """OBSTACLE_DISTANCE distances (..., 72) cm -> perceived points (..., K, 2) and mask: the
    runs' nearest points, or with ``sensor.motion_points`` "local_minima" (a multicopter's)
    the range profile's local minima (:func:`filter_hazards` rebuilds the runs' for the
    controllers)."""
    if sensor.motion_points == "local_minima":
        return local_minima(scan_cm, sensor)
    return perceive(scan_cm, sensor)


def filter_hazards(scan_cm: np.ndarray, rel_m: np.ndarray, mask: np.ndarray, cfg: Config,
                   closing_m_s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The obstacle points (..., K, 2), mask and closing speeds (..., K) (None: static) the
    safety filter keeps clear of, from the scan (..., 72) cm, its :func:`perception` and the
    runs' closing speeds of :func:`obstacle_motion`: a multicopter's filter every sector's
    return, each with its run's closing speed (CHOICE, docs/models.md "Safety filter": a
    run's nearest point hides an obstacle ahead that is one run with a wall beside the
    vehicle); the unicycle's the runs' points, static. With ``cfg.sensor.motion_points``
    "local_minima" (the points and closing speeds given are the range profile's local
    minima; both airframes' default) a multicopter's sectors get the closing speed of the
    minimum nearest each in its run, and three more entries follow (the unicycle's too): the runs' nearest points, mask and closing speeds, which
    :func:`leader_command` and :func:`follower_command` hand their controllers instead."""
    if cfg.kin.airframe != MULTICOPTER:
        if cfg.sensor.motion_points != "local_minima":
            return rel_m, mask, None
        # the unicycle's filter keeps the runs' points, static; its controllers read the runs'
        # nearest points, each with the closing speed of its own minimum
        runs, runs_mask = perceive(scan_cm, cfg.sensor)
        if closing_m_s is None:
            return runs, runs_mask, None, runs, runs_mask, None
        return runs, runs_mask, None, runs, runs_mask, _minima_closing(scan_cm, rel_m, mask, runs, runs_mask,
                                                                       closing_m_s, cfg)[1]
    pts, valid = sector_points(scan_cm, cfg.sensor)
    if cfg.sensor.motion_points != "local_minima":
        if closing_m_s is None:
            return pts, valid, None
        return pts, valid, np.take_along_axis(closing_m_s, sector_runs(scan_cm, cfg.sensor), axis=-1)
    # the points were the local minima: each sector moves as the one nearest it in its run,
    # and the controllers get the runs' nearest points, each with its own minimum's speed
    runs, runs_mask = perceive(scan_cm, cfg.sensor)
    if closing_m_s is None:
        return pts, valid, None, runs, runs_mask, None
    sector_closing, runs_closing = _minima_closing(scan_cm, rel_m, mask, runs, runs_mask, closing_m_s, cfg)
    return pts, valid, sector_closing, runs, runs_mask, runs_closing


def _minima_closing(scan_cm: np.ndarray, rel_m: np.ndarray, mask: np.ndarray, runs: np.ndarray,
                    runs_mask: np.ndarray, closing_m_s: np.ndarray, cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """From the local minima's closing speeds (..., K): each sector's (..., 72), the one of the
    minimum nearest it in its run, and each run's nearest point's (..., K), its own minimum's."""
    sector_closing = np.take_along_axis(closing_m_s, nearest_minimum(scan_cm, rel_m, mask, cfg.sensor), axis=-1)
    runs_closing = np.take_along_axis(sector_closing, point_sectors(runs, cfg.sensor), axis=-1)
    return sector_closing, np.where(runs_mask, runs_closing, 0.0)


def leader_command(controller: LeaderController, ctx: LeaderContext, cfg: Config,
                   others: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                   cc: ConsensusConfig | None = None,
                   followers: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                   hazards: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None,
                   accel: np.ndarray | None = None,
                   closing: np.ndarray | None = None) -> tuple[np.ndarray, FieldOutput]:
    """[a_c, ω_c] (B, 2) of B leaders and the field that produced it.

    ``others`` = (p_o (B, L, 2), v_o (B, L, 2), mask (B, L)): the vehicles the leader
    hears and keeps clear of (the safety filter; the field's separation term, ``cc``'s
    gains, only with the filter off or ``SafetyConfig.leader_separation``); None: alone.
    ``followers`` = (p_f (B, F, 2), slot offsets from the leader (B, F, 2), mask (B, F)):
    the leader paces itself on their slot errors (:func:`consensus.formation_pace`).
    ``hazards``: the obstacle points of its filter (:func:`filter_hazards`; None: the
    context's perceived points); ``accel``: its own acceleration (:func:`own_acceleration`);
    ``closing`` (B, K): the closing speeds of the context's points (:func:`obstacle_motion`):
    a leader never paces itself while a mover closes in on it (None: not known)."""
    cc = cc or cfg.consensus
    sf = cfg.safety
    if hazards is not None and len(hazards) > 3:  # the policy reads the runs' nearest points
        ctx = replace(ctx, rel_m=hazards[3], mask=hazards[4])
    fo = controller.act(ctx)
    force = fo.force
    if others is not None:
        others = (others[0], fence_held_velocity(others[0], others[1], ctx.arena_min_m, ctx.arena_max_m,
                                                 sf.fence_pinned_m), others[2])
    if others is not None and (sf.leader_separation or not sf.enabled):
        p_o, v_o, o_mask = others
        force = force + cons.leader_separation_force(ctx.state, p_o, v_o, o_mask, cc, cfg.kin)
    v_des = force_to_velocity(force, cfg.apf, cfg.apf.v_cruise_m_s)
    if followers is not None and cc.pace_min < 1.0:
        p_f, off_f, f_mask = followers
        near = np.min(np.where(ctx.mask, np.linalg.norm(ctx.rel_m, axis=-1), np.inf), axis=-1, initial=np.inf)
        if closing is not None:  # a mover in range: as if an obstacle were near
            near = np.where(np.any(closing > cc.pace_mover_m_s, axis=-1), 0.0, near)  # 0 where unmatched
        v_des = v_des * cons.formation_pace(ctx.pos_m, p_f, off_f, f_mask, cc, near, ctx.goal_m)[..., None]
    if followers is not None and cc.turn_lat_max_m_s2 < np.inf and cfg.kin.airframe != MULTICOPTER:
        v_des = cons.turn_pace(ctx.state, v_des, _turn_bound_on(ctx, fo, followers, closing, cc), cc, cfg.kin)
    cmd = airframe_of(cfg.kin).velocity_command(ctx.state, v_des, cfg.kin)
    sees = sf.leader_obstacles or (sf.leader_obstacles_multicopter and cfg.kin.airframe == MULTICOPTER)
    if sf.enabled and (others is not None or sees):
        h_rel, h_mask, h_closing = (ctx.rel_m, ctx.mask, None) if hazards is None else hazards[:3]
        obs = fence_points(ctx.pos_m, h_rel, h_mask, ctx.arena_min_m, ctx.arena_max_m, cfg.sensor) \
            if sees else (None, None)
        if sees and h_closing is not None:  # the fence's walls do not move
            h_closing = np.concatenate([h_closing, np.zeros(h_closing.shape[:-1] + (4,))], axis=-1)
        cmd = safety_filter(ctx.state, cmd, cfg.kin, sf, *obs, *(others if others is not None else (None,) * 3),
                            turns=sees and (sf.leader_turns or cfg.kin.airframe == MULTICOPTER), accel_m_s2=accel,
                            obs_closing_m_s=h_closing if sees else None,  # blind to obstacles here: brake, never steer
                            pair_vehicles=sf.leader_pair_vehicles_multicopter)  # a multicopter's only
    return cmd, fo


def _turn_bound_on(ctx: LeaderContext, fo: FieldOutput, followers: tuple, closing: np.ndarray | None,
                   cc: ConsensusConfig) -> np.ndarray:
    """(B,) where a leader bounds its turn (:func:`consensus.turn_pace`): within
    ``cc.pace_goal_m`` of its goal, a follower it hears more than ``cc.turn_lag_m`` from its
    slot, its field goal-seeking (|F_rep| ≤ ``cc.turn_rep_frac``·|F_att|: never its avoidance)
    and no perceived point closing in faster than ``cc.pace_mover_m_s`` (a slowed leader is
    what movers ran into)."""
    p_f, off_f, f_mask = followers
    err = np.linalg.norm(p_f - (ctx.pos_m[..., None, :] + off_f), axis=-1)
    on = np.max(np.where(f_mask, err, 0.0), axis=-1, initial=0.0) > cc.turn_lag_m
    on &= np.linalg.norm(ctx.goal_m - ctx.pos_m, axis=-1) <= cc.pace_goal_m
    on &= np.linalg.norm(fo.f_rep, axis=-1) <= cc.turn_rep_frac * np.linalg.norm(fo.f_att, axis=-1)
    if closing is not None:
        on &= ~np.any(closing > cc.pace_mover_m_s, axis=-1)
    return on


def follower_command(view: np.ndarray, p_nbr: np.ndarray, v_nbr: np.ndarray, off_nbr: np.ndarray, w_nbr: np.ndarray,
                     off_self: np.ndarray, rel_m: np.ndarray, mask: np.ndarray, p_o: np.ndarray, v_o: np.ndarray,
                     o_mask: np.ndarray, cc: ConsensusConfig, kin: KinematicsConfig,
                     safety: SafetyConfig | None = None, obs_closing_m_s: np.ndarray | None = None,
                     hazards: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None,
                     accel: np.ndarray | None = None, escape: cons.FollowerEscape | None = None,
                     trail: LeaderTrail | None = None,
                     lead: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None,
                     fence: tuple[np.ndarray, np.ndarray, SensorConfig] | None = None,
                     tracks: tuple | None = None) -> np.ndarray:
    """[a_c, ω_c] (..., 2) of followers (:func:`uavbridge.models.consensus.follower_control`:
    eq 21 on the topology neighbours, own obstacle avoidance, separation from ``p_o``),
    through the safety filter (obstacle points and every vehicle heard; ``safety`` None:
    the default :class:`SafetyConfig`). ``obs_closing_m_s`` (..., K): the obstacle points'
    closing speeds of :func:`obstacle_motion` (None: taken as static); ``hazards``: the
    obstacle points of the filter (:func:`filter_hazards`; None: ``rel_m``, ``mask``, which
    the law then reads as they are: with ``motion_points`` "local_minima", the default, pass
    them, and the law reads the runs' nearest points and the hidden movers);
    ``accel``: the followers' own accelerations (:func:`own_acceleration`); ``escape`` the
    followers' :class:`uavbridge.models.consensus.FollowerEscape` memory (one per batch,
    called every step); ``trail`` their :class:`uavbridge.models.trail.LeaderTrail` memory
    and ``lead`` what it needs (:func:`trail_view`: where each hears the leader, its slot
    then, heard, its scan's sector points and mask); None (or ``cc.trail`` off): no trail;
    ``fence`` = (arena_min, arena_max (..., 2), sensor): the geofence's walls join the
    filter's hazards (``safety.follower_fence``; None: not known); ``tracks``: the movers'
    tracks of :func:`mover_tracks` (a multicopter's: its followers step out of a mover's
    path, :func:`uavbridge.models.consensus.mover_sidestep`; None: not known)."""
    if hazards is not None and len(hazards) > 3:  # the law reads the runs' nearest points
        minima = (rel_m, mask, obs_closing_m_s)
        rel_m, mask, obs_closing_m_s = hazards[3:6]
        if cc.hidden_movers and obs_closing_m_s is not None and kin.airframe != MULTICOPTER:
            rel_m, mask, obs_closing_m_s = hidden_movers(rel_m, mask, obs_closing_m_s, *minima, cc)
    safety = safety or SafetyConfig()
    if fence is not None:
        v_o = fence_held_velocity(p_o, v_o, fence[0], fence[1], safety.fence_pinned_m)
    guide = None
    if trail is not None and lead is not None and cc.trail:
        leader_m, slot_m, seen, pts, pts_mask = lead
        guide = trail.update(view[..., :2], velocity_ned(view), leader_m, slot_m, seen, pts, pts_mask,
                             kin.vehicle_radius_m, cc.v_follower_max_m_s,
                             cc.trail_end_at_slot and kin.airframe != MULTICOPTER)  # the unicycle's only
    free = None
    if cc.mover_escape and obs_closing_m_s is not None and kin.airframe != MULTICOPTER:
        # where it can fly: its scan's sectors, its geofence (a multicopter's filter flees movers itself)
        pts, pts_mask = (lead[3], lead[4]) if lead is not None else (rel_m, mask)
        free = (pts, pts_mask) + ((fence[0], fence[1]) if fence is not None else (None, None))
    u, cmd = cons.follower_control(view, p_nbr, v_nbr, off_nbr, w_nbr, off_self, rel_m, mask, p_o, v_o, o_mask,
                                   cc, kin, obs_closing_m_s, escape, guide, free)
    if tracks is not None and cc.mover_sidestep and kin.airframe == MULTICOPTER and hazards is not None:
        side = cons.mover_sidestep(view[..., :2], velocity_ned(view), tracks, hazards[0], hazards[1],
                                   (fence[0], fence[1]) if fence is not None else (None, None), cc, kin)
        if side is not None:
            u = np.where(side[0][..., None], side[1], u)
    cmd = airframe_of(kin).accel_command(view, u, cmd, kin, cc.v_follower_max_m_s)
    h_rel, h_mask, h_closing = (rel_m, mask, None) if hazards is None else hazards[:3]
    if fence is not None and (safety.follower_fence or (safety.follower_fence_trail and guide is not None)):
        h_rel, h_mask = fence_points(view[..., :2], h_rel, h_mask, fence[0], fence[1], fence[2])
        if not safety.follower_fence:  # the walls only for the followers on the trail
            h_mask = np.concatenate([h_mask[..., :-4], h_mask[..., -4:] & guide[1][..., None]], axis=-1)
        if h_closing is not None:  # the fence's walls do not move
            h_closing = np.concatenate([h_closing, np.zeros(h_closing.shape[:-1] + (4,))], axis=-1)
    return safety_filter(view, cmd, kin, safety, h_rel, h_mask, p_o, v_o, o_mask,
                         accel_m_s2=accel, obs_closing_m_s=h_closing)


def hidden_movers(rel_m: np.ndarray, mask: np.ndarray, closing_m_s: np.ndarray, min_rel_m: np.ndarray,
                  min_mask: np.ndarray, min_closing_m_s: np.ndarray, cc: ConsensusConfig
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The runs' nearest points (..., K, 2), mask and closing speeds a follower's law reads,
    with every local range minimum (..., K', 2) that closes in faster than
    ``cc.mover_escape_closing_m_s`` and is no run's nearest point appended (CHOICE,
    ``cc.hidden_movers``): a mover that is one run with a wall or a block behind it is no
    run's nearest point, and the law would not see it until it is the nearer."""
    moving = min_mask & (min_closing_m_s > cc.mover_escape_closing_m_s)
    if not moving.any():
        return rel_m, mask, closing_m_s
    d = np.linalg.norm(min_rel_m[..., :, None, :] - rel_m[..., None, :, :], axis=-1)  # (..., K', K)
    moving &= ~np.any(mask[..., None, :] & (d < 1e-6), axis=-1)
    return (np.concatenate([rel_m, min_rel_m], axis=-2), np.concatenate([mask, moving], axis=-1),
            np.concatenate([closing_m_s, np.where(moving, min_closing_m_s, 0.0)], axis=-1))


def fence_held_velocity(p_m: np.ndarray, v_m_s: np.ndarray, arena_min_m: np.ndarray, arena_max_m: np.ndarray,
                        pinned_m: float) -> np.ndarray:
    """The velocities (..., L, 2) of vehicles heard at ``p_m`` (..., L, 2) with the component
    that would carry one within ``pinned_m`` of a geofence wall (bounds (..., 2)) out through
    that wall dropped: eq 9's clip holds a vehicle there whatever its state says it flies
    (``SafetyConfig.fence_pinned_m``; 0: unchanged)."""
    if pinned_m <= 0.0:
        return v_m_s
    lo = np.asarray(arena_min_m, float)[..., None, :]
    hi = np.asarray(arena_max_m, float)[..., None, :]
    out = ((p_m <= lo + pinned_m) & (v_m_s < 0.0)) | ((p_m >= hi - pinned_m) & (v_m_s > 0.0))
    return np.where(out, 0.0, v_m_s) if out.any() else v_m_s


def trail_view(scan_cm: np.ndarray, leader_m: np.ndarray, off_self_m: np.ndarray, off_leader_m: np.ndarray,
               seen: np.ndarray, sensor: SensorConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What a follower's :class:`uavbridge.models.trail.LeaderTrail` reads (``lead`` of
    :func:`follower_command`): where it hears the leader (..., 2) and its slot then, the
    leader's position + δ_i0 − δ_leader (offsets (..., 2); rows where ``seen`` (...,) is
    False are zeroed), heard, and its scan (..., 72) cm as one point per sector
    (:func:`uavbridge.models.sensor.sector_points`)."""
    seen = np.asarray(seen, bool)
    slot_m = np.where(seen[..., None], leader_m + off_self_m - off_leader_m, 0.0)
    leader_m = np.where(seen[..., None], leader_m, 0.0)
    pts, pts_mask = sector_points(scan_cm, sensor)
    return leader_m, slot_m, seen, pts, pts_mask


def obstacle_motion(memory: ObstacleMotion, view: np.ndarray, rel_m: np.ndarray, mask: np.ndarray,
                    cfg: Config) -> np.ndarray | None:
    """The closing speeds (..., K) of a scan's perceived points (after :func:`perception`)
    from the vehicles' own telemetry ``view`` (..., W) and the last scan ``memory`` holds
    (:mod:`uavbridge.models.obstacle_motion`); None when ``cfg.consensus.obstacle_motion``
    is off. Call it once per step, every step, in the step's order."""
    cc = cfg.consensus
    if not cc.obstacle_motion:
        return None
    return memory.update(rel_m, mask, view[..., :2], cfg.kin.dt_s, cc.obstacle_gate_m, cc.obstacle_closing_cap_m_s,
                         math.radians(cfg.sensor.increment_deg) / 2)


def mover_tracks(memory: MoverTracks, scan_cm: np.ndarray, view: np.ndarray, rel_m: np.ndarray, mask: np.ndarray,
                 cfg: Config) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The movers' velocity vectors a multicopter's followers estimate (CHOICE,
    ``cc.mover_tracks``; :class:`uavbridge.models.obstacle_motion.MoverTracks`): per local
    minimum rel_m / mask (..., K) of :func:`perception`, (anchor relative to the vehicle
    (..., K, 2), radius (..., K; 0: a corner), velocity (..., K, 2), scans tracked (..., K),
    0: no anchor; each sector's minimum (..., 72));
    None for the unicycle or with it off. Call it once per step, every step."""
    cc = cfg.consensus
    if cfg.kin.airframe != MULTICOPTER or not cc.mover_tracks:
        return None
    centre, radius, ok, seg = minima_circles(scan_cm, rel_m, mask, cfg.sensor, cc)
    return memory.update(centre, radius, ok, view[..., :2], cfg.kin.dt_s, cc.track_gate_m, cc.track_theta, rel_m, mask,
                         cc.track_coast_scans) + (seg,)


def own_acceleration(memory: AccelEstimate, view: np.ndarray, cfg: Config) -> np.ndarray | None:
    """The vehicles' own accelerations (..., 2) from their telemetry ``view`` (..., 4) and
    the last one ``memory`` holds, for a multicopter's safety filter; None for the unicycle
    (its filter needs none) and on the first step. Call it once per step, every step."""
    if cfg.kin.airframe != MULTICOPTER:
        return None
    return memory.update(velocity_ned(view), cfg.kin.dt_s)


def hold_command(view: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
    """The onboard command (..., 2) of a zero-velocity hold (an arrived leader, a follower
    without a leader), of ``kin``'s airframe."""
    return airframe_of(kin).hold_command(view, kin)


def crossing(view: np.ndarray, cmd: np.ndarray, kin: KinematicsConfig,
             float32: bool = True, vel_ned_m_s: np.ndarray | None = None,
             yaw_rad: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The velocity + yaw-rate setpoint (SET_POSITION_TARGET_LOCAL_NED, mask 0x05C7) that
    flies ``cmd`` from the onboard view, as MAVLink carries it (float32): the airframe's
    ``command_setpoint`` (the unicycle: :func:`command_to_setpoint`'s exact inverse; a
    multicopter, whose command is its NED acceleration: v + a·τ from the telemetry's
    velocity ``vel_ned_m_s`` (..., 2) (None: the view's), the yaw rate that turns the
    ATTITUDE yaw ``yaw_rad`` onto the course, :mod:`uavbridge.models.airframe`)."""
    vel, rate = airframe_of(kin).command_setpoint(view, cmd, kin, vel_ned_m_s, yaw_rad)
    return mavlink_setpoint(vel, rate) if float32 else (vel, rate)


def crossing_telemetry(state: np.ndarray, kin: KinematicsConfig, float32: bool = True
                       ) -> tuple[np.ndarray | None, np.ndarray | None]:
    """What :func:`crossing` reads besides the view, from the vehicle's true ``state``: a
    multicopter's telemetry velocity (LOCAL_POSITION_NED vx, vy) and yaw (ATTITUDE), as
    float32 carries them with ``float32``; (None, None) for the unicycle (its setpoint
    needs only the view)."""
    frame = airframe_of(kin)
    if frame is Unicycle:
        return None, None
    tvel = frame.velocity_ned(state)
    tyaw = np.asarray(state, dtype=float)[..., 2]
    if float32:
        tvel = tvel.astype(np.float32).astype(float)
        tyaw = np.mod(wrap_pi(tyaw).astype(np.float32).astype(float), 2.0 * np.pi)
    return tvel, tyaw


# ---------------------------------------------------------------------------- vehicle side
def inner_loop(state: np.ndarray, vel_ned_m_s: np.ndarray, yaw_rate_rad_s: np.ndarray | None,
               kin: KinematicsConfig, has_rate: np.ndarray | None = None) -> np.ndarray:
    """The flight stack's tracking of a velocity setpoint against the true state: the
    command of ``kin``'s airframe (:func:`uavbridge.models.airframe.airframe_of`; the
    unicycle's [a_c, ω_c]).

    ``yaw_rate_rad_s`` None: every heading servoes onto its velocity; with ``has_rate``
    (bool (...,)) only those rows fly their yaw rate, the others servo."""
    return airframe_of(kin).inner_loop(state, vel_ned_m_s, yaw_rate_rad_s, kin, has_rate)


def advance(state: np.ndarray, cmd: np.ndarray, world: World, kin: KinematicsConfig,
            active: np.ndarray | None = None, still: np.ndarray | None = None,
            movers: np.ndarray | bool = True) -> tuple[np.ndarray, World]:
    """One Δt of B rows of V vehicles: the airframe's kinematics (the unicycle's eqs 3-9)
    clipped to each row's arena, then the movers.

    ``active`` (B,): rows that step (an ended row is frozen, state and world); ``still``
    (B, V): vehicles that do not fly this step (on the ground, crashed: they keep position
    and heading at zero speed); ``movers`` (B,) or bool: rows whose obstacles move."""
    frame = airframe_of(kin)
    state = np.asarray(state, dtype=float)
    lo = world.arena_min_m[:, None, :]
    hi = world.arena_max_m[:, None, :]
    new = frame.step(state, cmd, kin, lo, hi)
    if still is not None and np.any(still):
        new[still] = frame.still(state[still])
    b = state.shape[0]
    act = np.ones(b, bool) if active is None else np.asarray(active, bool)
    new = np.where(act[:, None, None], new, state)
    move = act & np.broadcast_to(np.asarray(movers, bool), (b,))
    if move.any():
        nxt = step_obstacles(world, kin.dt_s)
        world = replace(world, centers_m=np.where(move[:, None, None], nxt.centers_m, world.centers_m),
                        vel_m_s=np.where(move[:, None, None], nxt.vel_m_s, world.vel_m_s))
    return new, world


def contacts(dist_m: np.ndarray, kin: KinematicsConfig) -> tuple[np.ndarray, np.ndarray]:
    """(hit (..., V) bool, clearance (..., V) m) from surface distances (..., V, M) of
    :func:`uavbridge.models.world.surface_distance` (shared with the next step's scan)."""
    if dist_m.shape[-1] == 0:
        return np.zeros(dist_m.shape[:-1], bool), np.full(dist_m.shape[:-1], np.inf)
    d_min = np.min(dist_m, axis=-1)
    return d_min <= kin.vehicle_radius_m, d_min - kin.vehicle_radius_m


def obstacle_contacts(pos_m: np.ndarray, world: World, kin: KinematicsConfig) -> tuple[np.ndarray, np.ndarray]:
    """(hit, clearance) (B, V) of positions (B, V, 2) against the world's obstacles."""
    return contacts(surface_distance(pos_m, world)[0], kin)


def touching(pos_m: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
    """(B, V, V) bool: vehicle discs in contact (the diagonal is False)."""
    t = vehicle_pair_distance(pos_m) <= 2 * kin.vehicle_radius_m
    v = t.shape[-1]
    return t & ~np.eye(v, dtype=bool)


def min_gap(pos_m: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
    """(B,) smallest disc-to-disc gap between two vehicles of each row (inf for one vehicle)."""
    d = vehicle_pair_distance(pos_m)
    v = d.shape[-1]
    d = np.where(np.eye(v, dtype=bool), np.inf, d)
    return d.min(axis=(-2, -1), initial=np.inf) - 2 * kin.vehicle_radius_m


def slot_errors(pos_m: np.ndarray, offsets_m: np.ndarray, leader: int) -> np.ndarray:
    """(B, V) distance of each vehicle from its formation slot, the leader's position plus
    its offset δ_i0 (eq 18; the leader's own error is 0)."""
    slot = pos_m[:, leader:leader + 1, :] + (offsets_m - offsets_m[:, leader:leader + 1, :])
    return np.linalg.norm(pos_m - slot, axis=-1)


#: a follower is in its slot within this distance (m) of leader position + δ_i0 (swarm success)
SLOT_TOLERANCE_M = 5.0
#: steps a flight goes on after the leader arrives, at most, for the formation to settle
SETTLE_STEPS = 100
#: settled: every follower in its slot and no faster than this (m/s)
SETTLED_SPEED_M_S = 1.0


def formation_settled(pos_m: np.ndarray, speed_m_s: np.ndarray, offsets_m: np.ndarray, leader: int,
                      followers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The swarm's state after the leader arrived, for B rows of V vehicles (pos (B, V, 2),
    speed (B, V), offsets δ_i0 (B, V, 2)): (the largest slot error (B,) of the ``followers``
    (V,) bool, settled (B,) bool: every one of them within :data:`SLOT_TOLERANCE_M` of its
    slot and no faster than :data:`SETTLED_SPEED_M_S`). The settling of a flight ends when
    settled, or after :data:`SETTLE_STEPS` steps (the offline simulator and the leader agent)."""
    err = slot_errors(pos_m, offsets_m, leader)[:, followers].max(axis=-1, initial=0.0)
    calm = (err <= SLOT_TOLERANCE_M) & (speed_m_s[:, followers].max(axis=-1, initial=0.0) <= SETTLED_SPEED_M_S)
    return err, calm


def outcome(steps: np.ndarray, max_steps: np.ndarray, out_of_bounds: np.ndarray, arrived: np.ndarray,
            collided: np.ndarray) -> np.ndarray:
    """The leader's verdict after a step, in the one priority: collision > success >
    out of bounds > timeout (``steps >= max_steps``) > running."""
    out = np.where(np.asarray(steps) >= np.asarray(max_steps), TIMEOUT, RUNNING)
    out = np.where(out_of_bounds, OUT_OF_BOUNDS, out)
    out = np.where(arrived, SUCCESS, out)
    return np.where(collided, COLLISION, out)


def arrived(pos_m: np.ndarray, goal_m: np.ndarray, goal_radius_m: np.ndarray) -> np.ndarray:
    """Within the goal radius."""
    return np.linalg.norm(np.asarray(pos_m) - np.asarray(goal_m), axis=-1) <= np.asarray(goal_radius_m)


__all__ = ["formation_settled", "SLOT_TOLERANCE_M", "SETTLE_STEPS", "SETTLED_SPEED_M_S", "spawn_states", "telemetry_view",
           "perception", "filter_hazards", "leader_command", "follower_command", "trail_view", "obstacle_motion",
           "mover_tracks", "MoverTracks", "own_acceleration",
           "hold_command", "crossing", "crossing_telemetry", "hidden_movers",
           "inner_loop", "advance", "contacts", "obstacle_contacts", "touching", "min_gap", "slot_errors", "outcome",
           "arrived"]
