"""A multicopter's perception hands its obstacle-motion estimate and its filter the range
profile's local minima (SensorConfig.motion_points); its controllers still read the runs'
nearest points (step.filter_hazards rebuilds them)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from unit_worlds import make_world
from uavbridge import step as S
from uavbridge.cli.airframe_flag import config_with_airframe
from uavbridge.config import DEFAULT, MULTICOPTER, Config, KinematicsConfig, SensorConfig
from uavbridge.leader import FieldOutput, LeaderContext
from uavbridge.models.airframe import Multicopter
from uavbridge.models.obstacle_motion import ObstacleMotion
from uavbridge.models.sensor import local_minima, perceive, scan_cm
from uavbridge.models.world import step_obstacles

MC = replace(KinematicsConfig(), airframe=MULTICOPTER)
RUNS = Config(kin=MC, sensor=SensorConfig(motion_points="runs"))
MINIMA = Config(kin=MC, sensor=SensorConfig(motion_points="local_minima"))
SENSOR = MINIMA.sensor
HOME = np.array([300.0, 300.0])


def _wall_and_block(block_vel=(0.0, 0.0)):
    """A wall 14.5 m south of HOME along its whole east-west extent and a block 25 m east,
    whose returns are one run with the wall's."""
    wall = [("square", (HOME[0] - 20.0, HOME[1] + x), 11.0) for x in range(-40, 100, 20)]
    return make_world(wall + [("square", (HOME[0], HOME[1] + 30.0), 5.0)],
                      velocities=[(0.0, 0.0)] * len(wall) + [block_vel])


def _block(pts, valid):
    """Sectors (...,) that see the block (north within 5 m of HOME, east beyond 20 m)."""
    return valid & (np.abs(pts[..., 0]) < 5.0) & (pts[..., 1] > 20.0)


def test_both_airframes_configs_ask_for_the_local_minima():
    assert config_with_airframe(DEFAULT, MULTICOPTER).sensor.motion_points == "local_minima"
    assert DEFAULT.sensor.motion_points == "local_minima"  # the unicycle's followers: hidden movers


def test_local_minima_split_a_block_from_the_wall_it_is_one_run_with():
    scan = scan_cm(HOME[None, None], _wall_and_block(), SENSOR)[:, 0]
    rel, mask = perceive(scan, SENSOR)
    lm, lm_mask = local_minima(scan, SENSOR)
    assert not _block(rel, mask).any()  # one run: its nearest point is the wall's
    assert _block(lm, lm_mask).sum() == 1 and lm_mask.sum() == mask.sum() + 1


def test_every_runs_nearest_point_is_a_local_minimum():
    rng = np.random.default_rng(0)
    scans = rng.integers(100, 6000, size=(400, 72))
    scans = np.where(rng.random((400, 72)) < 0.3, 6001, scans)  # no return
    scans[:5] = 6001
    scans[5:10] = 3000  # one ring: every sector the same distance
    rel, mask = perceive(scans, SENSOR)
    lm, lm_mask = local_minima(scans, SENSOR)
    assert lm_mask.sum(axis=-1).max() <= SENSOR.sectors // 2
    for r, m, q, qm in zip(rel, mask, lm, lm_mask):
        for p in r[m]:
            assert np.min(np.linalg.norm(q[qm] - p, axis=-1)) < 1e-9


def _closing(cfg):
    """The filter's sectors, their closing speeds and the rest of filter_hazards after two
    scans of the block closing in at 5 m/s beside the wall, seen from a hovering vehicle."""
    world = _wall_and_block((0.0, -5.0))
    view = Multicopter.telemetry_view(Multicopter.spawn(np.array([[*HOME, 0.0, 0.0]])), False)
    memory = ObstacleMotion()
    for _ in range(2):
        scan = scan_cm(HOME[None, None], world, cfg.sensor)[:, 0]
        rel, mask = S.perception(scan, cfg.sensor)
        closing = S.obstacle_motion(memory, view, rel, mask, cfg)
        world = step_obstacles(world, cfg.kin.dt_s)
    return S.filter_hazards(scan, rel, mask, cfg, closing), scan, rel, mask, closing


def test_a_mover_in_one_run_with_a_wall_gets_its_closing_speed():
    (pts, valid, w, *_), *_ = _closing(MINIMA)
    block = _block(pts, valid)
    assert block.any() and np.allclose(w[block], 5.0, atol=0.3)
    assert np.all(w[valid & (pts[..., 0] < -10.0)] < 0.3)  # the wall stands still
    # the runs' nearest points (the filter before): the block is the wall's run, static
    (pts, valid, w), *_ = _closing(RUNS)
    assert np.all(w[_block(pts, valid)] == 0.0)


def test_the_controllers_read_the_runs_nearest_points():
    hz, scan, rel, mask, closing = _closing(MINIMA)
    runs, runs_mask = perceive(scan, SENSOR)
    assert len(hz) == 6 and np.array_equal(hz[3], runs) and np.array_equal(hz[4], runs_mask)
    assert np.all(hz[5][~runs_mask] == 0.0)
    # the follower law on the runs (their closing speeds), the filter on the sectors
    view = Multicopter.telemetry_view(Multicopter.spawn(np.array([[*HOME, 0.0, 0.0]])), False)
    nbr = (np.array([[[HOME[0] - 30.0, HOME[1]]]]), np.zeros((1, 1, 2)), np.zeros((1, 1, 2)), np.ones((1, 1)))
    others = (np.zeros((1, 0, 2)), np.zeros((1, 0, 2)), np.zeros((1, 0), bool))
    cc = MINIMA.consensus
    got = S.follower_command(view, *nbr, np.zeros((1, 2)), rel, mask, *others, cc, MC, MINIMA.safety, closing, hz)
    want = S.follower_command(view, *nbr, np.zeros((1, 2)), runs, runs_mask, *others, cc, MC, MINIMA.safety, hz[5],
                              hz[:3])
    assert np.array_equal(got, want)
    # the leader's controller is handed the runs' nearest points
    seen = []

    class Probe:
        def reset(self, batch, rows=None):
            pass

        def act(self, ctx):
            seen.append(ctx)
            z = np.zeros((1, 2))
            return FieldOutput(z, z, z, np.zeros(1), np.zeros(1), np.zeros(1))

    ctx = LeaderContext(view, HOME[None] + 100.0, rel, mask, np.array([[600.0, 600.0]]), np.zeros((1, 2)),
                        np.array([800]))
    S.leader_command(Probe(), ctx, MINIMA, hazards=hz)
    assert np.array_equal(seen[0].rel_m, runs) and np.array_equal(seen[0].mask, runs_mask)


def test_the_unicycles_filter_and_controllers_keep_the_runs():
    """Its perception hands the obstacle-motion estimate the local minima (the followers'
    hidden movers); its filter (static) and its controllers read the runs' nearest points."""
    scan = scan_cm(HOME[None, None], _wall_and_block(), DEFAULT.sensor)[:, 0]
    rel, mask = S.perception(scan, DEFAULT.sensor)
    want = perceive(scan, DEFAULT.sensor)
    assert np.array_equal((rel, mask)[1].sum(), want[1].sum() + 1)  # the block is a minimum of its own
    hz = S.filter_hazards(scan, rel, mask, DEFAULT, np.zeros(mask.shape))
    assert len(hz) == 6 and hz[2] is None
    for pts, pts_mask in (hz[:2], hz[3:5]):
        assert np.array_equal(pts, want[0]) and np.array_equal(pts_mask, want[1])
    runs = replace(DEFAULT, sensor=replace(DEFAULT.sensor, motion_points="runs"))
    rel, mask = S.perception(scan, runs.sensor)
    assert np.array_equal(rel, want[0]) and len(S.filter_hazards(scan, rel, mask, runs)) == 3


def test_a_bad_motion_points_is_refused():
    with pytest.raises(ValueError, match="motion_points"):
        SensorConfig(motion_points="sectors")
