"""A flight's figures from the agents' per-step logs: outcome, clearance, formation RMSE
(eq 32), inter-vehicle collisions, latencies, and the offline simulator's ``Trace`` so
the plots are the same as ``uavbridge plot``."""

from __future__ import annotations

import math

import numpy as np

from uavbridge.config import Config
from uavbridge.models.consensus import Topology
from uavbridge.models.metrics import OUTCOME_NAMES, formation_rmse
from uavbridge.runtime.agents import AgentResult
from uavbridge.runtime.cores import LEADER, Mission
from uavbridge.sim import EpisodeResults, Trace
from uavbridge.step import SLOT_TOLERANCE_M


def aligned_positions(results: dict[int, AgentResult], mission: Mission) -> tuple[np.ndarray, list[int]]:
    """(T, N, 2) positions of vehicles 1..N at the leader's control stamps (last known
    position carried forward for a vehicle without a row at that stamp)."""
    leader = results[mission.consensus.leader_id]
    stamps = leader.log.stamp_ms
    n = mission.consensus.n_uav
    pos = np.full((len(stamps), n, 2), np.nan)
    for i in range(1, n + 1):
        r = results.get(i)
        if r is None or not r.log.stamp_ms:
            continue
        by = dict(zip(r.log.stamp_ms, r.log.pos_m))
        last = r.log.pos_m[0]
        for t, s in enumerate(stamps):
            last = by.get(s, last)
            pos[t, i - 1] = last
    return pos, stamps


def in_flight(results: dict[int, AgentResult], stamps: list[int], n: int, gap_ms: int = 1000) -> np.ndarray:
    """(T, N) bool: vehicle i logged a control step no more than ``gap_ms`` before stamp t."""
    out = np.zeros((len(stamps), n), bool)
    for i in range(1, n + 1):
        r = results.get(i)
        if r is None or not r.log.stamp_ms:
            continue
        own = np.asarray(sorted(r.log.stamp_ms))
        st = np.asarray(stamps)
        k = np.searchsorted(own, st, side="right") - 1
        ok = k >= 0
        out[:, i - 1] = ok & (st - own[np.maximum(k, 0)] <= gap_ms)
    return out


def flight_summary(results: dict[int, AgentResult], mission: Mission, cfg: Config) -> tuple[dict, EpisodeResults]:
    """The JSON summary of a flight and an ``EpisodeResults`` (with trace) for plotting."""
    cc = mission.consensus
    topo = Topology.from_config(cc)
    lead = results[cc.leader_id]
    pos, stamps = aligned_positions(results, mission)
    t_n = len(stamps)
    rmse = formation_rmse(np.nan_to_num(pos), topo.offsets_m, topo.edges) if t_n else np.zeros(0)
    # eq 32 over the vehicles still in the flight: one whose agent logged no step for
    # longer than a stale state (killed, rebooted, landed early) leaves the formation's
    # edges until it logs again (the others "keep formation around the gap")
    present = in_flight(results, stamps, cc.n_uav)
    for t in np.flatnonzero(~present.all(axis=1)):
        keep = [e for e in range(len(topo.edges)) if present[t, topo.edges[e, 0]] and present[t, topo.edges[e, 1]]]
        rmse[t] = formation_rmse(np.nan_to_num(pos[t]), topo.offsets_m, topo.edges[keep]) if keep else 0.0
    # inter-vehicle collisions: pairs whose discs start touching (as the offline simulator
    # counts), among the vehicles up there: a rebooted vehicle is on the ground under its
    # last logged position from its last step (the SITL puts it there), so a follower
    # passing over that point is no contact (a killed agent's or a crashed vehicle's body
    # is still airborne and still counts)
    grounded = np.zeros((t_n, cc.n_uav), bool)
    st = np.asarray(stamps)
    for i, r in results.items():
        if r.outcome == "vehicle_rebooted" and r.log.stamp_ms and 1 <= i <= cc.n_uav:
            grounded[:, i - 1] = st > max(r.log.stamp_ms)
    iv = 0
    touching = np.zeros((cc.n_uav, cc.n_uav), bool)
    for d in _pair_gaps(pos, grounded, cfg):
        now = d <= 0.0
        iv += int(np.sum(np.triu(now & ~touching, 1)))
        touching = now
    follower_hits = sum(1 for i, r in results.items() if r.role != LEADER
                        and any(c < 0 for c in r.log.clearance_m))
    gaps = [np.min(d) for d in _pair_gaps(pos, grounded, cfg)]
    clear = [c for c in lead.log.clearance_m[1:]] if lead.log.clearance_m else []
    # the leader's flight up to its arrival (max and final RMSE); the settling after it is
    # the swarm's (_swarm)
    fl = rmse[:max(1, lead.steps)] if lead.settle else rmse
    summary = {
        "outcome": lead.outcome,
        "steps": lead.steps,
        "sim_time_s": lead.steps * cfg.kin.dt_s,
        "min_clearance_m": (min(clear) if clear else None),
        "max_rmse_m": float(np.max(fl[50:])) if fl.size > 50 else (float(np.max(fl)) if fl.size else None),
        "final_rmse_m": float(fl[-1]) if fl.size else None,
        "inter_vehicle_collisions": iv,
        "follower_obstacle_collisions": follower_hits,
        "min_inter_vehicle_gap_m": (float(min(gaps)) if gaps and math.isfinite(min(gaps)) else None),
        "landed": {str(i): r.landed for i, r in sorted(results.items())},
        "outcomes": {str(i): r.outcome for i, r in sorted(results.items())},
        "errors": {str(i): r.error for i, r in sorted(results.items()) if r.error},
        "drops": {str(i): r.drops for i, r in sorted(results.items()) if r.drops},
        "sync_timeouts": sum(r.sync_timeouts for r in results.values()),
        "link_stats": {str(i): r.link_stats for i, r in sorted(results.items())},
    }
    ticks = np.array([x for r in results.values() for x in r.tick_latency_us])
    bus_lat = np.array([x for r in results.values() for x in r.bus_latency_us])
    summary["tick_latency_us"] = ({"p50": float(np.percentile(ticks, 50)), "p99": float(np.percentile(ticks, 99)),
                                   "max": float(ticks.max()), "n": int(ticks.size)} if ticks.size else None)
    summary["bus_latency_us"] = ({"p50": float(np.percentile(bus_lat, 50)), "p99": float(np.percentile(bus_lat, 99)),
                                  "n": int(bus_lat.size)} if bus_lat.size else None)
    summary.update(_swarm(summary, lead.settle))
    summary["fly_wall_s"] = lead.fly_wall_s
    summary["steps_per_s"] = (lead.steps / lead.fly_wall_s) if lead.fly_wall_s > 0 else None
    if summary["min_clearance_m"] is not None and math.isinf(summary["min_clearance_m"]):
        summary["min_clearance_m"] = None
    code = {v: k for k, v in OUTCOME_NAMES.items()}.get(lead.outcome, 0)
    tr = Trace()
    n = cc.n_uav
    index = {i: {st: k for k, st in enumerate(r.log.stamp_ms)} for i, r in results.items()}
    for t, s in enumerate(stamps):
        tr.pos.append(np.nan_to_num(pos[t])[None])
        cmd = np.zeros((n, 2))
        spd = np.zeros(n)
        for i, r in results.items():
            k = index[i].get(s)
            if k is not None and 1 <= i <= n:
                cmd[i - 1] = r.log.cmd[k]
                spd[i - 1] = r.log.speed_m_s[k]
        tr.cmd.append(cmd[None])
        tr.speed.append(spd[None])
        tr.rmse.append(np.array([rmse[t]]))
        tr.gains.append(np.array([lead.log.gains[t]]))
        tr.obstacles.append(np.zeros((1, 0, 2)))
    res = EpisodeResults([mission_name(mission)], np.array([code]), np.array([lead.steps]),
                         np.array([summary["min_clearance_m"] or np.inf]), trace=tr,
                         leader_path=pos[:, cc.leader_id - 1][:, None] if t_n else None)
    return summary, res


def _pair_gaps(pos: np.ndarray, grounded: np.ndarray, cfg: Config):
    """Per logged step, the (V, V) disc-to-disc gaps of the vehicles up there (inf on the
    diagonal and for a vehicle on the ground)."""
    for t in range(pos.shape[0]):
        d = np.linalg.norm(pos[t, :, None] - pos[t, None, :], axis=-1) - 2 * cfg.kin.vehicle_radius_m
        d[grounded[t], :] = np.inf
        d[:, grounded[t]] = np.inf
        np.fill_diagonal(d, np.inf)
        yield np.nan_to_num(d, nan=np.inf)


def _swarm(summary: dict, settle: dict | None) -> dict:
    """The swarm's verdict (as `eval --formation` gives it): the leader arrived, every
    follower heard and in its slot at the end of the settling, no contact of any kind. The
    settling as the leader heard it (None fields: the leader did not arrive, or flew alone)."""
    s = settle or {}
    err = s.get("slot_error_m")
    ok = (summary["outcome"] == "success" and err is not None and err <= SLOT_TOLERANCE_M
          and not s.get("followers_not_heard") and summary["inter_vehicle_collisions"] == 0
          and summary["follower_obstacle_collisions"] == 0)
    return {"swarm_success": bool(ok), "slot_error_m": err, "settle_steps": s.get("steps"),
            "followers_not_heard": s.get("followers_not_heard"),
            "settled": s.get("settled"), "rmse_arrival_m": s.get("rmse_arrival_m"),
            "rmse_settled_m": s.get("rmse_settled_m")}


def mission_name(mission: Mission) -> str:
    return "flight"
