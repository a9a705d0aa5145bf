import numpy as np
import pytest

from uavbridge.models.apf import attractive, repulsive
from uavbridge.observation import (DEFAULT_LAYOUT, LAYOUTS, N_SECTORS, ObsMemory, build_observation, get_layout,
                                   initial_gains)


#: the arena's lower bounds of the hand-made cases: an arena [0, 600] x [0, 600]
ZERO = np.zeros(2)


def _case(cfg):
    state = np.array([[150.0, 450.0, 3 * np.pi / 2, 12.0]])  # heading west
    goal = np.array([[450.0, 450.0]])  # due north, 300 m
    rel = np.zeros((1, 36, 2))
    mask = np.zeros((1, 36), bool)
    rel[0, 0] = (20.0, 0.0)  # 20 m north (on the way to the goal)
    rel[0, 1] = (0.0, -45.0)  # 45 m west
    mask[0, :2] = True
    prev = np.array([[0.9, 175.0, np.cos(0.3), np.sin(0.3)]])
    return state, goal, rel, mask, prev, np.array([600.0, 600.0])


def test_tables_and_hashes():
    assert LAYOUTS["paper21/1"].dim == 21
    assert LAYOUTS["ext/1"].dim > 21
    assert DEFAULT_LAYOUT in LAYOUTS
    for lay in LAYOUTS.values():
        assert [e.index for e in lay.table] == list(range(lay.dim))
        assert len({e.name for e in lay.table}) == lay.dim
        assert len(lay.hash) == 64
    assert LAYOUTS["paper21/1"].hash != LAYOUTS["ext/1"].hash
    # ext extends paper21 entry by entry
    assert LAYOUTS["ext/1"].table[:21] == LAYOUTS["paper21/1"].table
    assert get_layout("paper21").version == "paper21/1"
    with pytest.raises(KeyError):
        get_layout("nope")


def test_s_kin(cfg):
    s, g, rel, m, prev, arena = _case(cfg)
    o = build_observation("paper21/1", s, g, rel, m, prev, ZERO, arena, cfg)
    assert o.dtype == np.float32 and o.shape == (1, 21)
    assert o[0, 0:4] == pytest.approx([2 * 150 / 600 - 1, 2 * 450 / 600 - 1, -0.5, 12.0 / cfg.kin.v_max_m_s], abs=1e-6)


def test_s_nav(cfg):
    s, g, rel, m, prev, arena = _case(cfg)
    o = build_observation("paper21/1", s, g, rel, m, prev, ZERO, arena, cfg)
    # goal 300 m north; heading west -> goal is 90° clockwise of heading
    assert o[0, 4] == pytest.approx(300 / np.hypot(600, 600), abs=1e-6)
    assert o[0, 5] == pytest.approx(0.5, abs=1e-6)


def test_s_risk(cfg):
    s, g, rel, m, prev, arena = _case(cfg)
    o = build_observation("paper21/1", s, g, rel, m, prev, ZERO, arena, cfg)
    r = cfg.sensor.range_m
    assert o[0, 6:11] == pytest.approx([20 / r, 0.0, 20 / r, 1.0, 1.0], abs=1e-6)
    # nothing perceived: zero offset, distance 1, no zone flags
    o2 = build_observation("paper21/1", s, g, rel, np.zeros_like(m), prev, ZERO, arena, cfg)
    assert o2[0, 6:11] == pytest.approx([0, 0, 1, 0, 0])
    # 40 m: warning only
    rel2 = rel.copy()
    rel2[0, 0] = (40.0, 0.0)
    o3 = build_observation("paper21/1", s, g, rel2, m, prev, ZERO, arena, cfg)
    assert o3[0, 9:11] == pytest.approx([1.0, 0.0])


def test_s_force(cfg):
    s, g, rel, m, prev, arena = _case(cfg)
    o = build_observation("paper21/1", s, g, rel, m, prev, ZERO, arena, cfg)
    fa = attractive(s[:, :2], g, prev[:, 0], cfg.apf) / cfg.apf.f_att_max
    fr = repulsive(rel, m, prev[:, 1], np.array([0.3]), cfg.apf) / cfg.apf.f_rep_max
    assert o[0, 11:13] == pytest.approx(fa[0], abs=1e-6)
    assert o[0, 13:15] == pytest.approx(fr[0], abs=1e-6)
    assert fr[0, 0] < 0  # repulsion from the northern point points south


def test_s_meta(cfg):
    s, g, rel, m, prev, arena = _case(cfg)
    o = build_observation("paper21/1", s, g, rel, m, prev, ZERO, arena, cfg)
    assert o[0, 15:19] == pytest.approx([0.0, 0.0, np.cos(0.3), np.sin(0.3)], abs=1e-6)
    assert o[0, 19:21] == pytest.approx([0.0, 0.0])  # no memory
    mem = ObsMemory(cfg, 1)
    mem.push(s[:, :2] - [[0.0, 0.0]], g)
    s2 = s.copy()
    s2[0, 0] += 1.5  # 1.5 m toward the goal
    mem.push(s2[:, :2], g)
    o = build_observation("paper21/1", s2, g, rel, m, prev, ZERO, arena, cfg, mem)
    assert o[0, 19] == pytest.approx(1 / cfg.max_steps)
    assert o[0, 20] == pytest.approx(1.5 / (cfg.kin.v_max_m_s * cfg.kin.dt_s), abs=1e-6)


def test_ext_memory_block(cfg):
    s, g, rel, m, prev, arena = _case(cfg)
    lay = LAYOUTS["ext/1"]
    mem = ObsMemory(cfg, 1)
    w = cfg.escape.window_steps
    for _ in range(w + 1):  # hovering in place for a whole window
        mem.push(s[:, :2], g)
    o = build_observation("ext/1", s, g, rel, m, prev, ZERO, arena, cfg, mem)
    assert o[0, lay.index("stag_n")] == pytest.approx(1.0)
    assert o[0, lay.index("stuck")] == 1.0
    assert o[0, lay.index("long_stag_n")] == 0.0  # long window not full yet
    assert o[0, lay.index("behind_best_n")] == 0.0
    fresh = ObsMemory(cfg, 1)
    fresh.push(s[:, :2], g)
    o = build_observation("ext/1", s, g, rel, m, prev, ZERO, arena, cfg, fresh)
    assert o[0, lay.index("stag_n")] == 0.0 and o[0, lay.index("stuck")] == 0.0


def test_ext_sectors_and_goal_frame(cfg):
    s, g, rel, m, prev, arena = _case(cfg)
    lay = LAYOUTS["ext/1"]
    o = build_observation("ext/1", s, g, rel, m, prev, ZERO, arena, cfg)
    r = cfg.sensor.range_m
    sec = o[0, lay.index("sector0_n"):lay.index("sector0_n") + N_SECTORS]
    expect = np.zeros(N_SECTORS)
    expect[0] = 1 - 20 / r  # north = goal direction
    expect[6] = 1 - 45 / r  # west = 270° clockwise from the goal bearing
    assert sec == pytest.approx(expect, abs=1e-6)
    assert o[0, lay.index("obs_along_n")] == pytest.approx(20 / r, abs=1e-6)
    assert o[0, lay.index("obs_across_n")] == pytest.approx(0.0, abs=1e-6)
    assert o[0, lay.index("head_goal_cos")] == pytest.approx(0.0, abs=1e-6)
    assert o[0, lay.index("head_goal_sin")] == pytest.approx(-1.0, abs=1e-6)


def test_ext_walls(cfg):
    s, g, rel, m, prev, arena = _case(cfg)
    lay = LAYOUTS["ext/1"]
    s[0, :2] = (20.0, 570.0)
    o = build_observation("ext/1", s, g, rel, m, prev, ZERO, arena, cfg)
    r = cfg.sensor.range_m
    i = lay.index("wall_south_n")
    assert o[0, i:i + 4] == pytest.approx([1 - 20 / r, 0.0, 0.0, 1 - 30 / r], abs=1e-6)


def test_initial_gains_are_action_zero(cfg):
    import torch

    from policies.networks import action_to_gains
    a = cfg.apf
    g = action_to_gains(torch.zeros(1, 4), torch.tensor([a.k_att_min, a.k_att_max]), torch.tensor([a.k_rep_min, a.k_rep_max]))
    assert initial_gains(cfg, 1) == pytest.approx(g.numpy().astype(float), abs=1e-5)


@pytest.mark.parametrize("layout", list(LAYOUTS))
def test_an_arena_origin_shifts_nothing(cfg, layout):
    """The same flight in an arena whose origin is not (0, 0) observes the same numbers:
    every position entry is relative to the arena's lower bounds (fences, s_kin)."""
    s, g, rel, m, prev, arena = _case(cfg)
    s[0, :2] = (20.0, 570.0)  # near two walls, so the fence entries are non-zero
    mem = ObsMemory(cfg, 1)
    mem.push(s[:, :2], g)
    base = build_observation(layout, s, g, rel, m, prev, ZERO, arena, cfg, mem, 400)
    shift = np.array([-1234.5, 987.0])
    s2 = s.copy()
    s2[0, :2] += shift
    mem2 = ObsMemory(cfg, 1)
    mem2.push(s2[:, :2], g + shift)
    moved = build_observation(layout, s2, g + shift, rel, m, prev, shift, arena + shift, cfg, mem2, 400)
    np.testing.assert_allclose(moved, base, atol=1e-6)
    lay = LAYOUTS[layout]
    assert base[0, lay.index("time_n")] == 0.0  # the first step of a 400-step mission
    mem.push(s[:, :2], g)
    assert build_observation(layout, s, g, rel, m, prev, ZERO, arena, cfg, mem, 400)[0, lay.index("time_n")] \
        == pytest.approx(1 / 400)
