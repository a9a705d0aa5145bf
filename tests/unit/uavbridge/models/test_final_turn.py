"""The final turn (docs/models.md "The final turn"): a leader at 20 m/s turning 90° in free
space, its followers in their slots, models only (the pipeline's follower_command and the
unicycle's kinematics). Off, the law's caps hold a follower at 20 m/s to u_form_max / v of
turn and the wedge's worst slot error grows past 30 m; the follower turn gain
(ConsensusConfig.turn_gain) and the leader's turn bound (turn_lat_max_m_s2) keep it small."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from uavbridge import step as S
from uavbridge.config import DEFAULT
from uavbridge.models import consensus as cons
from uavbridge.models.control import setpoint_to_command
from uavbridge.models.kinematics import velocity_ned
from uavbridge.models.world import World

KIN = DEFAULT.kin


def _free_world() -> World:
    z = np.zeros((1, 0))
    return World(centers_m=np.zeros((1, 0, 2)), half_m=z, kind=z.astype(int), vel_m_s=np.zeros((1, 0, 2)),
                 mask=z.astype(bool), arena_min_m=np.full((1, 2), -1e5), arena_max_m=np.full((1, 2), 1e5))


def worst_slot_error(cc, field_leader: bool = False, steps: int = 200) -> float:
    """The wedge's largest slot error over a 90° turn of a leader at 20 m/s: scripted at
    1 rad/s, or (``field_leader``) a velocity setpoint turned 90° at once, flown through
    consensus.turn_pace where cc bounds it."""
    topo = cons.Topology.from_config(cc)
    off, lead, v = topo.offsets_m, topo.leader, cc.n_uav
    st = np.zeros((1, v, 4))
    st[0, :, :2] = off - off[lead]
    st[0, :, 3] = 20.0
    omask = ~np.eye(v, dtype=bool)[None]
    followers = [i for i in range(v) if i != lead]
    world = _free_world()
    turned, worst = 0.0, 0.0
    for t in range(steps):
        cmd = np.zeros((1, v, 2))
        if field_leader:
            ang = 0.0 if t < 20 else np.pi / 2
            vd = np.array([[20.0 * np.cos(ang), 20.0 * np.sin(ang)]])
            if cc.turn_lat_max_m_s2 < np.inf:
                vd = cons.turn_pace(st[:, lead], vd, np.ones(1, bool), cc, KIN)
            cmd[0, lead] = setpoint_to_command(st[:, lead], vd, KIN)[0]
        elif t >= 20 and turned < np.pi / 2:
            cmd[0, lead] = [0.0, 1.0 / KIN.k_omega]
            turned += KIN.dt_s
        pos, vel = st[..., :2], velocity_ned(st)
        cf = S.follower_command(st, pos[:, topo.nbr], vel[:, topo.nbr], off[topo.nbr][None], topo.weight, off[None],
                                np.zeros((1, v, 1, 2)), np.zeros((1, v, 1), bool), pos[:, None].repeat(v, 1),
                                vel[:, None].repeat(v, 1), omask, cc, KIN, obs_closing_m_s=np.zeros((1, v, 1)))
        cmd[0, followers] = cf[0, followers]
        st, _ = S.advance(st, cmd, world, KIN)
        worst = max(worst, float(S.slot_errors(st[..., :2], off[None], lead)[0].max()))
    return worst


def test_the_final_turn_is_one_the_followers_cannot_fly_without_either():
    assert worst_slot_error(DEFAULT.consensus) > 30.0
    assert worst_slot_error(DEFAULT.consensus, field_leader=True) > 30.0


def test_follower_turn_gain_keeps_the_wedge_in_a_hard_turn():
    cc = replace(DEFAULT.consensus, turn_gain=2.0)
    assert worst_slot_error(cc) < 15.0


def test_leader_turn_bound_keeps_the_wedge_in_a_hard_turn():
    cc = replace(DEFAULT.consensus, turn_lat_max_m_s2=5.0)
    assert worst_slot_error(cc, field_leader=True) < 20.0


def test_turn_pace_bounds_the_lateral_acceleration_and_only_where_on():
    cc = replace(DEFAULT.consensus, turn_lat_max_m_s2=5.0)
    state = np.array([[0.0, 0.0, 0.0, 20.0], [0.0, 0.0, 0.0, 20.0], [0.0, 0.0, 0.0, 20.0]])
    v_des = np.array([[0.0, 20.0], [0.0, 20.0], [20.0, 0.5]])  # 90° off (on / off), nearly straight
    out = cons.turn_pace(state, v_des, np.array([True, False, True]), cc, KIN)
    assert np.array_equal(out[1:], v_des[1:])  # off, and a turn within the bound: unchanged
    cmd = setpoint_to_command(state[:1], out[:1], KIN)
    omega = KIN.k_omega * cmd[0, 1]
    assert 20.0 * abs(omega) <= 5.0 + 1e-9  # this step's turn
    assert np.linalg.norm(out[0]) == pytest.approx(cc.turn_v_min_m_s)  # slowing into it: a / Ω_max < v_min


def test_turn_gain_leaves_a_follower_in_its_slot_alone():
    # no pull, no extra turn: the boost is on the formation pull's lateral part only
    cc = replace(DEFAULT.consensus, turn_gain=2.0)
    state = np.array([[0.0, 0.0, 0.3, 15.0]])
    cmd = np.array([[1.0, 0.2]])
    assert np.array_equal(cons.turn_boost(state, np.zeros((1, 2)), cmd, cc, KIN), cmd)
    boosted = cons.turn_boost(state, np.array([[-8.0 * np.sin(0.3), 8.0 * np.cos(0.3)]]), cmd, cc, KIN)
    assert boosted[0, 0] == cmd[0, 0]
    assert KIN.k_omega * boosted[0, 1] == pytest.approx(KIN.k_omega * 0.2 + 8.0 / 15.0)


def test_leader_command_bounds_its_turn_only_when_it_hears_a_lagging_wedge():
    from uavbridge.leader import ApfController, LeaderContext

    bound = replace(DEFAULT, consensus=replace(DEFAULT.consensus, turn_lat_max_m_s2=5.0))
    # heading north at 20 m/s, its goal 60 m due east (final approach, nothing perceived)
    ctx = LeaderContext(np.array([[0.0, 0.0, 0.0, 20.0]]), np.array([[0.0, 60.0]]), np.zeros((1, 1, 2)),
                        np.zeros((1, 1), bool), np.full((1, 2), 1e4), np.full((1, 2), -1e4), np.array([800]))
    off = np.array([[[-30.0, -30.0], [-30.0, 30.0]]])  # two followers' slots relative to the leader
    lagging = (np.array([[[-80.0, -30.0], [-80.0, 30.0]]]), off, np.ones((1, 2), bool))  # 50 m behind
    others = (lagging[0], np.zeros((1, 2, 2)), np.ones((1, 2), bool))
    free, _ = S.leader_command(ApfController(DEFAULT, 1.5, 100.0), ctx, DEFAULT, others, None, lagging)
    cmd, _ = S.leader_command(ApfController(bound, 1.5, 100.0), ctx, bound, others, None, lagging)
    assert 20.0 * abs(KIN.k_omega * free[0, 1]) > 5.0 * 4  # unbounded: a hard turn onto the goal
    assert 20.0 * abs(KIN.k_omega * cmd[0, 1]) <= 5.0 + 1e-9
    # alone (no follower heard), or with its wedge in its slots: as without the bound, bit for bit
    alone, _ = S.leader_command(ApfController(bound, 1.5, 100.0), ctx, bound)
    assert np.array_equal(alone, S.leader_command(ApfController(DEFAULT, 1.5, 100.0), ctx, DEFAULT)[0])
    in_slots = (off.copy(), off, np.ones((1, 2), bool))
    calm, _ = S.leader_command(ApfController(bound, 1.5, 100.0), ctx, bound, (off.copy(),) + others[1:], None,
                               in_slots)
    assert np.array_equal(calm, S.leader_command(ApfController(DEFAULT, 1.5, 100.0), ctx, DEFAULT,
                                                 (off.copy(),) + others[1:], None, in_slots)[0])
