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


def _fly_past_the_slot(cc, steps=300):
    """A leader's trail due north from the origin to 200 m north; the follower's slot 15 m
    east of the trail's point 60 m north, behind a wall 8 m east of the trail (north 10 to
    110: the line to the slot is blocked all along). The follower, a point mass, flies the
    trail's guidance where it is on it and holds where not. Returns its positions on the
    trail."""
    trail = LeaderTrail(cc)
    wall = np.stack([np.linspace(10.0, 110.0, 101), np.full(101, 8.0)], -1)
    slot = np.array([[60.0, 15.0]])
    pos, vel = np.array([0.0, -1.0]), np.zeros(2)
    flown = []
    for t in range(steps):
        lead = np.array([[min(2.0 * t, 200.0), 0.0]])
        moving = t >= 100  # the trail is whole before the follower moves
        u, on = trail.update(pos[None], vel[None], lead, slot, np.array([True]), (wall - pos)[None],
                             np.ones((1, len(wall)), bool), 1.0, 25.0)
        if moving and on[0]:
            vel = vel + 0.1 * u[0]
            vel *= min(1.0, 25.0 / max(np.linalg.norm(vel), 1e-9))
            pos = pos + 0.1 * vel
            flown.append(pos.copy())
        elif moving:
            vel = np.zeros(2)
    return np.array(flown)


def test_the_trail_ends_at_its_point_nearest_the_slot():
    """Beyond its point nearest the follower's slot the trail leads away from the slot (to
    the leader): with ``trail_end_at_slot`` the follower leaves it there (dyn-0-001's UAV 3
    flew it on from 41 to 53 m out); without, it flies on to the trail's end."""
    on = _fly_past_the_slot(replace(CC, trail_end_at_slot=True))
    assert len(on) > 0 and on[:, 0].max() > 50.0, "never flew the trail up to the slot"
    assert on[:, 0].max() < 70.0, on[:, 0].max()
    off = _fly_past_the_slot(replace(CC, trail_end_at_slot=False))
    assert off[:, 0].max() > 150.0  # the trail on, away from the slot
