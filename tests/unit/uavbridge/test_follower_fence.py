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


def test_a_vehicle_pinned_on_the_fence_is_not_taken_to_fly_through_it():
    """SafetyConfig.fence_pinned_m: a neighbour on the west wall (east 0.2 m) whose state says
    it flies 6 m/s west is not flying away from a follower 15 m east of it that flies west
    at 6 m/s (eq 9's clip holds it there): the follower brakes; crediting the neighbour's
    stopping path away from it (0 = off) lets it fly on into it (validation-0-0007, 48 UAVs)."""
    held = S.fence_held_velocity(np.array([[[100.0, 0.2], [100.0, 250.0], [499.8, 3.0]]]),
                                 np.array([[[1.0, -6.0], [1.0, -6.0], [2.0, 5.0]]]),
                                 np.array([[0.0, 0.0]]), np.array([[500.0, 500.0]]), 0.5)
    assert np.array_equal(held, [[[1.0, 0.0], [1.0, -6.0], [0.0, 5.0]]])  # only what would cross a wall

    def cmd(pinned_m: float):
        cfg = DEFAULT
        sf = replace(cfg.safety, fence_pinned_m=pinned_m)
        view = np.array([[100.0, 15.0, -np.pi / 2, 6.0]])  # 6 m/s west, 15 m east of its neighbour
        z2, zk = np.zeros((1, 1, 2)), np.zeros((1, 1), bool)
        p_o, v_o = np.array([[[100.0, 0.2]]]), np.array([[[0.0, -6.0]]])
        # its slot far to the west (beyond the wall): the pull keeps it flying west
        return S.follower_command(view, np.array([[[100.0, -400.0]]]), np.array([[[0.0, -6.0]]]), z2,
                                  np.ones((1, 1)), np.zeros((1, 2)), z2, zk, p_o, v_o, np.ones((1, 1), bool),
                                  cfg.consensus, cfg.kin, sf,
                                  fence=(np.array([[0.0, 0.0]]), np.array([[500.0, 500.0]]), cfg.sensor))

    on, off = cmd(0.5), cmd(0.0)
    assert off[0, 0] > 0.0, off  # credited with flying away at 6 m/s: the pull accelerates it
    assert on[0, 0] < 0.0, on  # the neighbour is held there: it brakes
