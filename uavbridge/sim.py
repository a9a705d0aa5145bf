"""Offline simulator: batched episodes of a leader (and optionally its formation), no I/O.

B scenarios fly at once (their worlds padded into one :class:`World` batch); each has V
vehicles (1, or N for ``formation``). Each step is :mod:`uavbridge.step`'s pipeline, the one
the SITL and the agents run: range scan → perception → leader field / follower consensus →
[a_c, ω_c] → setpoint → inner loop → kinematics → movers → contacts → outcome. The leader's
outcome ends an episode: success (within goal radius), collision, out of bounds, or timeout
(max_steps).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from uavbridge import step as S
from uavbridge.config import Config
from uavbridge.leader import LeaderContext, LeaderController
from uavbridge.models import consensus as cons
from uavbridge.models import kinematics as kin_mod
from uavbridge.models.airframe import Unicycle, airframe_of
from uavbridge.models import memory_rows as rows
from uavbridge.models.metrics import COLLISION, OUT_OF_BOUNDS, RUNNING, SUCCESS, TIMEOUT, formation_rmse
from uavbridge.models.sensor import distances_to_cm, max_runs, scan_m_from_surface
from uavbridge.models.world import World, out_of_bounds, stack_worlds, surface_distance
from uavbridge.scenario import Scenario


@dataclass
class Trace:
    """Per-step record of one batch (T steps): positions (T, B, V, 2), commands (T, B, V, 2),
    speed (T, B, V), rmse (T, B), gains (T, B, 3) = (k_att, k_rep, θ), obstacles (T, B, M, 2).
    After its episode ended a row repeats its last positions, speeds, RMSE and obstacles;
    its commands and gains are NaN (it is no longer stepped)."""

    pos: list = field(default_factory=list)
    cmd: list = field(default_factory=list)
    speed: list = field(default_factory=list)
    rmse: list = field(default_factory=list)
    gains: list = field(default_factory=list)
    obstacles: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k)) for k in ("pos", "cmd", "speed", "rmse", "gains", "obstacles")}


# the swarm's verdict after the leader arrives: the pipeline's (uavbridge.step)
SLOT_TOLERANCE_M, SETTLE_STEPS, SETTLED_SPEED_M_S = S.SLOT_TOLERANCE_M, S.SETTLE_STEPS, S.SETTLED_SPEED_M_S


@dataclass
class EpisodeResults:
    """Per-episode results (B,). ``steps``, ``outcome``, ``final_rmse_m`` and ``max_rmse_m``
    are the leader's flight (up to its outcome); the swarm fields cover the settling that
    follows a leader's arrival too (formation only)."""

    names: list[str]
    outcome: np.ndarray  # (B,) metrics codes
    steps: np.ndarray  # (B,) steps flown
    min_clearance_m: np.ndarray  # (B,) leader's min clearance to obstacles
    final_rmse_m: np.ndarray | None = None  # formation only: RMSE (eq 32) at the leader's end
    max_rmse_m: np.ndarray | None = None  # after the 50-step build-up, up to the leader's end
    inter_vehicle_collisions: np.ndarray | None = None  # (B,) pairs that touched (settling included)
    follower_collisions: np.ndarray | None = None  # (B,) followers that hit obstacles (settling included)
    rmse_arrival_m: np.ndarray | None = None  # RMSE when the leader arrived (NaN: it did not)
    rmse_settled_m: np.ndarray | None = None  # RMSE at the end of the settling (NaN: no arrival)
    mean_rmse_m: np.ndarray | None = None  # mean RMSE over the whole episode
    min_gap_m: np.ndarray | None = None  # smallest disc-to-disc gap between any two vehicles
    settle_steps: np.ndarray | None = None  # steps flown after the leader's arrival
    slot_error_m: np.ndarray | None = None  # largest follower distance from its slot at the end
    swarm_success: np.ndarray | None = None  # leader success, all in slot, no contact of any kind
    leader_path: np.ndarray | None = None  # (T, B, 2) when recorded
    trace: Trace | None = None

    ARRAYS = ("outcome", "steps", "min_clearance_m", "final_rmse_m", "max_rmse_m", "inter_vehicle_collisions",
              "follower_collisions", "rmse_arrival_m", "rmse_settled_m", "mean_rmse_m", "min_gap_m", "settle_steps",
              "slot_error_m", "swarm_success")

    @classmethod
    def gather(cls, names: list[str], parts: list[tuple[list[int], "EpisodeResults"]]) -> "EpisodeResults":
        """One result of len(names) episodes from parts (indices, result of those episodes)."""
        n = len(names)
        out = cls(names, np.zeros(n, int), np.zeros(n, int), np.zeros(n))
        for key in cls.ARRAYS:
            vals = [(idx, getattr(r, key)) for idx, r in parts]
            if any(v is None for _, v in vals):
                continue
            arr = np.zeros(n, dtype=vals[0][1].dtype) if vals else np.zeros(n)
            for idx, v in vals:
                arr[idx] = v
            setattr(out, key, arr)
        return out


class _Ended:
    """The rows of a batch whose episodes ended (:func:`run_episodes` steps only the others):
    per name, a (B, ...) array of each ended row's last value."""

    def __init__(self, b: int) -> None:
        self.b = b
        self.arrays: dict[str, np.ndarray] = {}

    def put(self, gone: np.ndarray, ids: np.ndarray, **arrays: np.ndarray) -> None:
        """The rows ``gone`` (bool over the working rows, whose episodes are ``ids``) of each array."""
        for name, a in arrays.items():
            if name not in self.arrays:
                self.arrays[name] = np.zeros((self.b,) + a.shape[1:], a.dtype)
            self.arrays[name][ids[gone]] = a[gone]

    def full(self, name: str | None, ids: np.ndarray, a: np.ndarray) -> np.ndarray:
        """(B, ...) of the working rows' ``a`` (episodes ``ids``) and the ended rows' last
        ``name`` (NaN where none is kept)."""
        out = self.arrays[name].copy() if name in self.arrays else np.full((self.b,) + a.shape[1:], np.nan, a.dtype)
        out[ids] = a
        return out


def _initial_states(scenarios: list[Scenario], formation: bool, cfg: Config) -> tuple[np.ndarray, int]:
    """(B, V, W) states of the airframe (:func:`uavbridge.step.spawn_states`) and the leader's row."""
    spawn = airframe_of(cfg.kin).spawn
    if not formation:
        return spawn(np.stack([S.spawn_states(sc, 1, cfg) for sc in scenarios])), 0
    ccs = [sc.consensus(cfg.consensus) for sc in scenarios]
    return spawn(np.stack([S.spawn_states(sc, c.n_uav, cfg) for sc, c in zip(scenarios, ccs)])), ccs[0].leader_id - 1


def run_episodes(
    scenarios: list[Scenario],
    controller: LeaderController,
    cfg: Config,
    formation: bool = False,
    record: bool = False,
    progress: Callable[[int], None] | None = None,
    mavlink_float32: bool = True,
    settle_steps: int = SETTLE_STEPS,
) -> EpisodeResults:
    """Fly every scenario to its end, batched. ``progress(n_done)`` is called as episodes end.

    Formation: after the leader arrives it holds (a zero-velocity setpoint) and the episode
    goes on until the formation has settled (every follower within :data:`SLOT_TOLERANCE_M`
    of its slot and slower than :data:`SETTLED_SPEED_M_S`) or ``settle_steps`` have passed;
    contacts keep counting meanwhile.

    Each step is :mod:`uavbridge.step`'s pipeline. With ``mavlink_float32`` (the default)
    every controller sees its own vehicle as MAVLink telemetry reports it (float32 fields)
    and its setpoint crosses as float32, exactly as the agents fly the SITL; without it,
    controllers see the true float64 state."""
    b = b_all = len(scenarios)
    world: World = stack_worlds([sc.world() for sc in scenarios])
    if formation:
        ccs = [sc.consensus(cfg.consensus) for sc in scenarios]
        if len({(c.n_uav, c.leader_id, c.observes_leader, c.follower_edges) for c in ccs}) != 1:
            raise ValueError("a formation batch needs one topology for all scenarios")
    state, lead = _initial_states(scenarios, formation, cfg)
    v = state.shape[1]
    goal = np.array([sc.goal_m for sc in scenarios], float)
    goal_r = np.array([sc.goal_radius_m for sc in scenarios], float)
    max_steps = np.array([sc.max_steps for sc in scenarios])
    kin = cfg.kin
    unicycle = airframe_of(kin) is Unicycle
    controller.reset(b)
    accel_memory = S.AccelEstimate()  # every vehicle's last telemetry velocity (a multicopter's filter)
    obstacle_memory = S.ObstacleMotion()  # every vehicle's last scan (obstacle closing speeds)
    track_memory = S.MoverTracks()  # every vehicle's movers' tracks (a multicopter's followers)

    if formation:
        cc = ccs[0]
        topo = cons.Topology.from_config(cc)
        off = np.array([c.offsets_ned_m for c in ccs], float)  # (B, V, 2): each mission's δ_i0
        followers = np.array([i for i in range(v) if i != lead])
        follower_dead = np.zeros((b, v), bool)
        max_rmse = np.zeros(b)
        final_rmse = np.zeros(b)
        iv_coll = np.zeros(b, int)
        touch_prev = np.zeros((b, v, v), bool)
        omask = ~np.eye(v, dtype=bool)[None].repeat(b, axis=0)  # every other vehicle is heard
        settled_n = np.zeros(b, int)
        rmse_arrival = np.full(b, np.nan)
        rmse_sum = np.zeros(b)
        rmse_n = np.zeros(b, int)
        min_gap = np.full(b, np.inf)
        slot_err = np.full(b, np.nan)
        fmask = np.ones(v, bool)
        fmask[lead] = False
        escape = cons.FollowerEscape(cc)  # every follower's way out of a local minimum
        trail = S.LeaderTrail(cc)  # every follower's memory of the leader's path

    outcome = np.full(b, RUNNING)
    steps = np.zeros(b, int)
    min_clear = np.full(b, np.inf)
    trace = Trace() if record else None
    path = [] if record else None
    t = 0
    # Only the rows still flying or settling are stepped: when episodes end their rows leave
    # the batch (every per-row array, the memories, the controller: `ids` are the episodes
    # of the rows left) and what they leave behind, their results and last state, is kept
    # in `ended` (they are frozen).
    ids = np.arange(b)
    ended = _Ended(b)

    def finals() -> dict[str, np.ndarray]:  # what a row leaves behind
        out = dict(outcome=outcome, steps=steps, min_clear=min_clear, state=state, centers=world.centers_m)
        if formation:
            out.update(final_rmse=final_rmse, max_rmse=max_rmse, iv_coll=iv_coll, follower_dead=follower_dead,
                       rmse_arrival=rmse_arrival, rm=rm, rmse_sum=rmse_sum, rmse_n=rmse_n, min_gap=min_gap,
                       settled_n=settled_n, slot_err=slot_err)
        return out

    # Surface distances of the current positions, computed once per step for the rows
    # `sd_rows` and shared by this step's outcome checks and the next step's scan.
    ns = cfg.sensor.sectors
    scan = np.zeros((b, v, ns), np.uint16)  # (B, V, 72)
    rel = np.zeros((b, v, max_runs(cfg.sensor), 2))  # (B, V, K, 2)
    mask = np.zeros((b, v, max_runs(cfg.sensor)), bool)
    sd_rows = np.arange(b)
    dist, normal = surface_distance(state[..., :2], world)
    settling = np.zeros(b, bool)
    while np.any(outcome == RUNNING) or np.any(settling):
        flying = outcome == RUNNING
        active = flying | settling
        if b > 2 and not active.all():  # rows that ended leave the batch
            keep = np.flatnonzero(active)
            if keep.size < 2:  # one ended row stays, frozen, beside the last: numpy sums some axes of a
                # lone row in another order than a batch's (formation_rmse's edges), and a batch of
                # one would fly its last bits apart from the batch it came from
                keep = np.sort(np.concatenate([keep, np.flatnonzero(~active)[:1]]))
            gone = np.ones(b, bool)
            gone[keep] = False
            ended.put(gone, ids, **finals())
            (state, goal, goal_r, max_steps, outcome, steps, min_clear, settling, flying, active, scan, rel,
             mask) = (a[keep] for a in (state, goal, goal_r, max_steps, outcome, steps, min_clear, settling, flying,
                                        active, scan, rel, mask))
            sd_keep = ~gone[sd_rows]  # the surface distances of the rows that stay
            dist, normal, sd_rows = dist[sd_keep], normal[sd_keep], np.searchsorted(keep, sd_rows[sd_keep])
            world = world.take(keep)
            if formation:
                (off, follower_dead, max_rmse, final_rmse, iv_coll, touch_prev, omask, settled_n, rmse_arrival,
                 rmse_sum, rmse_n, min_gap, slot_err) = (a[keep] for a in (
                    off, follower_dead, max_rmse, final_rmse, iv_coll, touch_prev, omask, settled_n, rmse_arrival,
                    rmse_sum, rmse_n, min_gap, slot_err))
                rows.keep(escape, keep)
                rows.keep(trail, keep)
            rows.keep(accel_memory, keep)
            rows.keep(obstacle_memory, keep)
            rows.keep(track_memory, keep)
            controller.keep(keep)
            ids, b = ids[keep], keep.size
        pos = state[..., :2]
        if sd_rows.size:
            sub = world if sd_rows.size == b else world.take(sd_rows)
            d_m = scan_m_from_surface(pos[sd_rows], sub, cfg.sensor, dist, normal)
            scan[sd_rows] = distances_to_cm(d_m)
            rel[sd_rows], mask[sd_rows] = S.perception(scan[sd_rows], cfg.sensor)
        # what each onboard computer knows of its own vehicle: MAVLink telemetry (float32)
        view = S.telemetry_view(state, mavlink_float32, kin)
        ctx = LeaderContext(view[:, lead], goal, rel[:, lead], mask[:, lead], world.arena_max_m, world.arena_min_m,
                            max_steps)
        others = followers_heard = None
        if formation:
            # what the others hear of each vehicle over Zenoh: its telemetry view (the wire
            # format carries velocity as float32)
            hpos = view[..., :2]
            hvel = kin_mod.velocity_ned(view)
            if mavlink_float32:
                hvel = hvel.astype(np.float32).astype(float)
            others = (hpos, hvel, omask[:, lead])
            followers_heard = (hpos[:, followers], off[:, followers] - off[:, lead:lead + 1], ~follower_dead[:, followers])
        cmd = np.zeros((b, v, 2))
        # the closing speeds feed the followers' law and a multicopter's filter: a lone
        # unicycle leader reads none of them
        closing = S.obstacle_motion(obstacle_memory, view, rel, mask, cfg) if formation or not unicycle else None
        hz = None if unicycle and cfg.sensor.motion_points == "runs" else \
            S.filter_hazards(scan, rel, mask, cfg, closing)  # the filter's obstacle points
        acc = S.own_acceleration(accel_memory, view, cfg)
        tracks = S.mover_tracks(track_memory, scan, view, rel, mask, cfg) if formation else None
        cmd[:, lead], fo = S.leader_command(controller, ctx, cfg, others, cc if formation else None, followers_heard,
                                            None if hz is None else tuple(None if h is None else h[:, lead] for h in hz),
                                            None if acc is None else acc[:, lead],
                                            None if closing is None else closing[:, lead])
        if formation and settling.any():  # an arrived leader holds at the goal
            hold = S.hold_command(view[:, lead], kin)
            cmd[:, lead] = np.where(settling[:, None], hold, cmd[:, lead])
        if formation:
            lp_heard = hpos[:, lead:lead + 1]
            lead_in = S.trail_view(scan, np.broadcast_to(lp_heard, hpos.shape), off, off[:, lead:lead + 1],
                                   np.broadcast_to(fmask, (b, v)), cfg.sensor) if cc.trail else None
            cmd_f = S.follower_command(
                view, hpos[:, topo.nbr], hvel[:, topo.nbr], off[:, topo.nbr], topo.weight, off,
                rel, mask, hpos[:, None, :, :].repeat(v, axis=1), hvel[:, None, :, :].repeat(v, axis=1),
                omask, cc, kin, cfg.safety, closing, hz, acc, escape, trail, lead_in,
                (world.arena_min_m[:, None, :], world.arena_max_m[:, None, :], cfg.sensor), tracks)
            cmd[:, followers] = cmd_f[:, followers]
        onboard_cmd = cmd
        if mavlink_float32 or not unicycle:
            # the setpoint crosses MAVLink; the vehicle's inner loop (the SITL's) turns it
            # into its airframe's command against its true state (the unicycle's [a_c, ω_c]:
            # without float32 that round trip is exact, control.command_to_setpoint)
            tvel, tyaw = S.crossing_telemetry(state, kin, mavlink_float32)  # a multicopter's velocity and yaw
            cmd = S.inner_loop(state, *S.crossing(view, cmd, kin, mavlink_float32, tvel, tyaw), kin)
        state, world = S.advance(state, cmd, world, kin, active, follower_dead if formation else None)
        t += 1
        steps = np.where(flying, steps + 1, steps)
        pos = state[..., :2]
        lp = pos[:, lead]
        sd_rows = np.flatnonzero(active)
        dist, normal = surface_distance(pos[sd_rows], world if sd_rows.size == b else world.take(sd_rows))
        clear = np.full((b, v), np.inf)
        hit = np.zeros((b, v), bool)
        hit[sd_rows], clear[sd_rows] = S.contacts(dist, kin)
        min_clear = np.where(flying, np.minimum(min_clear, clear[:, lead]), min_clear)
        oob = out_of_bounds(pos, world)
        new = S.outcome(steps, max_steps, oob[:, lead], S.arrived(lp, goal, goal_r), hit[:, lead])
        if formation:
            follower_dead |= hit & active[:, None]
            follower_dead[:, lead] = False
            rm = formation_rmse(pos, off, topo.edges)
            max_rmse = np.where(flying & (t > 50), np.maximum(max_rmse, rm), max_rmse)
            final_rmse = np.where(flying, rm, final_rmse)
            rmse_sum += np.where(active, rm, 0.0)
            rmse_n += active
            now_touch = S.touching(pos, kin)
            iv_coll += np.where(active, np.sum(np.triu(now_touch & ~touch_prev, 1), axis=(1, 2)), 0)
            touch_prev = now_touch
            gap = S.min_gap(pos, kin)
            min_gap = np.where(active, np.minimum(min_gap, gap), min_gap)
            arrived_now = flying & (new == SUCCESS)
            rmse_arrival = np.where(arrived_now, rm, rmse_arrival)
            settled_n = np.where(settling, settled_n + 1, settled_n)
            # settled: every follower in its slot and at rest (the leader holds at the goal)
            err, calm = S.formation_settled(pos, state[..., 3], off, lead, fmask)
            ends = settling & (calm | (settled_n >= settle_steps))
            slot_err = np.where(ends | (arrived_now & (calm | (settle_steps <= 0))), err, slot_err)
            settling = (settling & ~ends) | (arrived_now & ~calm & (settle_steps > 0))
        outcome = np.where(flying, new, outcome)
        if record:
            st = ended.full("state", ids, state)
            trace.pos.append(st[..., :2].copy())
            flown = active[:, None, None]  # not the command of an ended row (frozen beside the last one)
            trace.cmd.append(ended.full(None, ids, np.where(flown, cmd if unicycle else onboard_cmd,  # [a_c, ω_c]
                                                            np.nan)))
            trace.speed.append(st[..., 3].copy())
            trace.rmse.append(ended.full("rm", ids, formation_rmse(pos, off, topo.edges)) if formation
                              else np.zeros(b_all))
            gains = np.stack([fo.k_att * np.ones(b), fo.k_rep * np.ones(b), fo.theta * np.ones(b)], -1)
            trace.gains.append(ended.full(None, ids, np.where(flown[:, 0], gains, np.nan)))
            trace.obstacles.append(ended.full("centers", ids, world.centers_m))
            path.append(st[:, lead, :2].copy())
        if progress is not None:
            progress(b_all - b + int(np.sum((outcome != RUNNING) & ~settling)))
    ended.put(np.ones(b, bool), ids, **finals())
    f = ended.arrays  # every episode's, in the scenarios' order
    outcome, steps, min_clear = f["outcome"], f["steps"], f["min_clear"]
    if formation:
        (final_rmse, max_rmse, iv_coll, follower_dead, rmse_arrival, rm, rmse_sum, rmse_n, min_gap, settled_n,
         slot_err) = (f[k] for k in ("final_rmse", "max_rmse", "iv_coll", "follower_dead", "rmse_arrival", "rm",
                                     "rmse_sum", "rmse_n", "min_gap", "settled_n", "slot_err"))
    res = EpisodeResults([sc.name for sc in scenarios], outcome, steps, min_clear, trace=trace,
                         leader_path=np.asarray(path) if record else None)
    if formation:
        res.final_rmse_m = final_rmse
        res.max_rmse_m = max_rmse
        res.inter_vehicle_collisions = iv_coll
        res.follower_collisions = follower_dead.sum(axis=1)
        arrived = outcome == SUCCESS
        res.rmse_arrival_m = rmse_arrival
        res.rmse_settled_m = np.where(arrived, rm, np.nan)
        res.mean_rmse_m = rmse_sum / np.maximum(rmse_n, 1)
        res.min_gap_m = min_gap
        res.settle_steps = settled_n
        res.slot_error_m = slot_err
        res.swarm_success = (arrived & (slot_err <= SLOT_TOLERANCE_M) & (res.follower_collisions == 0)
                             & (iv_coll == 0))
    return res


def _quantiles(x: np.ndarray) -> tuple[float | None, float | None]:
    x = x[np.isfinite(x)]
    return (float(np.median(x)), float(np.percentile(x, 90))) if x.size else (None, None)


def swarm_summary(res: EpisodeResults) -> dict:
    """The formation's figures: swarm success, RMSE at the leader's arrival and at settling
    (median / p90 over the episodes whose leader arrived), the mean RMSE over the flight,
    the smallest inter-vehicle gap, and the episodes with a follower obstacle contact."""
    n = len(res.outcome)
    arr_med, arr_p90 = _quantiles(res.rmse_arrival_m)
    set_med, set_p90 = _quantiles(res.rmse_settled_m)
    return {
        "swarm_success": float(np.mean(res.swarm_success)) if n else 0.0,
        "rmse_arrival_median_m": arr_med, "rmse_arrival_p90_m": arr_p90,
        "rmse_settled_median_m": set_med, "rmse_settled_p90_m": set_p90,
        "share_settled_in_slot": float(np.mean(res.slot_error_m[res.outcome == SUCCESS] <= SLOT_TOLERANCE_M))
        if np.any(res.outcome == SUCCESS) else 0.0,
        "mean_rmse_m": float(np.mean(res.mean_rmse_m)) if n else 0.0,
        "min_inter_vehicle_gap_m": float(np.min(res.min_gap_m)) if n else None,
        "episodes_follower_obstacle_contact": int(np.sum(res.follower_collisions > 0)),
        "episodes_inter_vehicle_contact": int(np.sum(res.inter_vehicle_collisions > 0)),
    }


def summarize(res: EpisodeResults) -> dict:
    """The JSON summary of `uavbridge eval --json` (rates as fractions)."""
    n = len(res.outcome)
    succ = res.outcome == SUCCESS
    out = {
        "episodes": n,
        "success": float(np.mean(succ)) if n else 0.0,
        "collision": float(np.mean(res.outcome == COLLISION)) if n else 0.0,
        "out_of_bounds": float(np.mean(res.outcome == OUT_OF_BOUNDS)) if n else 0.0,
        "timeout": float(np.mean(res.outcome == TIMEOUT)) if n else 0.0,
        "mean_steps_success": float(np.mean(res.steps[succ])) if succ.any() else None,
    }
    if res.final_rmse_m is not None:
        out["mean_final_rmse_m"] = float(np.mean(res.final_rmse_m))
        out["max_rmse_m"] = float(np.max(res.max_rmse_m)) if n else 0.0
        out["inter_vehicle_collisions"] = int(np.sum(res.inter_vehicle_collisions))
        out["follower_obstacle_collisions"] = int(np.sum(res.follower_collisions))
        out.update(swarm_summary(res))
    from uavbridge.models.metrics import OUTCOME_NAMES
    out["per_scenario"] = {nm: {"outcome": OUTCOME_NAMES[int(o)], "steps": int(s)}
                           for nm, o, s in zip(res.names, res.outcome, res.steps)}
    if res.swarm_success is not None:
        for nm, ok, e in zip(res.names, res.swarm_success, res.slot_error_m):
            out["per_scenario"][nm].update(swarm_success=bool(ok), slot_error_m=None if np.isnan(e) else round(float(e), 3))
    return out
