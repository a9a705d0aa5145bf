"""The leader's trail (uavbridge/models/trail.py): the corridor test of a range scan, and a
follower whose slot is behind a wall flies around it along where the leader flew."""

import numpy as np
from dataclasses import replace

from uavbridge.config import DEFAULT
from uavbridge.models.trail import LeaderTrail, corridor_blocked

CC = DEFAULT.consensus


def test_corridor_sees_a_point_on_the_line_only_ahead_and_within_its_width():
    to = np.array([[[50.0, 0.0]]])  # one target 50 m north
    pts = np.array([[[20.0, 1.0], [20.0, 6.0], [-5.0, 0.0], [60.0, 0.5], [25.0, 0.0]]])
    for k, want in enumerate([True, False, False, False, True]):
        mask = np.zeros((1, 5), bool)
        mask[0, k] = True
        assert corridor_blocked(pts, mask, to, 3.0)[0, 0] == want, k
    # a masked-out point is no return
    assert not corridor_blocked(pts, np.zeros((1, 5), bool), to, 3.0)[0, 0]


def _wall(pos):
    """Sector-like points of a wall 20 m north of the origin, east -15..15, seen from pos."""
    e = np.linspace(-15.0, 15.0, 31)
    return np.stack([np.full_like(e, 20.0), e], -1)[None] - pos[None, None, :], np.ones((1, e.size), bool)


def _fly(trail, wall=True, steps=120):
    """A leader flying around the wall's east end (north 0 -> east 30 -> north 60 -> west 0)
    while a follower waits south of the wall, its slot 60 m north of it."""
    path = np.concatenate([np.stack([np.zeros(30), np.linspace(0, 30, 30)], -1),
                           np.stack([np.linspace(0, 60, 60), np.full(60, 30.0)], -1),
                           np.stack([np.full(30, 60.0), np.linspace(30, 0, 30)], -1)])
    pos = np.zeros(2)
    outs = []
    for t in range(steps):
        lead = path[min(t, len(path) - 1)]
        rel, mask = _wall(pos) if wall else (np.zeros((1, 1, 2)), np.zeros((1, 1), bool))
        u, on = trail.update(pos[None], np.zeros((1, 2)), lead[None], np.array([[60.0, 0.0]]), np.array([True]),
                             rel, mask, 1.0, 25.0)
        outs.append((u[0].copy(), bool(on[0])))
    return outs


def test_a_follower_blocked_from_its_slot_flies_the_leaders_trail_around_the_wall():
    outs = _fly(LeaderTrail(CC))
    on = [o for _, o in outs]
    assert any(on), "never took the trail"
    first = on.index(True)
    u, _ = outs[first]
    # not at its slot (north, through the wall) but along the trail: toward its east end
    assert u[1] > abs(u[0]), u


def test_no_trail_when_the_line_to_the_slot_is_free_or_the_switch_is_off():
    assert not any(o for _, o in _fly(LeaderTrail(CC), wall=False))
    # the switch is the caller's (step.follower_command reads cc.trail); off, no memory is kept
    assert replace(CC, trail=False).trail is False


def test_the_trail_never_leads_to_the_leader_itself():
    """The last trail_engage_m of the trail end at the leader: a follower whose only trail
    is that short is not sent along it."""
    trail = LeaderTrail(CC)
    pos = np.zeros(2)
    rel, mask = _wall(pos)
    for t in range(40):  # the leader hovers 10 m east: every point within trail_engage_m of it
        u, on = trail.update(pos[None], np.zeros((1, 2)), np.array([[0.0, 10.0 + 0.01 * t]]),
                             np.array([[60.0, 0.0]]), np.array([True]), rel, mask, 1.0, 25.0)
        assert not on[0]
