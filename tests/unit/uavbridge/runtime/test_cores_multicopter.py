"""The agents' cores fly a multicopter's filter as the offline step does: every sector's
return, the movers' closing speeds and its own acceleration from successive telemetry
velocities (step.filter_hazards, step.obstacle_motion, step.own_acceleration), and a hold
drops those memories (cores.forget)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from uavbridge import step as S
from uavbridge.cli import args as A
from uavbridge.config import Config
from uavbridge.models import consensus as cons
from uavbridge.models.kinematics import velocity_ned
from uavbridge.models.obstacle_motion import ObstacleMotion
from uavbridge.models.airframe import AccelEstimate
from uavbridge.models.sensor import scan_cm
from uavbridge.runtime.cores import FollowerCore, Mission
from uavbridge.scenario import builtin

CFG = A.config_with_airframe(Config(), "multicopter")


def _states(sc, rng):
    st = np.zeros((6, 4))
    st[:, :2] = np.asarray(sc.start_m) + rng.normal(size=(6, 2)) * 20
    st[:, 2] = rng.uniform(0, 6.28, 6)
    st[:, 3] = rng.uniform(0, 20, 6)
    return st


def test_the_follower_core_is_the_offline_step_of_a_multicopter():
    sc = builtin("several")
    m = Mission.from_scenario(sc, CFG)
    world = sc.world()
    topo = cons.Topology.from_config(m.consensus)
    off = topo.offsets_m
    omask = ~np.eye(6, dtype=bool)[None]
    rng = np.random.default_rng(5)
    first = _states(sc, rng)
    second = first.copy()
    second[:, :2] += velocity_ned(first) * CFG.kin.dt_s
    second[:, 3] = np.clip(first[:, 3] + rng.uniform(-1, 1, 6), 0, None)  # accelerating: a₀ ≠ 0
    cores = {i: FollowerCore(CFG, m, i) for i in m.consensus.follower_ids}
    obstacles, accel, tracks_mem = ObstacleMotion(), AccelEstimate(), S.MoverTracks()
    for k, state in enumerate((first, second)):
        scan = scan_cm(state[None, :, :2], world, CFG.sensor)[0]
        vel = velocity_ned(state)
        heard = {i + 1: (state[i, :2], vel[i]) for i in range(6)}
        rel, mask = S.perception(scan[None], CFG.sensor)
        closing = S.obstacle_motion(obstacles, state[None], rel, mask, CFG)
        acc = S.own_acceleration(accel, state[None], CFG)
        tracks = S.mover_tracks(tracks_mem, scan[None], state[None], rel, mask, CFG)
        assert (acc is None) == (k == 0)
        pos = state[None, :, :2]
        want = S.follower_command(state[None], pos[:, topo.nbr], vel[None][:, topo.nbr], off[None][:, topo.nbr],
                                  topo.weight[None], off[None], rel, mask, pos[:, None].repeat(6, axis=1),
                                  vel[None, None].repeat(6, axis=1), omask, m.consensus, CFG.kin, CFG.safety,
                                  closing, S.filter_hazards(scan[None], rel, mask, CFG, closing), acc, tracks=tracks)
        for i, core in cores.items():
            got = core.decide(state[i - 1], scan[i - 1], heard)
            np.testing.assert_allclose(got.cmd, want[0, i - 1], atol=1e-9)
        if k == 1:  # the inputs matter here (the test can fail): without the estimate, another command
            blind = S.follower_command(state[None], pos[:, topo.nbr], vel[None][:, topo.nbr], off[None][:, topo.nbr],
                                       topo.weight[None], off[None], rel, mask, pos[:, None].repeat(6, axis=1),
                                       vel[None, None].repeat(6, axis=1), omask, m.consensus, CFG.kin, CFG.safety,
                                       closing, S.filter_hazards(scan[None], rel, mask, CFG, closing), None)
            assert not np.allclose(blind, want)
    # the same second step without the memories (what a core that was told to forget flies)
    for core in cores.values():
        core.forget()
    scan = scan_cm(second[None, :, :2], world, CFG.sensor)[0]
    vel = velocity_ned(second)
    heard = {i + 1: (second[i, :2], vel[i]) for i in range(6)}
    fresh = {i: FollowerCore(CFG, m, i).decide(second[i - 1], scan[i - 1], heard).cmd for i in cores}
    for i, core in cores.items():
        assert core.decide(second[i - 1], scan[i - 1], heard).cmd == fresh[i]
