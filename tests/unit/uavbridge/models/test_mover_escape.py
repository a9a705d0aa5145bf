"""A follower boxed in between a mover and an obstacle behind it escapes sideways
(ConsensusConfig.mover_escape, consensus.mover_escape), and a mover that is one run of
returns with a wall is seen by the follower's law (ConsensusConfig.hidden_movers with
SensorConfig.motion_points "local_minima", step.hidden_movers)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from unit_worlds import make_world
from uavbridge import step as S
from uavbridge.config import DEFAULT, Config
from uavbridge.models import consensus as cons
from uavbridge.models.obstacle_motion import ObstacleMotion
from uavbridge.models.sensor import scan_cm
from uavbridge.models.world import step_obstacles

HOME = np.array([300.0, 300.0])
LEADER = np.array([300.0, 380.0])  # hovering 80 m east: the follower's slot is HOME


def _boxed(mover_x: float = 340.0, wall: bool = True):
    """A follower at rest at HOME (heading north) in its slot; a row of blocks 5 m south of
    it (east-west, 60 m long); a mover of radius 10 m coming straight at it from the north
    at 5 m/s."""
    blocks = [("square", (HOME[0] - 9.0, HOME[1] + y), 4.0) for y in range(-28, 32, 8)] if wall else []
    obstacles = blocks + [("circle", (mover_x, HOME[1]), 10.0)]
    vel = [(0.0, 0.0)] * len(blocks) + [(-5.0, 0.0)]
    return make_world(obstacles, velocities=vel)


def _fly(cfg: Config, world, steps: int = 200) -> tuple[bool, np.ndarray]:
    """Fly the follower alone (its law and filter, the unicycle) for ``steps``; (hit, path)."""
    cc, kin = cfg.consensus, cfg.kin
    state = np.array([[[*HOME, 0.0, 0.0]]])  # (B, V, 4)
    memory = ObstacleMotion()
    lo, hi = world.arena_min_m[:, None, :], world.arena_max_m[:, None, :]
    path = []
    for _ in range(steps):
        view = S.telemetry_view(state, False, kin)
        scan = scan_cm(state[..., :2], world, cfg.sensor)
        rel, mask = S.perception(scan, cfg.sensor)
        closing = S.obstacle_motion(memory, view, rel, mask, cfg)
        hz = S.filter_hazards(scan, rel, mask, cfg, closing)
        lead = S.trail_view(scan, LEADER[None, None], HOME - LEADER, np.zeros(2), np.ones((1, 1), bool), cfg.sensor)
        none = np.zeros((1, 1, 1), bool)
        cmd = S.follower_command(view, LEADER[None, None, None], np.zeros((1, 1, 1, 2)),
                                 np.zeros((1, 1, 1, 2)), np.ones((1, 1, 1)), (HOME - LEADER)[None, None],
                                 rel, mask, LEADER[None, None, None], np.zeros((1, 1, 1, 2)), none, cc, kin,
                                 cfg.safety, closing, None if len(hz) == 3 else hz, None, None, None, lead,
                                 (lo, hi, cfg.sensor))
        vel, rate = S.crossing(view, cmd, kin, False)
        state, world = S.advance(state, S.inner_loop(state, vel, rate, kin), world, kin)
        path.append(state[0, 0, :2].copy())
        hit, _ = S.obstacle_contacts(state[..., :2], world, kin)
        if hit.any():
            return True, np.array(path)
    return False, np.array(path)


ON = DEFAULT
OFF = replace(ON, consensus=replace(ON.consensus, mover_escape=False))


def test_a_follower_boxed_in_by_a_mover_escapes_sideways():
    hit, path = _fly(ON, _boxed())
    assert not hit
    assert np.abs(path[:, 1] - HOME[1]).max() > 10.0  # out of the mover's line of approach


def test_without_the_escape_the_boxed_follower_is_struck():
    hit, _ = _fly(OFF, _boxed())
    assert hit


def test_the_way_out_is_straight_away_unless_that_way_is_blocked():
    """A mover 8 m north closing at 5 m/s; the follower's scan: nothing, or a block 5 m
    south of it (the corridor behind it blocked)."""
    cc, kin = DEFAULT.consensus, DEFAULT.kin
    rel = np.array([[[8.0, 0.0], [-5.0, 0.0]]])
    closing = np.array([[5.0, 0.0]])
    for behind, sideways in ((False, False), (True, True)):
        mask = np.array([[True, behind]])
        threat, on, j, d = cons.mover_escape(HOME[None], rel, mask, closing, (rel, mask, None, None), cc, kin)
        assert threat[0] and j[0] == 0 and on[0] == sideways
        if sideways:
            assert abs(d[0, 0]) < 0.9 and d[0, 0] <= 0.0  # out of the mover's line, never toward it
        else:
            np.testing.assert_allclose(d[0], [-1.0, 0.0])
    # a slow point (0.4 m/s) or one 3 s away (20 m at 5 m/s) threatens nobody
    assert cons.mover_escape(HOME[None], rel, np.array([[True, True]]), np.array([[0.4, 0.0]]),
                             (rel, np.ones((1, 2), bool), None, None), cc, kin) is None
    far = np.array([[[21.0, 0.0], [-5.0, 0.0]]])
    assert cons.mover_escape(HOME[None], far, np.ones((1, 2), bool), closing, (far, np.ones((1, 2), bool), None, None),
                             cc, kin) is None


def test_free_length_stops_at_a_point_in_the_corridor_and_at_the_geofence():
    dirs = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    pts = np.array([[10.0, 1.0], [0.0, -20.0]])
    free = cons.free_length(np.array([50.0, 50.0]), dirs, pts, np.ones(2, bool), 2.0, 60.0,
                            np.array([0.0, 0.0]), np.array([600.0, 80.0]))
    assert free[0] == pytest.approx(10.0 - np.sqrt(3.0))  # the point 1 m off the path, 2 m corridor
    assert free[1] == pytest.approx(80.0 - 2.0 - 50.0)  # the east wall, less the corridor
    assert free[2] == pytest.approx(50.0 - 2.0)  # the south wall (nothing in the scan that way)


def test_the_law_sees_a_mover_that_is_one_run_with_a_wall():
    """A mover passing just in front of a wall: one run, whose nearest point is the wall's."""
    wall = [("square", (HOME[0] + 20.0 + 6.0, HOME[1] + y), 6.0) for y in range(-60, 72, 12)]
    world = make_world(wall + [("circle", (HOME[0] + 17.0, HOME[1] + 30.0), 3.0)],
                       velocities=[(0.0, 0.0)] * len(wall) + [(0.0, -5.0)])
    cfg = ON
    view = S.telemetry_view(np.array([[[*HOME, 0.0, 0.0]]]), False, cfg.kin)
    memory = ObstacleMotion()
    for _ in range(2):
        scan = scan_cm(view[..., :2], world, cfg.sensor)
        rel, mask = S.perception(scan, cfg.sensor)
        closing = S.obstacle_motion(memory, view, rel, mask, cfg)
        world = step_obstacles(world, cfg.kin.dt_s)
    hz = S.filter_hazards(scan, rel, mask, cfg, closing)
    runs, runs_mask, runs_closing = hz[3:6]
    assert not np.any(runs_mask & (runs_closing > 0.5))  # the runs' points: nothing moves
    law, law_mask, law_closing = S.hidden_movers(runs, runs_mask, runs_closing, rel, mask, closing, cfg.consensus)
    assert np.sum(law_mask & (law_closing > 3.0)) == 1  # the mover, closing in
    # with the escape's closing-speed gate above every mover, nothing is added
    hi = replace(cfg.consensus, mover_escape_closing_m_s=20.0)
    np.testing.assert_array_equal(S.hidden_movers(runs, runs_mask, runs_closing, rel, mask, closing, hi)[1], runs_mask)
