"""Movers' velocity vectors estimated on board from successive OBSTACLE_DISTANCE scans
(obstacle_motion.minima_circles / MoverTracks, step.mover_tracks), and what a multicopter
follower does with them (consensus.mover_sidestep, the filter's movers' barrier)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from unit_worlds import make_world
from uavbridge import step as S
from uavbridge.cli.airframe_flag import config_with_airframe
from uavbridge.config import DEFAULT, MULTICOPTER
from uavbridge.models.airframe import AccelEstimate, Multicopter
from uavbridge.models.obstacle_motion import MoverTracks, ObstacleMotion
from uavbridge.models.sensor import scan_cm
from uavbridge.models.world import step_obstacles

_MC = config_with_airframe(DEFAULT, MULTICOPTER)
MC = replace(_MC, consensus=replace(_MC.consensus, mover_tracks=True))  # off by default (docs)
DT = MC.kin.dt_s


def _track(world, p0, vehicle_vel, steps=30, cfg=MC):
    """The tracks a vehicle at p0 flying vehicle_vel reports over ``steps`` scans, and the
    true world at each."""
    mem = MoverTracks()
    p = np.asarray(p0, float)
    out = []
    for _ in range(steps):
        pos = p[None, None]
        scan = scan_cm(pos, world, cfg.sensor)
        rel, mask = S.perception(scan, cfg.sensor)
        view = np.zeros((1, 1, 4))
        view[..., :2] = pos
        tr = S.mover_tracks(mem, scan, view, rel, mask, cfg)
        out.append((tr, p.copy(), world))
        world = step_obstacles(world, DT)
        p = p + np.asarray(vehicle_vel, float) * DT
    return out


def _known(tr, cfg=MC):
    c, r, v, n, _seg = tr
    k = n[0, 0] >= cfg.consensus.track_min_scans
    return c[0, 0][k], r[0, 0][k], v[0, 0][k]


@pytest.mark.parametrize("vehicle_vel", [[0.0, 0.0], [4.0, -3.0], [5.0, 8.0]])
def test_a_moving_disc_is_tracked_to_its_true_velocity_and_centre(vehicle_vel):
    world = make_world([("circle", (340.0, 330.0), 12.0)], velocities=[(3.0, -4.0)])
    run = _track(world, (300.0, 300.0), vehicle_vel)
    last = run[-1]
    c, r, v = _known(last[0])
    assert len(v) == 1
    assert np.linalg.norm(v[0] - [3.0, -4.0]) < 0.1
    assert abs(r[0] - 12.0) < 0.1
    assert np.linalg.norm(last[1] + c[0] - last[2].centers_m[0, 0]) < 0.1
    # known after track_min_scans scans, never before
    for k, (tr, _p, _w) in enumerate(run):
        assert (len(_known(tr)[2]) > 0) == (k + 1 >= MC.consensus.track_min_scans)


def test_a_static_disc_tracks_at_rest_whatever_the_vehicle_does():
    world = make_world([("circle", (340.0, 330.0), 15.0)])
    for vel in ([0.0, 0.0], [5.0, 5.0], [0.0, -15.0]):
        _c, _r, v = _known(_track(world, (300.0, 300.0), vel, steps=15)[-1][0])
        assert len(v) == 1 and np.linalg.norm(v[0]) < 0.1, (vel, v)


def test_a_square_seen_at_a_corner_is_tracked_by_its_corner():
    world = make_world([("square", (340.0, 340.0), 7.5)], velocities=[(-4.0, 1.0)])
    run = _track(world, (300.0, 300.0), [0.0, 0.0], steps=12)
    c, r, v = _known(run[-1][0])
    assert len(v) == 1 and r[0] == 0.0
    assert np.linalg.norm(v[0] - [-4.0, 1.0]) < 0.1
    corner = run[-1][2].centers_m[0, 0] - 7.5  # the corner facing the vehicle (south-west)
    assert np.linalg.norm(run[-1][1] + c[0] - corner) < 0.2


def test_a_flat_face_gives_no_track():
    # the vehicle in front of the square's west face: one face seen, its motion along itself not
    world = make_world([("square", (300.0, 340.0), 7.5)], velocities=[(3.0, 0.0)])
    _c, _r, v = _known(_track(world, (300.0, 300.0), [3.0, 0.0], steps=12)[-1][0])
    assert len(v) == 0


def test_the_unicycle_tracks_nothing():
    world = make_world([("circle", (340.0, 330.0), 12.0)], velocities=[(3.0, -4.0)])
    assert _track(world, (300.0, 300.0), [0.0, 0.0], steps=3, cfg=DEFAULT)[-1][0] is None


HOME = np.array([300.0, 300.0])
LEADER = np.array([300.0, 380.0])  # hovering 80 m east: the follower's slot is HOME


def _pinned(radius=10.0):
    """A multicopter follower at rest at HOME in its slot; a row of blocks 8 m south of it
    (east-west, 60 m long); a mover of radius ``radius`` coming straight at it from the
    north at 5 m/s, from 90 m out (the follower settles first): straight away from it is the
    blocks."""
    blocks = [("square", (HOME[0] - 12.0, HOME[1] + y), 4.0) for y in range(-28, 32, 8)]
    return make_world(blocks + [("circle", (HOME[0] + 90.0, HOME[1]), radius)],
                      velocities=[(0.0, 0.0)] * len(blocks) + [(-5.0, 0.0)])


def _fly(cfg, world, steps=400):
    """The follower alone (its law and filter, a multicopter) for ``steps``: (hit, path)."""
    cc, kin = cfg.consensus, cfg.kin
    state = Multicopter.spawn(np.array([[[*HOME, 0.0, 0.0]]]))
    om, acc_mem, tracks_mem = ObstacleMotion(), AccelEstimate(), MoverTracks()
    lo, hi = world.arena_min_m[:, None, :], world.arena_max_m[:, None, :]
    path = []
    for _ in range(steps):
        view = S.telemetry_view(state, False, kin)
        scan = scan_cm(state[..., :2], world, cfg.sensor)
        rel, mask = S.perception(scan, cfg.sensor)
        closing = S.obstacle_motion(om, view, rel, mask, cfg)
        hz = S.filter_hazards(scan, rel, mask, cfg, closing)
        acc = S.own_acceleration(acc_mem, view, cfg)
        tracks = S.mover_tracks(tracks_mem, scan, view, rel, mask, cfg)
        lead = S.trail_view(scan, LEADER[None, None], HOME - LEADER, np.zeros(2), np.ones((1, 1), bool), cfg.sensor)
        none = np.zeros((1, 1, 1), bool)
        cmd = S.follower_command(view, LEADER[None, None, None], np.zeros((1, 1, 1, 2)),
                                 np.zeros((1, 1, 1, 2)), np.ones((1, 1, 1)), (HOME - LEADER)[None, None],
                                 rel, mask, LEADER[None, None, None], np.zeros((1, 1, 1, 2)), none, cc, kin,
                                 cfg.safety, closing, hz, acc, None, None, lead, (lo, hi, cfg.sensor), tracks)
        vel, rate = S.crossing(view, cmd, kin, False, *S.crossing_telemetry(state, kin, False))
        state, world = S.advance(state, S.inner_loop(state, vel, rate, kin), world, kin)
        path.append(state[0, 0, :2].copy())
        hit, _ = S.obstacle_contacts(state[..., :2], world, kin)
        if hit.any():
            return True, np.array(path)
    return False, np.array(path)


OFF = replace(MC, consensus=replace(MC.consensus, mover_tracks=False))


def test_a_pinned_multicopter_follower_steps_out_of_the_movers_path_and_comes_back():
    hit, path = _fly(MC, _pinned())
    assert not hit
    assert np.abs(path[:, 1] - HOME[1]).max() > 10.0  # out of the mover's path, across it
    assert np.linalg.norm(path[-1] - HOME) < 5.0  # back in its slot once it has passed


def test_without_the_movers_velocities_the_pinned_follower_is_struck():
    hit, _ = _fly(OFF, _pinned())
    assert hit


def test_stacked_track_memories_evolve_row_by_row_as_each_alone():
    from uavbridge.models import memory_rows as rows
    world = make_world([("circle", (340.0, 330.0), 12.0), ("square", (250.0, 260.0), 7.5)],
                       velocities=[(3.0, -4.0), (-2.0, 4.0)])
    starts = [np.array([300.0, 300.0]), np.array([280.0, 310.0])]
    alone = [MoverTracks(), MoverTracks()]
    outs_alone, outs_batch = [], []
    w = world
    for step in range(8):
        pos = [p + step * DT * np.array([1.0, 2.0]) for p in starts]
        scans = [scan_cm(p[None, None], w, MC.sensor) for p in pos]
        per = []
        for mem, p, sc in zip(alone, pos, scans):
            rel, mask = S.perception(sc, MC.sensor)
            view = np.zeros((1, 1, 4))
            view[..., :2] = p
            per.append(S.mover_tracks(mem, sc, view, rel, mask, MC))
        outs_alone.append(per)
        w = step_obstacles(w, DT)
    # the same scans through one stacked memory of two rows, split back each step
    mems = [MoverTracks(), MoverTracks()]
    w = world
    for step in range(8):
        pos = [p + step * DT * np.array([1.0, 2.0]) for p in starts]
        sc = np.concatenate([scan_cm(p[None, None], w, MC.sensor) for p in pos])
        rel, mask = S.perception(sc, MC.sensor)
        view = np.zeros((2, 1, 4))
        view[:, 0, :2] = pos
        batch = rows.stack(mems)
        got = S.mover_tracks(batch, sc, view, rel, mask, MC)
        rows.unstack(batch, mems)
        for i in range(2):
            for a, b in zip(got, outs_alone[step][i]):
                np.testing.assert_array_equal(a[i:i + 1], b)
        w = step_obstacles(w, DT)
    assert any((o[i][3] >= MC.consensus.track_min_scans).any() for o in outs_alone for i in range(2))
