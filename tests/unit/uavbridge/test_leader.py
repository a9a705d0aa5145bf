"""The leader's trap escape (uavbridge.leader.TrapEscape, LeaderConfig): a deep U that a
memoryless field cannot leave is left along its wall; the memory is per row (reset, keep)
and a row flies the same in any batch."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import policies

from uavbridge.config import DEFAULT, Config
from uavbridge.leader import FieldOutput, LeaderContext, TrapEscape
from uavbridge.models.metrics import SUCCESS, TIMEOUT
from uavbridge.observation import DEFAULT_LAYOUT
from uavbridge.policy_leader import PolicyController
from uavbridge.scenario import Scenario, load_scenario, parse_scenario
from uavbridge.sim import run_episodes

LM = Path(policies.__file__).parent / "scenarios" / "local-minima"


def u_trap(name: str = "u", depth: int = 4, width: int = 9, north: float = 300.0) -> Scenario:
    """A U of 15 m squares opening toward the start: the leader flies east into it and the
    goal lies behind its back wall (the shape of policies/scenarios/local-minima's lm-u)."""
    back_e, s = 300.0, 15.0
    obs = [{"shape": "square", "center": [north + (i - width // 2) * s, back_e], "side": s} for i in range(width)]
    for k in range(1, depth):
        for i in (0, width - 1):
            obs.append({"shape": "square", "center": [north + (i - width // 2) * s, back_e - k * s], "side": s})
    return parse_scenario({"name": name, "arena": {"width": 600, "height": 600}, "start": [north, 60.0],
                           "goal": [north, 540.0], "start_heading": 1.5707963267948966, "obstacles": obs,
                           "max_steps": 800})


def fixed_gains(obs: np.ndarray) -> np.ndarray:
    """A 'policy' without memory: plain APF gains (θ = 0) whatever it observes."""
    return np.tile([DEFAULT.apf.k_att_default, DEFAULT.apf.k_rep_default, 1.0, 0.0], (obs.shape[0], 1))


def with_trap(on: bool, cfg: Config = DEFAULT) -> Config:
    return replace(cfg, leader=replace(cfg.leader, trap_escape=on))


def test_a_memoryless_field_stays_in_a_deep_u_and_the_trap_escape_leaves_it():
    sc = u_trap()
    off = run_episodes([sc], PolicyController(fixed_gains, with_trap(False), DEFAULT_LAYOUT), with_trap(False))
    assert off.outcome[0] == TIMEOUT
    # the layer's own wall-following (the leader's filter blind to obstacles) keeps its standoff
    cfg = with_trap(True, replace(DEFAULT, safety=replace(DEFAULT.safety, leader_obstacles=False)))
    ctl = PolicyController(fixed_gains, cfg, DEFAULT_LAYOUT)
    res = run_episodes([sc], ctl, cfg, record=True)
    assert res.outcome[0] == SUCCESS and res.min_clearance_m[0] > 5.0
    # the shipped filter (obstacles too) flies it out as well, never touching
    shipped = run_episodes([sc], PolicyController(fixed_gains, with_trap(True), DEFAULT_LAYOUT), with_trap(True))
    assert shipped.outcome[0] == SUCCESS and shipped.min_clearance_m[0] > 0.0
    path = res.trace.arrays()["pos"][:, 0, 0]
    # it left by one arm's end: west of the mouth (east < 300 - 45) off the U's axis
    beside = np.abs(path[:, 0] - 300.0) > 70.0
    assert np.any(beside & (path[:, 1] < 250.0)) and np.any(beside & (path[:, 1] > 310.0))


def test_the_shipped_policy_leaves_the_deep_u_traps_only_with_the_trap_escape():
    """Two of the lm-u traps the shipped policy circled in until its time ran out (issue 12)."""
    from deploy.loader import load_leader_controller

    scs = [load_scenario(LM / f"lm-u-0-{k}.json") for k in ("006", "026")]
    off = with_trap(False)
    res = run_episodes(scs, load_leader_controller(None, off), off)
    # without it the policy circles until its time runs out (or, its filter turning it by a
    # U wall, ends on one): never out
    assert SUCCESS not in res.outcome.tolist()
    on = with_trap(True)
    res = run_episodes(scs, load_leader_controller(None, on), on)
    assert res.outcome.tolist() == [SUCCESS, SUCCESS]


def _ctx(pos: np.ndarray, goal: np.ndarray, rel: np.ndarray, mask: np.ndarray) -> LeaderContext:
    b = pos.shape[0]
    state = np.concatenate([pos, np.zeros((b, 2))], axis=1)
    return LeaderContext(state, goal, rel, mask, np.full((b, 2), 600.0), np.zeros((b, 2)), np.full(b, 800))


def _field(b: int) -> FieldOutput:
    z = np.zeros((b, 2))
    return FieldOutput(np.tile([7.0, 0.0], (b, 1)), z.copy(), z.copy(), np.ones(b), np.ones(b), np.zeros(b))


def _stick(trap: TrapEscape, pos: np.ndarray, steps: int) -> FieldOutput:
    """Hold rows at ``pos`` (B, 2) with a wall 15 m north of each, goal 200 m north."""
    b = pos.shape[0]
    rel, mask = np.tile([[15.0, 0.0]], (b, 1, 1)), np.ones((b, 1), bool)
    for _ in range(steps):
        fo = trap.act(_ctx(pos, pos + [200.0, 0.0], rel, mask), _field(b))
    return fo


def test_stuck_rows_follow_the_wall_and_reset_or_keep_touches_only_their_rows():
    cfg = with_trap(True)
    lc = cfg.leader
    trap = TrapEscape(cfg)
    trap.reset(3)
    pos = np.array([[100.0, 100.0], [100.0, 300.0], [100.0, 500.0]])
    fo = _stick(trap, pos, lc.trap_window_steps)
    assert not trap.following.any() and np.allclose(fo.force, [7.0, 0.0])  # not yet: the field as it stands
    fo = _stick(trap, pos, 1)
    assert trap.following.all()
    # along the wall (15 m north, nearer than the standoff: bent away from it), full field
    assert np.allclose(np.linalg.norm(fo.force, axis=-1), cfg.apf.f_full_speed)
    assert np.all(np.abs(fo.force[:, 1]) > np.abs(fo.force[:, 0])) and np.all(fo.force[:, 0] < 0)
    trap.reset(3, np.array([1]))
    assert trap.following.tolist() == [True, False, True] and trap.since[1] == 0 and np.isinf(trap.best_m[1])
    fo = _stick(trap, pos, 1)
    assert np.allclose(fo.force[1], [7.0, 0.0]) and trap.following.tolist() == [True, False, True]
    trap.keep(np.array([1, 2]))
    assert trap.following.tolist() == [False, True] and trap.best_m.shape == (2,)


def test_a_row_flies_the_same_in_any_batch():
    """Rows of different lengths (a U escaped, an open flight, a U cut short) in one batch:
    each row's outcome, steps and path are those it flies alone."""
    cfg = with_trap(True)
    open_sc = parse_scenario({"name": "open", "arena": {"width": 600, "height": 600}, "start": [100, 100],
                              "goal": [100, 400], "obstacles": []})
    scs = [u_trap("a"), open_sc, replace(u_trap("b", north=200.0), max_steps=400)]
    res = run_episodes(scs, PolicyController(fixed_gains, cfg, DEFAULT_LAYOUT), cfg, record=True)
    assert len(set(res.steps.tolist())) == 3
    for i, sc in enumerate(scs):
        one = run_episodes([sc], PolicyController(fixed_gains, cfg, DEFAULT_LAYOUT), cfg, record=True)
        n = int(one.steps[0])
        assert (res.outcome[i], res.steps[i]) == (one.outcome[0], one.steps[0]), sc.name
        assert np.array_equal(res.leader_path[:n, i], one.leader_path[:n, 0]), sc.name


@pytest.mark.parametrize("field_name,value", [("trap_window_steps", 1), ("trap_standoff_m", 0.0),
                                              ("trap_radial_gain", -1.0), ("trap_regress_m", 0.0)])
def test_bad_trap_config_is_refused(field_name, value):
    from uavbridge.config import ConfigError, LeaderConfig

    with pytest.raises(ConfigError):
        LeaderConfig(**{field_name: value})


def test_a_leader_on_a_detour_is_not_stuck():
    """No progress toward the goal for the whole window, but far from where it was a window
    ago (trap_box_m): a detour (or a leader swept along by movers), left to the policy."""
    cfg = with_trap(True)
    lc = cfg.leader
    trap = TrapEscape(cfg)
    trap.reset(2)
    rel, mask = np.tile([[0.0, 30.0]], (2, 1, 1)), np.ones((2, 1), bool)
    speed = 1.5 * lc.trap_box_m / lc.trap_window_steps  # m per step: 1.5 boxes over the window
    for k in range(lc.trap_window_steps + 5):
        pos = np.array([[100.0, 100.0], [100.0, 100.0 + speed * k]])  # at rest / flying east
        trap.act(_ctx(pos, np.array([[500.0, 100.0], [500.0, 100.0 + speed * k]]), rel, mask), _field(2))
    assert trap.following.tolist() == [True, False]


def test_a_following_that_leads_away_from_the_goal_is_given_up_and_the_other_side_taken_next():
    """Once the wall has led the leader trap_regress_m farther from its goal than where it got
    stuck, the following ends (not only after trap_max_follow_steps) and the next one takes
    the other side (the multicopter's slow detours: docs/models.md "Trap escape of the leader")."""
    cfg = with_trap(True)
    lc = cfg.leader
    assert np.isfinite(lc.trap_regress_m) and 2.0 * lc.trap_max_follow_steps > lc.trap_regress_m + 10.0
    trap = TrapEscape(cfg)
    trap.reset(1)
    start, goal = np.array([[300.0, 300.0]]), np.array([[500.0, 300.0]])
    rel, mask = np.tile([[15.0, 0.0]], (1, 1, 1)), np.ones((1, 1), bool)
    for _ in range(lc.trap_window_steps + 1):
        trap.act(_ctx(start, goal, rel, mask), _field(1))
    assert trap.following[0]
    side = trap.side[0]
    left = None
    for k in range(1, lc.trap_max_follow_steps):  # the wall leads south, away from the goal, 2 m a step
        trap.act(_ctx(start - [2.0 * k, 0.0], goal, rel, mask), _field(1))
        if not trap.following[0]:
            left = k
            break
    assert left == int(lc.trap_regress_m / 2.0) + 1  # the first step beyond d_fire + trap_regress_m
    here = start - [2.0 * left, 0.0]
    for _ in range(lc.trap_window_steps + 1):
        trap.act(_ctx(here, goal, rel, mask), _field(1))
    assert trap.following[0] and trap.side[0] == -side
