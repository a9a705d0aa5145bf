"""Offline simulator: the plain-APF deadlock, apf-escape, and the batched loop against a
naive one-episode-at-a-time loop written from the public model functions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from uavbridge.evaluation import evaluate, evaluate_results
from uavbridge.leader import ApfController, EscapeController, LeaderContext
from uavbridge.models.stagnation import StagnationDetector
from uavbridge.models.control import force_to_velocity, setpoint_to_command
from uavbridge.models.kinematics import step
from uavbridge.models.metrics import COLLISION, OUT_OF_BOUNDS, RUNNING, SUCCESS, TIMEOUT
from uavbridge.models.sensor import perceive, scan_cm
from uavbridge.models.world import collided, out_of_bounds, step_obstacles
from uavbridge.scenario import builtin, generate
from uavbridge.sim import run_episodes, summarize

GAINS = [(0.3, 50.0), (0.3, 300.0), (1.5, 50.0), (1.5, 300.0), None]  # Table II corners + the defaults


def test_plain_apf_deadlocks_on_symmetric_trap(cfg):
    """Fig. 18: attraction and the two obstacles' repulsion cancel on the symmetry axis; the
    leader stalls short of the goal for every Table II gain corner."""
    sc = builtin("symmetric-trap")
    for gains in GAINS:
        k_att, k_rep = gains or (cfg.apf.k_att_default, cfg.apf.k_rep_default)
        res = run_episodes([sc], ApfController(cfg, k_att, k_rep), cfg, record=True)
        tr = res.trace.arrays()
        pos, speed = tr["pos"][:, 0, 0], tr["speed"][:, 0, 0]
        assert res.outcome[0] == TIMEOUT and res.steps[0] == sc.max_steps, gains
        assert np.linalg.norm(pos[-1] - np.asarray(sc.goal_m)) > 100.0
        assert pos[-1][0] < 300.0  # stopped in front of the gap between the obstacles
        assert speed[-100:].mean() < 0.5 and np.ptp(pos[-100:], axis=0).max() < 1.0
        assert res.min_clearance_m[0] > 0.0


def test_apf_escape_gets_out_of_the_trap(cfg):
    sc = builtin("symmetric-trap")
    for gains in GAINS:
        k_att, k_rep = gains or (cfg.apf.k_att_default, cfg.apf.k_rep_default)
        res = run_episodes([sc], EscapeController(cfg, k_att, k_rep), cfg)
        assert res.outcome[0] == SUCCESS and res.steps[0] < sc.max_steps, gains


def test_stagnation_detector_window():
    det = StagnationDetector(window=3, min_progress_m=1.0)
    det.reset(2)
    stuck = [det.update(np.array([[0.0, 0.0], [float(k), 0.0]])) for k in range(6)]
    assert [s.tolist() for s in stuck] == [[False, False]] * 3 + [[True, False]] * 3


def naive(sc, controller, cfg):
    """One episode, step by step, from the public functions (the reference per-step order)."""
    world = sc.world()
    state = np.array([[[sc.start_m[0], sc.start_m[1], sc.heading_rad, 0.0]]])
    goal = np.array([sc.goal_m])
    controller.reset(1)
    path = []
    for n in range(1, sc.max_steps + 1):
        rel, mask = perceive(scan_cm(state[..., :2], world, cfg.sensor), cfg.sensor)
        fo = controller.act(LeaderContext(state[:, 0], goal, rel[:, 0], mask[:, 0], world.arena_max_m,
                                                 world.arena_min_m, np.array([sc.max_steps])))
        v_des = force_to_velocity(fo.force, cfg.apf, cfg.apf.v_cruise_m_s)[:, None, :]
        cmd = setpoint_to_command(state, v_des, cfg.kin)
        state = step(state, cmd, cfg.kin, world.arena_min_m[:, None], world.arena_max_m[:, None])
        world = step_obstacles(world, cfg.kin.dt_s)
        p = state[:, :, :2]
        path.append(p[0, 0])
        if collided(p, world, cfg.kin.vehicle_radius_m)[0, 0]:
            return COLLISION, n, np.array(path)
        if np.linalg.norm(p[0, 0] - goal[0]) <= sc.goal_radius_m:
            return SUCCESS, n, np.array(path)
        if out_of_bounds(p, world)[0, 0]:
            return OUT_OF_BOUNDS, n, np.array(path)
    return TIMEOUT, sc.max_steps, np.array(path)


@pytest.mark.parametrize("make", [lambda c: ApfController(c, 1.0, 150.0), lambda c: EscapeController(c, 0.6, 225.0)])
def test_batched_episodes_match_one_at_a_time(cfg, make):
    """Episodes of different lengths (and movers) in one batch fly exactly as alone."""
    scs = [replace(s, max_steps=300) for s in generate("dynamic", 5, 2)]
    scs += [builtin("symmetric-trap"), replace(builtin("open"), max_steps=250)]
    res = run_episodes(scs, make(cfg), cfg, record=True, mavlink_float32=False)  # naive() is float64
    assert len(set(res.steps.tolist())) > 1  # the batch really has episodes ending at different steps
    for i, sc in enumerate(scs):
        outcome, n, path = naive(sc, make(cfg), cfg)
        assert (res.outcome[i], res.steps[i]) == (outcome, n), sc.name
        np.testing.assert_allclose(res.leader_path[:n, i], path, rtol=0, atol=1e-9)
        assert np.all(res.leader_path[n:, i] == path[-1])  # frozen after its end


def test_evaluate_in_small_batches_equals_one_batch(cfg):
    scs = generate("validation", 10, 4)
    ctl = ApfController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default)
    whole = run_episodes(scs, ctl, cfg)
    parts = evaluate_results(scs, ApfController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default), cfg, batch=3)
    assert np.array_equal(whole.outcome, parts.outcome) and np.array_equal(whole.steps, parts.steps)
    assert np.array_equal(whole.min_clearance_m, parts.min_clearance_m)
    s = summarize(whole)
    assert s["episodes"] == 10 and s["success"] + s["collision"] + s["out_of_bounds"] + s["timeout"] == pytest.approx(1)
    assert set(s["per_scenario"]) == {sc.name for sc in scs}
    assert evaluate(scs, ApfController(cfg, 1.0, 150.0), cfg)["episodes"] == 10


def test_formation_batch_runs_and_reports(cfg):
    scs = generate("validation", 4, 5, formation=True)
    res = run_episodes(scs, EscapeController(cfg, 1.0, 150.0), cfg, formation=True)
    assert res.final_rmse_m.shape == (4,) and np.all(res.max_rmse_m >= 0)
    assert np.all(res.outcome != RUNNING)
    s = summarize(res)
    assert {"mean_final_rmse_m", "max_rmse_m", "inter_vehicle_collisions", "follower_obstacle_collisions"} <= set(s)


def test_mavlink_view_rounds_like_the_wire():
    from uavbridge.models.control import mavlink_setpoint, mavlink_state_view

    st = np.array([[100.123456789, 200.987654321, 3.5 * np.pi / 2, 12.3456789]])
    view = mavlink_state_view(st)
    assert view[0, 0] == float(np.float32(100.123456789)) and view[0, 1] == float(np.float32(200.987654321))
    yaw32 = float(np.float32(3.5 * np.pi / 2 - 2 * np.pi))  # ATTITUDE.yaw is in [−π, π)
    assert view[0, 2] == pytest.approx(yaw32 % (2 * np.pi), abs=0) and 0 <= view[0, 2] < 2 * np.pi
    vn, ve = np.float32(12.3456789 * np.cos(st[0, 2])), np.float32(12.3456789 * np.sin(st[0, 2]))
    assert view[0, 3] == np.hypot(float(vn), float(ve))
    assert abs(view[0, 0] - st[0, 0]) < 1e-5 and view[0, 0] != st[0, 0]
    vel, rate = mavlink_setpoint(np.array([[1.1, 2.2]]), np.array([0.3]))
    assert vel[0, 0] == float(np.float32(1.1)) and rate[0] == float(np.float32(0.3))


def test_float32_link_changes_the_path_by_rounding_only(cfg):
    """The MAVLink-precision flight (what the SITL flies) stays within centimetres of the
    float64 one on a field-following flight and keeps its outcome."""
    sc = builtin("open")
    ctl = lambda: ApfController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default)  # noqa: E731
    a = run_episodes([sc], ctl(), cfg, record=True)
    b = run_episodes([sc], ctl(), cfg, record=True, mavlink_float32=False)
    n = min(a.leader_path.shape[0], b.leader_path.shape[0])
    dev = np.abs(a.leader_path[:n] - b.leader_path[:n]).max()
    assert 0 < dev < 0.05 and a.outcome[0] == b.outcome[0]


def test_formation_settles_after_the_leader_arrives(cfg):
    """The episode goes on after the leader's arrival until the followers are in their slots
    and at rest (or 100 steps); swarm success follows its definition."""
    from uavbridge.scenario import builtin
    from uavbridge.sim import SETTLE_STEPS, SLOT_TOLERANCE_M

    sc = builtin("several")
    ctl = EscapeController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default)
    res = run_episodes([sc], ctl, cfg, formation=True, record=True)
    now = run_episodes([sc], EscapeController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default), cfg,
                       formation=True, settle_steps=0)
    assert res.outcome[0] == SUCCESS and res.steps[0] == now.steps[0]  # the leader's flight is the same
    assert 0 < res.settle_steps[0] <= SETTLE_STEPS and now.settle_steps[0] == 0
    assert len(res.trace.pos) == res.steps[0] + res.settle_steps[0]  # the settling is flown and recorded
    # arrival figures are the same; settling brings the formation closer
    assert res.rmse_arrival_m[0] == now.rmse_arrival_m[0] == pytest.approx(res.trace.rmse[res.steps[0] - 1][0])
    lead = sc.consensus(cfg.consensus).leader_id - 1
    # settling brings the formation closer, unless every follower was in its slot at arrival
    # already (then it only comes to rest)
    from uavbridge.step import slot_errors
    off = np.asarray(sc.consensus(cfg.consensus).offsets_ned_m, float)[None]
    at_arrival = slot_errors(np.asarray(res.trace.pos[res.steps[0] - 1]), off, lead)[0]
    in_slot = np.all(np.delete(at_arrival, lead) <= SLOT_TOLERANCE_M)
    assert res.rmse_settled_m[0] < res.rmse_arrival_m[0] or in_slot
    # settled (in slot, at rest) or the settling ran out of steps
    assert res.slot_error_m[0] <= SLOT_TOLERANCE_M or res.settle_steps[0] == SETTLE_STEPS
    held = np.asarray(res.trace.pos)[res.steps[0]:, 0, lead]  # the leader holds near the goal
    assert np.all(np.linalg.norm(held - np.asarray(sc.goal_m), axis=-1) <= 2 * sc.goal_radius_m)
    ok = (res.slot_error_m[0] <= SLOT_TOLERANCE_M and res.inter_vehicle_collisions[0] == 0
          and res.follower_collisions[0] == 0)
    assert bool(res.swarm_success[0]) == ok
    assert res.min_gap_m[0] > 0 and np.isfinite(res.mean_rmse_m[0])


def test_swarm_success_needs_every_follower_in_its_slot(cfg):
    from uavbridge.scenario import builtin

    sc = builtin("several")
    res = run_episodes([sc], EscapeController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default), cfg,
                       formation=True, settle_steps=0)
    assert res.outcome[0] == SUCCESS
    assert bool(res.swarm_success[0]) == bool(res.slot_error_m[0] <= 5.0)


def _crossing_wedge(n: int):
    """An n-vehicle wedge (fly's builder) whose followers start mirrored *ahead* of the
    leader: to reach their slots every one flies back through the others and the leader."""
    from uavbridge.flight.plan import wedge_formation
    from uavbridge.scenario import parse_scenario
    f = wedge_formation(n)
    starts = [[300.0 - x, 300.0 - y] for x, y in f["offsets"]]  # mission x = north here
    return parse_scenario({"name": f"cross{n}", "arena": {"width": 600, "height": 600}, "start": [300, 300],
                           "goal": [500, 300], "max_steps": 400, "obstacles": [],
                           "formation": {**f, "starts": starts}})


def test_twelve_vehicle_formation_never_touches_by_the_filter_alone(cfg):
    """A 12-vehicle wedge crossing itself, with the formation law's own separation switched
    off: the safety filter alone keeps every pair apart (without it, they collide)."""
    no_sep = replace(cfg, consensus=replace(cfg.consensus, k_sep=0.0, k_damp_separation=0.0,
                                            leader_separation_scale=0.0))
    sc = _crossing_wedge(12)
    on = run_episodes([sc], ApfController(no_sep, 1.5, 100.0), no_sep, formation=True)
    assert on.inter_vehicle_collisions[0] == 0
    assert on.min_gap_m[0] >= no_sep.safety.margin_vehicle_m - 0.1
    off_cfg = replace(no_sep, safety=replace(no_sep.safety, enabled=False))
    off = run_episodes([sc], ApfController(off_cfg, 1.5, 100.0), off_cfg, formation=True)
    assert off.inter_vehicle_collisions[0] > 0  # the case is a real one


def test_twelve_vehicle_wedge_on_several_has_no_contact(cfg):
    """The default configuration: `several` flown by fly's 12-wedge, spawned in free space."""
    from uavbridge.flight.plan import with_vehicles
    from uavbridge.spawn import free_starts
    sc, _moved = free_starts(with_vehicles(builtin("several"), 12), cfg)
    res = run_episodes([sc], EscapeController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default), cfg, formation=True)
    assert res.outcome[0] == SUCCESS
    assert res.inter_vehicle_collisions[0] == 0 and res.follower_collisions[0] == 0 and res.min_gap_m[0] > 0.0


def _free(name: str, goal: list, obstacles: list, max_steps: int = 400):
    from uavbridge.scenario import parse_scenario
    return parse_scenario({"name": name, "arena": {"width": 600, "height": 600}, "start": [100, 300], "goal": goal,
                           "start_heading": 0.0, "obstacles": obstacles, "max_steps": max_steps})


@pytest.mark.parametrize("airframe", ["unicycle", "multicopter"])
def test_rows_that_ended_leave_the_batch_and_the_rest_fly_on_unchanged(cfg, airframe):
    """run_episodes steps only the rows still flying or settling: every row of a formation
    batch whose episodes end at different steps (arrivals and their settling, timeouts, a
    mover) gives, to the bit, what it gives in a batch of two beside a copy of itself (a
    batch that never shrinks); after its end its trace repeats its last state and its
    commands and gains are NaN."""
    from uavbridge.cli.airframe_flag import config_with_airframe
    from uavbridge.cli.args import make_controller
    from uavbridge.sim import EpisodeResults

    cfg = config_with_airframe(cfg, airframe)
    scs = [_free("near", [180, 300], []),
           _free("round", [260, 320], [{"shape": "circle", "center": [180, 300], "radius": 10}]),
           _free("mover", [230, 280], [{"shape": "circle", "center": [170, 260], "radius": 8, "velocity": [0, 4]}]),
           _free("capped", [500, 300], [{"shape": "square", "center": [250, 300], "side": 30}], max_steps=50),
           _free("blocked", [200, 300], [{"shape": "square", "center": [160, 300], "side": 40}], max_steps=130)]
    ctl = make_controller("td3-apf", None, None, None, cfg)  # run_episodes resets it
    res = run_episodes(scs, ctl, cfg, formation=True, record=True, settle_steps=40)
    end = res.steps + res.settle_steps
    assert len(set(end.tolist())) >= 4 and np.any(res.settle_steps > 0) and np.any(res.outcome == TIMEOUT)
    tr = res.trace.arrays()
    for i, sc in enumerate(scs):
        ref = run_episodes([sc, sc], ctl, cfg, formation=True, record=True, settle_steps=40)
        for key in EpisodeResults.ARRAYS:
            assert np.array_equal(getattr(res, key)[i], getattr(ref, key)[0], equal_nan=True), (sc.name, key)
        n = int(end[i])
        for key, val in ref.trace.arrays().items():
            mine = tr[key][:, i, :len(sc.obstacles)] if key == "obstacles" else tr[key][:, i]  # the batch pads them
            assert np.array_equal(mine[:n], val[:, 0]), (sc.name, key)
            after = mine[n:]
            if key in ("cmd", "gains"):
                assert np.all(np.isnan(after)), (sc.name, key)
            else:  # frozen: its last positions, speeds, RMSE and obstacles
                assert np.array_equal(after, np.broadcast_to(val[-1, 0], after.shape)), (sc.name, key)
