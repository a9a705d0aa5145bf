"""Consensus for followers (eqs 17-21), formation RMSE (eq 32) and formation convergence."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from uavbridge.config import DEFAULT, ConsensusConfig
from uavbridge.leader import ApfController, FieldOutput
from uavbridge.models import consensus as cons
from uavbridge.models import kinematics as km
from uavbridge.models.metrics import formation_rmse
from uavbridge.scenario import parse_scenario
from uavbridge.sim import run_episodes

CC = DEFAULT.consensus  # UAV 5 leads
KIN = DEFAULT.kin


def test_eq21_hand_values():
    # follower at (0, 0) moving (1, 0), offset (−10, 0); the leader (offset 0) at (5, 0) moving (2, 0);
    # a follower neighbour at (0, 10) moving (1, 1), offset (−10, 10). k_p = 0.6, k_v = 1.4:
    # leader term: −[0.6·((0 − 5) − (−10 − 0)) + 1.4·(1 − 2)] = −[3 − 1.4] = −1.6 (north)
    # follower term: position error (0, −10) − (0, −10) = 0; −1.4·(0, −1) = (0, 1.4)
    u = cons.consensus_accel(np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([-10.0, 0.0]),
                             np.array([[5.0, 0.0], [0.0, 10.0]]), np.array([[2.0, 0.0], [1.0, 1.0]]),
                             np.array([[0.0, 0.0], [-10.0, 10.0]]), np.array([1.0, 1.0]), 0.6, 1.4)
    assert u == pytest.approx([-1.6, 1.4], abs=1e-12)
    # a weight of 0 (padding) contributes nothing
    u0 = cons.consensus_accel(np.zeros(2), np.zeros(2), np.zeros(2), np.array([[9.0, 9.0]]), np.array([[3.0, 3.0]]),
                              np.zeros((1, 2)), np.array([0.0]), 0.6, 1.4)
    assert u0 == pytest.approx([0.0, 0.0])


def test_topology_of_the_default_formation():
    topo = cons.Topology.from_config(CC)
    assert topo.leader == 4
    # UAV 4 (row 3): hears the leader (row 4) and its follower edges 1–4, 4–6
    assert sorted(topo.neighbours_of(3)) == [(0, 1.0), (4, 1.0), (5, 1.0)]
    assert sorted(topo.neighbours_of(1)) == [(0, 1.0), (2, 1.0), (4, 1.0)]  # UAV 2: leader, 1, 3
    assert topo.neighbours_of(4) == []  # the leader follows nobody
    assert len(topo.edges) == 5 + 5 and {tuple(e) for e in topo.edges[:5]} == {(4, 0), (4, 1), (4, 2), (4, 3), (4, 5)}


def test_swarm_consensus_equals_the_edge_form_row_by_row():
    topo = cons.Topology.from_config(CC)
    rng = np.random.default_rng(2)
    pos, vel = rng.uniform(0, 100, (6, 2)), rng.uniform(-5, 5, (6, 2))
    u = cons.swarm_consensus(pos, vel, topo, CC)
    assert (u[4] == 0).all()
    off = topo.offsets_m
    for i in (0, 1, 2, 3, 5):
        exp = np.zeros(2)
        for j, w in topo.neighbours_of(i):
            exp -= w * (CC.k_p * ((pos[i] - pos[j]) - (off[i] - off[j])) + CC.k_v * (vel[i] - vel[j]))
        assert u[i] == pytest.approx(exp, abs=1e-12)


def test_formation_at_rest_in_place_needs_no_acceleration():
    topo = cons.Topology.from_config(CC)
    pos = np.array([300.0, 300.0]) + topo.offsets_m
    assert np.abs(cons.swarm_consensus(pos, np.zeros((6, 2)), topo, CC)).max() == pytest.approx(0.0, abs=1e-12)


def test_eq32_rmse_hand_value():
    offsets = np.array([[0.0, 0.0], [-10.0, 0.0], [0.0, 10.0]])
    edges = np.array([[0, 1], [0, 2]])
    pos = np.array([[0.0, 0.0], [-10.0, 0.0], [0.0, 13.0]])  # edge (0, 2) is 3 m off
    assert formation_rmse(pos, offsets, edges) == pytest.approx(np.sqrt(9.0 / 2))
    assert formation_rmse(pos[None].repeat(2, 0) + 50.0, offsets, edges) == pytest.approx([np.sqrt(4.5)] * 2)


def test_follower_obstacle_and_separation_terms():
    CC = replace(DEFAULT.consensus, k_rep_follower=3.0, rho0_follower_m=25.0, separation_range_m=8.0, k_sep=5.0)
    # obstacle point 5 m east, ρ0_f = 25: ρ̃ = 0.2 -> 3·(5 − 1)/0.04 = 300 m/s² pushing west
    a = cons.obstacle_accel(np.array([[0.0, 5.0]]), np.array([True]), CC)
    assert a == pytest.approx([0.0, -300.0])
    assert cons.obstacle_accel(np.array([[0.0, 30.0]]), np.array([True]), CC) == pytest.approx([0.0, 0.0])
    # another vehicle 6 m north: gap 4 m, ρ0 = 8: ρ̃ = 0.5 -> 5·(2 − 1)/0.25 = 20 m/s², pushing south
    s = cons.separation_accel(np.zeros(2), np.array([[6.0, 0.0], [0.0, 20.0]]), np.array([True, True]), CC, KIN)
    assert s == pytest.approx([-20.0, 0.0])
    assert cons.follower_accel(np.array([30.0, 40.0]), 0.0, 0.0, CC) == pytest.approx([6.0, 8.0])  # |u| <= 10
    assert cons.accel_to_velocity(np.array([29.0, 0.0]), np.array([20.0, 0.0]), KIN) == pytest.approx([30.0, 0.0])


# ----------------------------------------------------------------------------- convergence

class Hover:
    """A leader controller with no field: the leader stays where it starts."""

    name = "hover"

    def reset(self, batch: int, rows=None) -> None:
        pass

    def act(self, ctx) -> FieldOutput:
        z = np.zeros((ctx.state.shape[0], 2))
        b = np.zeros(ctx.state.shape[0])
        return FieldOutput(z, z, z, b, b, b)


FREE = {"name": "free", "arena": {"width": 600, "height": 600}, "start": [100, 300], "goal": [550, 300],
        "start_heading": 0.0, "obstacles": [], "max_steps": 120}


def steps_to_converge(rmse: np.ndarray, tol_m: float = 1.0) -> int:
    """First step from which the RMSE stays below tol_m."""
    above = np.flatnonzero(rmse >= tol_m)
    return int(above[-1]) + 2 if above.size else 0


def test_consensus_gathers_the_paper_start_around_a_hovering_leader(cfg):
    sc = parse_scenario(FREE)
    res = run_episodes([sc], Hover(), cfg, formation=True, record=True)
    rmse = res.trace.arrays()["rmse"][:, 0]
    assert rmse[0] > 10.0  # followers start at 1.5·δ_i0: a real formation error
    assert steps_to_converge(rmse) <= 60
    assert res.inter_vehicle_collisions[0] == 0


def test_consensus_with_a_leader_flying_straight_at_constant_speed(cfg):
    """Models directly: the leader cruises north at 20 m/s; followers start at 1.5·δ_i0 at the
    leader's speed (eq 21 + separation -> v + uΔt -> [a_c, ω_c] -> kinematics)."""
    topo = cons.Topology.from_config(CC)
    start = np.array([100.0, 300.0])
    st = np.zeros((1, 6, 4))
    st[0, :, :2] = start + 1.5 * topo.offsets_m
    st[0, :, 3] = 20.0
    others_mask = ~np.eye(6, dtype=bool)[None]
    rmse = []
    no_obstacle = np.zeros((1, 6, 1, 2)), np.zeros((1, 6, 1), bool)
    for _ in range(100):
        pos, vel = st[..., :2], km.velocity_ned(st)
        _u, cmd = cons.follower_control(st, pos[:, topo.nbr], vel[:, topo.nbr], topo.offsets_m[topo.nbr], topo.weight,
                                        topo.offsets_m, *no_obstacle, pos[:, None].repeat(6, axis=1),
                                        vel[:, None].repeat(6, axis=1), others_mask, CC, KIN)
        cmd[:, topo.leader] = 0.0  # constant speed, straight
        st = km.step(st, cmd, KIN, (0.0, 0.0), (1e4, 1e4))
        rmse.append(formation_rmse(st[..., :2], topo.offsets_m, topo.edges)[0])
    assert st[0, topo.leader, 3] == 20.0 and st[0, topo.leader, 1] == 300.0
    assert steps_to_converge(np.array(rmse)) <= 60


def test_formation_follows_a_leader_that_accelerates_from_rest(cfg):
    """The paper's start (all at 0 m/s) behind an apf leader: the formation builds while the
    leader accelerates to cruise, then holds; nobody touches."""
    sc = parse_scenario(dict(FREE, max_steps=200))
    res = run_episodes([sc], ApfController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default), cfg,
                       formation=True, record=True)
    rmse = res.trace.arrays()["rmse"][:, 0]
    assert steps_to_converge(rmse) <= 100 and rmse[100:].max() < 1.0
    assert res.inter_vehicle_collisions[0] == 0 and res.follower_collisions[0] == 0


def test_stiffer_gains_from_the_scenario_converge_faster(cfg):
    fast = dict(FREE, formation={"k_p": 1.0, "k_v": 1.4})
    r_def = run_episodes([parse_scenario(FREE)], Hover(), cfg, formation=True, record=True)
    r_fast = run_episodes([parse_scenario(fast)], Hover(), cfg, formation=True, record=True)
    assert steps_to_converge(r_fast.trace.arrays()["rmse"][:, 0]) < steps_to_converge(r_def.trace.arrays()["rmse"][:, 0])
    assert replace(ConsensusConfig(), k_p=1.0).k_p == parse_scenario(fast).consensus().k_p


# ----------------------------------------------------------------------------- follower safety layer

def test_accel_to_command_is_the_exact_unicycle_split():
    # heading east (ψ = π/2) at 10 m/s; u = (3, 4) NED: along-track = u·(0, 1) = 4,
    # cross-track = u·(−1, 0) = −3 -> Ω = −3/10 = −0.3 rad/s (turn toward north, anticlockwise)
    st = np.array([0.0, 0.0, np.pi / 2, 10.0])
    cmd = cons.accel_to_command(st, np.array([3.0, 4.0]), KIN, 2.0)
    assert cmd == pytest.approx([4.0, -0.3])
    # below v_turn_min: turn toward u at k_ψ·error, no thrust while pointing away
    slow = np.array([0.0, 0.0, 0.0, 0.0])
    cmd = cons.accel_to_command(slow, np.array([0.0, -5.0]), KIN, 2.0)  # u due west, error −π/2
    assert cmd[1] == pytest.approx(-min(KIN.k_heading * np.pi / 2, KIN.omega_max_rad_s))
    assert cmd[0] == pytest.approx(0.0, abs=1e-12)


def test_approach_damping_only_brakes_closing_motion():
    rel = np.array([[10.0, 0.0]])  # point 10 m north, range 20: weight k·(1 − 0.5)
    closing = cons.approach_damping(rel, np.array([True]), np.array([[4.0, 3.0]]), 20.0, 2.0)
    assert closing == pytest.approx([-2.0 * 0.5 * 4.0, 0.0])  # only the 4 m/s toward it
    opening = cons.approach_damping(rel, np.array([True]), np.array([[-4.0, 3.0]]), 20.0, 2.0)
    assert opening == pytest.approx([0.0, 0.0])
    far = cons.approach_damping(np.array([[30.0, 0.0]]), np.array([True]), np.array([[4.0, 0.0]]), 20.0, 2.0)
    assert far == pytest.approx([0.0, 0.0])


def test_lookahead_repels_a_fast_approach_earlier():
    cc = replace(DEFAULT.consensus, lookahead_s=1.0, k_rep_follower=3.0, rho0_follower_m=25.0)
    rel, m = np.array([[30.0, 0.0]]), np.array([True])
    assert cons.obstacle_accel(rel, m, cc) == pytest.approx([0.0, 0.0])  # beyond ρ0 at rest
    # closing at 10 m/s: ρ_eff = 30 − 10 = 20 -> ρ̃ = 0.8 -> 3·0.25/0.64 = 1.171875 pushing south
    a = cons.obstacle_accel(rel, m, cc, np.array([10.0, 0.0]))
    assert a == pytest.approx([-1.171875, 0.0])


def test_follower_speed_cap_and_leader_separation():
    st = np.zeros((1, 4))
    st[0, 3] = DEFAULT.consensus.v_follower_max_m_s
    z2, zm = np.zeros((1, 1, 2)), np.zeros((1, 1), bool)
    _u, cmd = cons.follower_control(st, np.array([[[500.0, 0.0]]]), z2, z2, np.ones((1, 1)), np.zeros((1, 2)),
                                    z2, zm, z2, z2, zm, CC, KIN)
    assert cmd[0, 0] <= 1e-9  # far behind its slot, yet it does not accelerate past the cap
    # the leader is pushed away from a follower 5 m ahead of it on its path
    lead = np.array([[0.0, 0.0, 0.0, 10.0]])
    f = cons.leader_separation_force(lead, np.array([[[5.0, 0.0]]]), np.zeros((1, 1, 2)), np.ones((1, 1), bool), CC, KIN)
    assert f[0, 0] < -100.0 and abs(f[0, 1]) < 1e-9


def test_mission_frame_offsets_rotate_with_the_start_goal_bearing():
    east = parse_scenario(dict(FREE, start=[300, 100], goal=[300, 550]))  # bearing π/2 (east)
    cc = east.consensus()
    # mission-frame (−30, −30) (behind, left) becomes NED (30, −30) when flying east
    assert cc.offsets_ned_m[0] == pytest.approx((30.0, -30.0))
    assert parse_scenario(FREE).consensus().offsets_ned_m == DEFAULT.consensus.offsets_ned_m  # north: unchanged
    ned = parse_scenario(dict(FREE, start=[300, 100], goal=[300, 550], formation={"offsets_frame": "ned"}))
    assert ned.consensus().offsets_ned_m == DEFAULT.consensus.offsets_ned_m


def test_formation_pace_slows_the_leader_for_lagging_followers():
    from uavbridge.config import ConsensusConfig

    cc = ConsensusConfig(pace_error_lo_m=5.0, pace_error_hi_m=45.0, pace_min=0.5)
    p_l = np.array([[100.0, 100.0]] * 4)
    off = np.array([[[-20.0, 0.0], [-20.0, 20.0]]] * 4)
    slots = p_l[:, None, :] + off
    lag = np.array([0.0, 15.0, 25.0, 500.0])  # the second follower's distance from its slot
    p_f = slots.copy()
    p_f[:, 1, 0] -= lag
    pace = cons.formation_pace(p_l, p_f, off, np.ones((4, 2), bool), cc)
    assert pace.tolist() == pytest.approx([1.0, 0.75, 0.5, 0.5])  # 1 − (e − 5)/40, floored at pace_min
    # a follower not heard does not slow the leader; nobody heard: full speed
    assert cons.formation_pace(p_l, p_f, off, np.array([[True, False]] * 4), cc).tolist() == [1.0] * 4
    assert cons.formation_pace(p_l, p_f[:, :0], off[:, :0], np.zeros((4, 0), bool), cc).tolist() == [1.0] * 4


def test_formation_pace_only_on_the_final_approach():
    from uavbridge.config import ConsensusConfig

    cc = ConsensusConfig(pace_error_lo_m=5.0, pace_error_hi_m=45.0, pace_min=0.5, pace_goal_m=80.0)
    p_l = np.array([[100.0, 100.0]] * 3)
    off = np.array([[[-20.0, 0.0]]] * 3)
    p_f = p_l[:, None, :] + off - np.array([25.0, 0.0])  # 25 m behind its slot: pace 0.5
    goal = np.array([[100.0, 400.0], [100.0, 179.0], [100.0, 181.0]])  # 300, 79, 81 m away
    pace = cons.formation_pace(p_l, p_f, off, np.ones((3, 1), bool), cc, goal_m=goal)
    assert pace.tolist() == pytest.approx([1.0, 0.5, 1.0])
    # no goal given (or pace_goal_m inf): the whole flight is paced
    assert cons.formation_pace(p_l, p_f, off, np.ones((3, 1), bool), cc).tolist() == pytest.approx([0.5] * 3)
    # a nearer obstacle than pace_clear_m still wins on the final approach
    near = np.array([100.0, 10.0, 100.0])
    assert cons.formation_pace(p_l, p_f, off, np.ones((3, 1), bool), cc, near, goal).tolist() == pytest.approx([1.0, 1.0, 1.0])
