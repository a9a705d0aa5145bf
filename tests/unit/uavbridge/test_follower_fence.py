"""SafetyConfig.follower_fence: a follower's filter keeps clear of the geofence's walls
(step.follower_command's ``fence``), as a leader's does; off, the walls are not its hazards."""

from dataclasses import replace

import numpy as np

from uavbridge import step as S
from uavbridge.config import DEFAULT


def _cmd(fence_on: bool):
    cfg = DEFAULT
    sf = replace(cfg.safety, follower_fence=fence_on)
    view = np.array([[495.0, 250.0, 0.0, 20.0]])  # 20 m/s north, 5 m short of the north wall at 500 m
    z2, zk = np.zeros((1, 1, 2)), np.zeros((1, 1), bool)
    # its slot (the leader's offset) far ahead to the north: the formation pull accelerates it
    return S.follower_command(view, np.array([[[900.0, 250.0]]]), np.array([[[20.0, 0.0]]]), z2, np.ones((1, 1)),
                              np.zeros((1, 2)), z2, zk, z2, z2, zk, cfg.consensus, cfg.kin, sf,
                              fence=(np.array([[0.0, 0.0]]), np.array([[500.0, 500.0]]), cfg.sensor))


def test_a_follower_brakes_before_its_geofence_with_the_fence_on():
    on, off = _cmd(True), _cmd(False)
    assert off[0, 0] > 0.0, off  # pulled on into the wall: eq 9's clip would hold it there
    assert on[0, 0] < 0.0, on  # braking short of it
