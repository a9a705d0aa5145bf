"""The onboard decision cores: pure functions of what one onboard computer knows.

:class:`Mission` is what every agent is told before the flight (never the world).
:class:`LeaderCore` / :class:`FollowerCore` turn one vehicle's telemetry state, its range
scan and the neighbours it hears into a velocity + yaw-rate setpoint through the shared
step pipeline (:mod:`uavbridge.step`), the same functions the offline simulator, the RL
environment and the SITL call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from uavbridge import step as S
from uavbridge.config import MULTICOPTER, Config, ConsensusConfig, KinematicsConfig
from uavbridge.leader import LeaderContext, LeaderController
from uavbridge.models import consensus as cons
from uavbridge.models import memory_rows as rows
from uavbridge.models.airframe import course_heading
from uavbridge.models.metrics import formation_rmse
from uavbridge.models.world import empty_world, out_of_bounds
from uavbridge.scenario import Scenario

LEADER, FOLLOWER = "leader", "follower"

# ---------------------------------------------------------------------------- mission
@dataclass(frozen=True)
class Mission:
    """What every onboard computer is told before the flight (not the world)."""

    goal_m: tuple[float, float]
    goal_radius_m: float
    max_steps: int
    arena_max_m: tuple[float, float]  # geofence [north, east] upper bounds, m
    consensus: ConsensusConfig
    takeoff_alt_m: float = 10.0
    arena_min_m: tuple[float, float] = (0.0, 0.0)  # geofence [north, east] lower bounds, m

    @classmethod
    def from_scenario(cls, sc: Scenario, cfg: Config, takeoff_alt_m: float = 10.0) -> "Mission":
        return cls(tuple(map(float, sc.goal_m)), float(sc.goal_radius_m), int(sc.max_steps),
                   tuple(map(float, sc.arena_max_m)), sc.consensus(cfg.consensus), takeoff_alt_m,
                   tuple(map(float, sc.arena_min_m)))

    def context(self, state: np.ndarray, rel_m: np.ndarray, mask: np.ndarray) -> LeaderContext:
        """The :class:`LeaderContext` of one leader (B = 1) flying this mission."""
        return LeaderContext(state, np.array([self.goal_m], float), rel_m, mask, np.array([self.arena_max_m], float),
                             np.array([self.arena_min_m], float), np.array([self.max_steps]))

    def role_of(self, uav_id: int) -> str:
        return LEADER if uav_id == self.consensus.leader_id else FOLLOWER


@dataclass(frozen=True)
class Decision:
    """One control step: the setpoint sent and what produced it."""

    vel_ned_m_s: tuple[float, float]
    yaw_rate_rad_s: float
    cmd: tuple[float, float]  # [a_c, ω_c] the setpoint reproduces
    gains: tuple[float, float, float] = (math.nan, math.nan, math.nan)  # k_att, k_rep, θ


def state_from_telemetry(tel: Any, kin: KinematicsConfig | None = None) -> np.ndarray:
    """(4,) onboard state [north_m, east_m, heading_rad, speed_m_s] from a Telemetry, as
    :func:`uavbridge.step.telemetry_view` builds it for ``kin``'s airframe (None: the
    unicycle's heading = yaw; a multicopter's is its course,
    :func:`uavbridge.models.airframe.course_heading`)."""
    heading = tel.heading_rad
    if kin is not None and kin.airframe == MULTICOPTER:
        heading = float(course_heading(heading, np.asarray(tel.vel_ned_m_s, float)))
    return np.array([tel.pos_ned_m[0], tel.pos_ned_m[1], heading, tel.speed_m_s], float)


class ScanLayoutError(ValueError):
    pass


def scan_distances_cm(scan: Any, cfg: Config) -> np.ndarray:
    """(72,) distances in the sensor model's layout (sector k at k·increment, NED frame).

    A scan with another increment or offset cannot be perceived by the shared model.
    """
    s = cfg.sensor
    d = np.asarray(scan.distances_cm)
    if d.shape != (s.sectors,) or abs(float(scan.increment_deg) - s.increment_deg) > 1e-6 \
            or abs(float(scan.angle_offset_deg)) > 1e-6:
        raise ScanLayoutError(f"OBSTACLE_DISTANCE layout {d.shape}, {scan.increment_deg}°, "
                              f"offset {scan.angle_offset_deg}° is not the sensor model's")
    return d


def scan_clearance_m(dist_cm: np.ndarray, cfg: Config) -> float:
    """Nearest obstacle surface minus the vehicle radius, from a scan (inf when none)."""
    valid = dist_cm[dist_cm <= cfg.sensor.max_distance_cm]
    if valid.size == 0:
        return math.inf
    return float(valid.min()) / 100.0 - cfg.kin.vehicle_radius_m


def onboard_outcome(state: np.ndarray, dist_cm: np.ndarray, steps: int, mission: Mission, cfg: Config) -> int:
    """The leader's own verdict after ``steps`` steps, in the pipeline's one priority
    (:func:`uavbridge.step.outcome`). Collision: a range return closer than the vehicle's
    radius; out of bounds: on the geofence (eq 9's clip)."""
    pos = state[None, None, :2]
    oob = out_of_bounds(pos, empty_world(1, mission.arena_max_m, mission.arena_min_m))[0, 0]
    valid = dist_cm[dist_cm <= cfg.sensor.max_distance_cm]
    hit = bool(valid.size and float(valid.min()) < cfg.kin.vehicle_radius_m * 100.0)
    return int(S.outcome(steps, mission.max_steps, oob, S.arrived(state[:2], mission.goal_m, mission.goal_radius_m),
                         hit))


# ---------------------------------------------------------------------------- pure cores
Heard = dict[int, tuple[np.ndarray, np.ndarray]]  # uav id -> (pos (2,), vel (2,)) at the control instant


def _others(heard: Heard, self_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(p_o (L, 2), v_o (L, 2), mask (L,)) of every other vehicle heard."""
    ids = [k for k in sorted(heard) if k != self_id]
    if not ids:
        return np.zeros((1, 2)), np.zeros((1, 2)), np.zeros(1, bool)
    return (np.array([heard[k][0] for k in ids], float), np.array([heard[k][1] for k in ids], float),
            np.ones(len(ids), bool))


class LeaderCore:
    """The leader's decision from its own state and scan and the vehicles it hears: the
    pipeline's leader step (:func:`uavbridge.step.leader_command`, B = 1)."""

    def __init__(self, cfg: Config, mission: Mission, controller: LeaderController, uav_id: int | None = None):
        self.cfg = cfg
        self.mission = mission
        self.cc = mission.consensus
        self.uav_id = uav_id or self.cc.leader_id
        self.controller = controller
        self.offsets = np.asarray(self.cc.offsets_ned_m, float)
        self.edges = cons.Topology.from_config(self.cc).edges  # eq 32's, for the settling
        controller.reset(1)
        self.obstacles = S.ObstacleMotion()  # the last scan: obstacle closing speeds (a multicopter's filter)
        self.accel = S.AccelEstimate()  # the last telemetry velocity: its own acceleration

    def forget(self) -> None:
        """Drop the per-step memories (a step flown as a hold skipped them)."""
        self.obstacles.forget()
        self.accel.forget()

    def decide(self, state: np.ndarray, dist_cm: np.ndarray, heard: Heard | None = None,
               others: Heard | None = None, vel_ned: tuple[float, float] | None = None,
               yaw_rad: float | None = None) -> Decision:
        """``heard``: fresh neighbour estimates; ``others`` (default ``heard``): every vehicle
        to keep clear of, stale ones included at their last prediction; ``vel_ned``: the
        telemetry's velocity and ``yaw_rad`` its ATTITUDE yaw (a multicopter's setpoint,
        :func:`uavbridge.step.crossing`)."""
        cfg = self.cfg
        st = state[None, :]
        rel, mask = S.perception(dist_cm[None, :], cfg.sensor)
        others = heard if others is None else others
        o = None
        if others:
            p_o, v_o, o_mask = _others(others, self.uav_id)
            o = (p_o[None], v_o[None], o_mask[None])
        closing = S.obstacle_motion(self.obstacles, st, rel, mask, cfg)
        cmd, fo = S.leader_command(self.controller, self.mission.context(st, rel, mask), cfg, o, self.cc,
                                   self._followers(heard), S.filter_hazards(dist_cm[None, :], rel, mask, cfg, closing),
                                   S.own_acceleration(self.accel, st, cfg), closing)
        vel, yaw_rate = S.crossing(st, cmd, cfg.kin, vel_ned_m_s=None if vel_ned is None else np.asarray([vel_ned], float),
                                   yaw_rad=None if yaw_rad is None else np.asarray([yaw_rad], float))
        g = tuple(float(np.ravel(x)[0]) for x in (fo.k_att, fo.k_rep, fo.theta))
        return Decision((float(vel[0, 0]), float(vel[0, 1])), float(yaw_rate[0]),
                        (float(cmd[0, 0]), float(cmd[0, 1])), g)


    def hold(self, state: np.ndarray, vel_ned: tuple[float, float] | None = None,
             yaw_rad: float | None = None) -> Decision:
        """An arrived leader holding at the goal while its formation settles: the pipeline's
        hold (:func:`uavbridge.step.hold_command`) through the same crossing as a decision,
        as the offline simulator flies it."""
        st = state[None, :]
        cmd = S.hold_command(st, self.cfg.kin)
        vel, yaw_rate = S.crossing(st, cmd, self.cfg.kin, vel_ned_m_s=None if vel_ned is None else np.asarray([vel_ned], float),
                                   yaw_rad=None if yaw_rad is None else np.asarray([yaw_rad], float))
        return Decision((float(vel[0, 0]), float(vel[0, 1])), float(yaw_rate[0]), (float(cmd[0, 0]), float(cmd[0, 1])))

    def settling(self, state: np.ndarray, heard: Heard) -> tuple[float, bool, float | None, int]:
        """The formation as the leader hears it after its arrival: (the largest slot error of
        the followers heard, settled (:func:`uavbridge.step.formation_settled`; never while a
        follower is not heard: it is not known to be in its slot), the formation RMSE (eq 32)
        when every vehicle is heard, else None, the number of followers not heard)."""
        n, lead = self.cc.n_uav, self.uav_id - 1
        pos = np.full((1, n, 2), np.nan)
        speed = np.zeros((1, n))
        pos[0, lead] = state[:2]
        seen = np.zeros(n, bool)
        for k, (p, v) in heard.items():
            if k != self.uav_id and 1 <= k <= n:
                pos[0, k - 1], speed[0, k - 1], seen[k - 1] = p, float(np.hypot(*v)), True
        err, calm = S.formation_settled(np.nan_to_num(pos), speed, self.offsets[None], lead, seen)
        rmse = None
        if seen.sum() == n - 1:
            rmse = float(formation_rmse(pos, self.offsets, self.edges)[0])
        missing = n - 1 - int(seen.sum())
        return float(err[0]), bool(calm[0]) and missing == 0, rmse, missing

    def _followers(self, heard: Heard | None):
        """(p_f, slot offsets from the leader, mask) (1, F, 2) of the followers heard fresh."""
        ids = [k for k in sorted(heard or {}) if k != self.uav_id and 1 <= k <= len(self.offsets)]
        if not ids:
            return None
        p_f = np.array([heard[k][0] for k in ids], float)[None]
        off = (self.offsets[[k - 1 for k in ids]] - self.offsets[self.uav_id - 1])[None]
        return p_f, off, np.ones((1, len(ids)), bool)


class FollowerCore:
    """One follower's control law: the pipeline's follower step
    (:func:`uavbridge.step.follower_command`: eq 21 on its topology neighbours, own obstacle
    avoidance, separation from every vehicle heard)."""

    def __init__(self, cfg: Config, mission: Mission, uav_id: int):
        self.cfg = cfg
        self.cc = mission.consensus
        self.uav_id = uav_id
        self.topo = cons.Topology.from_config(self.cc)
        self.row = uav_id - 1
        self.neighbours = self.topo.neighbours_of(self.row)  # [(row, weight)]
        self.obstacles = S.ObstacleMotion()  # the last scan: obstacle closing speeds
        self.accel = S.AccelEstimate()  # the last telemetry velocity: its own acceleration
        self.escape = cons.FollowerEscape(self.cc)  # its way out of a local minimum
        self.trail = S.LeaderTrail(self.cc)  # the leader's path as it heard it
        self.tracks = S.MoverTracks()  # the movers' tracks (a multicopter's)
        self.arena_min_m, self.arena_max_m = mission.arena_min_m, mission.arena_max_m  # its geofence

    def forget(self) -> None:
        """Drop the per-step memories (a step flown as a hold skipped them: the next scan
        must not be compared with one several steps old, nor progress judged across it)."""
        self.obstacles.forget()
        self.accel.forget()
        self.escape.forget()
        self.trail.forget()
        self.tracks.forget()

    def memories(self) -> tuple:
        """Its per-step memories, in the order :func:`decide_followers` passes them to the
        pipeline (each with a row protocol, :mod:`uavbridge.models.memory_rows`)."""
        return self.obstacles, self.accel, self.escape, self.trail, self.tracks

    def decide(self, state: np.ndarray, dist_cm: np.ndarray, heard: Heard, others: Heard | None = None,
               vel_ned: tuple[float, float] | None = None, yaw_rad: float | None = None) -> Decision:
        """``heard``: fresh neighbour estimates (eq 21 and separation); ``others`` (default
        ``heard``): every vehicle to keep clear of (separation only); ``vel_ned``: as the
        leader's. :func:`decide_followers` of this one follower."""
        dec = decide_followers([self], [FollowerInput(state, dist_cm, heard, others, vel_ned, yaw_rad)])[0]
        return dec  # type: ignore[return-value]


@dataclass(frozen=True)
class FollowerInput:
    """What one follower decides on (the arguments of :meth:`FollowerCore.decide`)."""

    state: np.ndarray
    dist_cm: np.ndarray
    heard: Heard
    others: Heard | None = None
    vel_ned: tuple[float, float] | None = None
    yaw_rad: float | None = None


#: a padded neighbour (eq 21) of a row with fewer neighbours than its batch: weight -0.0 on
#: an error that is positive (p_i - PAD > 0, v_i - PAD > 0 for any flyable state; k_p, k_v > 0
#: are validated), so its term is exactly -0.0 and adding it changes no sum by a bit
#: (x + -0.0 == x for every x; numpy's sums start at +0.0, so a +0.0 pad would do as well)
_PAD_NBR_M = -1.0e12


def decide_followers(cores: list[FollowerCore], inputs: list[FollowerInput],
                     errors: bool = False) -> list[Decision | Exception]:
    """The decisions of several followers (of one flight) through ONE call of the shared
    pipeline on (n, ...) arrays, each equal bit for bit to that follower's decision alone.

    Rows that cannot share arrays exactly are decided in separate calls: a different number
    of vehicles heard (L), a memory in another state (:func:`uavbridge.models.memory_rows.key`:
    e.g. one forgotten after a hold), another configuration. Neighbour lists of different
    lengths are padded with exact no-op terms (:data:`_PAD_NBR_M`). ``errors``: a call that
    raises is redone row by row (its memories were not touched) and a row that raises gets
    its exception in its place, the others their decisions (as if each had decided alone)."""
    groups: dict[tuple, list[int]] = {}
    others = []
    for i, (core, x) in enumerate(zip(cores, inputs)):
        o = _others(x.heard if x.others is None else x.others, core.uav_id)
        others.append(o)
        k = (id(core.cfg), id(core.cc), len(o[2]), x.vel_ned is None, x.yaw_rad is None,
             tuple(rows.key(m) for m in core.memories()))
        groups.setdefault(k, []).append(i)
    out: list[Decision | Exception | None] = [None] * len(cores)
    for idx in groups.values():
        try:
            decs: list = _decide_group([cores[i] for i in idx], [inputs[i] for i in idx], [others[i] for i in idx])
        except Exception as exc:
            if not errors:
                raise
            if len(idx) == 1:
                decs = [exc]
            else:
                decs = decide_followers([cores[i] for i in idx[:1]], [inputs[i] for i in idx[:1]], True) + \
                    decide_followers([cores[i] for i in idx[1:]], [inputs[i] for i in idx[1:]], True)
        for i, dec in zip(idx, decs):
            out[i] = dec
    return out  # type: ignore[return-value]


def _decide_group(cores: list[FollowerCore], inputs: list[FollowerInput], others: list) -> list[Decision]:
    c0 = cores[0]
    cfg, cc, topo = c0.cfg, c0.cc, c0.topo
    n = len(cores)
    st = np.array([x.state for x in inputs], float)
    nbs = [[(j, w) for j, w in core.neighbours if (j + 1) in x.heard] for core, x in zip(cores, inputs)]
    width = max(max(len(nb) for nb in nbs), 1)
    p_j = np.full((n, width, 2), _PAD_NBR_M)
    v_j = np.full((n, width, 2), _PAD_NBR_M)
    off_j = np.zeros((n, width, 2))
    w = np.full((n, width), -0.0)
    for i, (core, x, nb) in enumerate(zip(cores, inputs, nbs)):
        if nb:
            for k, (j, wj) in enumerate(nb):
                p_j[i, k], v_j[i, k] = x.heard[j + 1][0], x.heard[j + 1][1]
                off_j[i, k], w[i, k] = topo.offsets_m[j], wj
        else:  # nobody heard: formation term zero (a self-edge of weight 0)
            p_j[i, 0], v_j[i, 0], off_j[i, 0], w[i, 0] = x.state[:2], 0.0, topo.offsets_m[core.row], 0.0
    off_self = topo.offsets_m[[core.row for core in cores]]
    dist = np.array([x.dist_cm for x in inputs]) if n > 1 else inputs[0].dist_cm[None, :]
    p_o, v_o, o_mask = (np.stack([o[k] for o in others]) if n > 1 else others[0][k][None] for k in range(3))
    mems = [core.memories() for core in cores]
    batch = mems[0] if n == 1 else [rows.stack([m[k] for m in mems]) for k in range(len(mems[0]))]
    obstacles, accel, escape, trail, tracks_mem = batch
    rel, mask = S.perception(dist, cfg.sensor)
    closing = S.obstacle_motion(obstacles, st, rel, mask, cfg)
    tracks = S.mover_tracks(tracks_mem, dist, st, rel, mask, cfg)
    lead = None
    if cc.trail:  # where each hears the leader, and its slot then
        lid = cc.leader_id
        seen = np.array([lid in x.heard for x in inputs])
        p_l = np.array([x.heard[lid][0] if lid in x.heard else (0.0, 0.0) for x in inputs], float)
        lead = S.trail_view(dist, p_l, topo.offsets_m[[core.row for core in cores]], topo.offsets_m[lid - 1], seen,
                            cfg.sensor)
    cmd = S.follower_command(st, p_j, v_j, off_j, w, off_self, rel, mask, p_o, v_o, o_mask, cc, cfg.kin, cfg.safety,
                             closing, S.filter_hazards(dist, rel, mask, cfg, closing),
                             S.own_acceleration(accel, st, cfg), escape, trail, lead,
                             (np.array([c0.arena_min_m]), np.array([c0.arena_max_m]), cfg.sensor), tracks)
    x0 = inputs[0]
    vel, yaw_rate = S.crossing(st, cmd, cfg.kin,
                               vel_ned_m_s=None if x0.vel_ned is None else np.array([x.vel_ned for x in inputs], float),
                               yaw_rad=None if x0.yaw_rad is None else np.array([x.yaw_rad for x in inputs], float))
    if n > 1:
        for k, b in enumerate(batch):
            rows.unstack(b, [m[k] for m in mems])
    return [Decision((float(vel[i, 0]), float(vel[i, 1])), float(yaw_rate[i]), (float(cmd[i, 0]), float(cmd[i, 1])))
            for i in range(n)]


def hold_decision(state: np.ndarray, cfg: Config) -> Decision:
    """Zero velocity, zero yaw rate (a follower with no usable leader state), and the
    command the vehicle flies for it (:func:`uavbridge.step.hold_command`: brake; the
    unicycle keeps its heading)."""
    cmd = S.hold_command(state[None, :], cfg.kin)  # onboard: the airframe's command
    return Decision((0.0, 0.0), 0.0, (float(cmd[0, 0]), float(cmd[0, 1])))


