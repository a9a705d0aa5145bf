"""The followers' escape from an APF local minimum (consensus.FollowerEscape)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from uavbridge import step as S
from uavbridge.config import DEFAULT
from uavbridge.models import consensus as cons
from uavbridge.models.sensor import distances_to_cm, scan_m
from uavbridge.models.world import World

CC = DEFAULT.consensus
SLOT = np.array([380.0, 300.0])


def _world(kind: int) -> World:
    return World(centers_m=np.array([[[300.0, 300.0]]]), half_m=np.array([[15.0]]), kind=np.full((1, 1), kind, int),
                 vel_m_s=np.zeros((1, 1, 2)), mask=np.ones((1, 1), bool),
                 arena_min_m=np.zeros((1, 2)), arena_max_m=np.full((1, 2), 600.0))


def _fly(escape: bool, lateral_m: float, kind: int, steps: int = 600):
    """A follower 60 m south of an obstacle, its slot 80 m north of it (the leader holds 20 m
    beyond): the follower's whole law, the pipeline's unicycle. Returns (steps to the slot
    or None, final distance from the slot)."""
    cc = replace(CC, escape=escape)
    cfg = replace(DEFAULT, consensus=cc)
    w = _world(kind)
    off_i = np.array([[[-20.0, 0.0]]])
    lead = SLOT - off_i[0, 0]
    st = np.array([[[240.0, 300.0 + lateral_m, 0.0, 5.0]]])
    esc, mem = cons.FollowerEscape(cc), S.ObstacleMotion()
    z = np.zeros((1, 1, 1, 2))
    err = np.inf
    for k in range(steps):
        scan = distances_to_cm(scan_m(st[..., :2], w, cfg.sensor))
        rel, mask = S.perception(scan, cfg.sensor)
        view = S.telemetry_view(st)
        closing = S.obstacle_motion(mem, view, rel, mask, cfg)
        cmd = S.follower_command(view, lead[None, None, None], z, z, np.ones((1, 1, 1)), off_i, rel, mask, z, z,
                                 np.zeros((1, 1, 1), bool), cc, cfg.kin, cfg.safety, closing,
                                 S.filter_hazards(scan, rel, mask, cfg, closing), escape=esc)
        st, _ = S.advance(st, cmd, w, cfg.kin)
        err = float(np.linalg.norm(st[0, 0, :2] - SLOT))
        if err < 5.0:
            return k, err
    return None, err


@pytest.mark.parametrize("kind", [0, 1])
@pytest.mark.parametrize("lateral_m", [0.0, 0.3, -2.0])
def test_a_follower_behind_an_obstacle_gets_around_it(kind, lateral_m):
    stuck, err = _fly(False, lateral_m, kind)
    assert stuck is None and err > 90.0  # the local minimum: it never leaves the obstacle's front
    reached, _ = _fly(True, lateral_m, kind)
    assert reached is not None and reached < 400


def test_vortex_fires_only_when_stuck_repelled_and_pulled():
    cc = replace(CC, escape_window_steps=3, escape_min_progress_m=1.0, escape_hold_steps=4, escape_pull_m_s2=4.0)
    esc = cons.FollowerEscape(cc)
    p = np.zeros((1, 2))
    rep, pull = np.array([[-2.0, 0.0]]), np.array([[8.0, 0.1]])  # repelled south, pulled north (east of it)
    got = [esc.vortex(p, rep, pull) for _ in range(4)]
    assert all((g == 0).all() for g in got[:3])  # the window is not full yet
    assert got[3][0] == pytest.approx([0.0, 2.0 + cc.escape_floor_m_s2])  # along the obstacle, to the pull's side
    # a weak pull (a follower near its slot) or no repulsion: never
    for rep_, pull_ in ((rep, np.array([[1.0, 0.1]])), (np.zeros((1, 2)), pull)):
        quiet = cons.FollowerEscape(cc)
        assert all((quiet.vortex(p, rep_, pull_) == 0).all() for _ in range(8))


def test_side_is_latched_and_flipped_when_the_last_escape_led_nowhere():
    cc = replace(CC, escape_window_steps=3, escape_min_progress_m=1.0, escape_hold_steps=4)
    esc = cons.FollowerEscape(cc)
    p, rep = np.zeros((1, 2)), np.array([[-2.0, 0.0]])
    sides = []
    for k in range(16):
        pull = np.array([[8.0, 0.1 if k % 2 else -0.1]])  # the lean flips every step: dithering
        v = esc.vortex(p, rep, pull)
        sides.append(float(np.sign(v[0, 1])))
    fired = [s for s in sides[3:] if s != 0]
    # held 4 steps on one side, then (still stuck) the other side for the next 4
    assert fired[:4] == [fired[0]] * 4 and fired[4:8] == [-fired[0]] * 4
