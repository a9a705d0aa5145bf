"""Formations spawned in free space (uavbridge/spawn.py) and `eval --vehicles`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from uavbridge import step as S
from uavbridge.cli import main
from uavbridge.config import Config
from uavbridge.flight.plan import with_vehicles
from uavbridge.models.world import surface_distance
from uavbridge.scenario import ScenarioError, parse_scenario
from uavbridge.spawn import free_starts

CFG = Config()


def _scenario(obstacles: list, formation: dict | None = None) -> dict:
    d = {"name": "spawn", "arena": {"width": 600, "height": 600}, "start": [300, 300], "goal": [550, 300],
         "obstacles": obstacles}
    if formation is not None:
        d["formation"] = formation
    return d


def test_a_slot_on_an_obstacle_moves_to_the_nearest_free_one():
    bare = with_vehicles(parse_scenario(_scenario([])), 12)
    want = bare.formation_starts(bare.consensus(CFG.consensus))
    # a circle right on UAV 7's default slot
    sc = with_vehicles(parse_scenario(_scenario([{"shape": "circle", "center": list(want[6]), "radius": 3}])), 12)
    moved_sc, moved = free_starts(sc, CFG)
    assert [m.uav_id for m in moved] == [7]
    pos = S.spawn_states(moved_sc, 12, CFG)[:, :2]
    d, _ = surface_distance(pos[None], moved_sc.world())
    assert d.min() >= CFG.safety.spawn_clearance_m - 1e-9  # every vehicle clear of the obstacle
    before = S.spawn_states(bare, 12, CFG)[:, :2]
    assert np.array_equal(np.delete(pos, 6, axis=0), np.delete(before, 6, axis=0))  # the others stay
    # nearest: on the circle's edge + clearance (1 m grid), not anywhere
    assert np.linalg.norm(pos[6] - want[6]) <= 3 + CFG.safety.spawn_clearance_m + 1.5
    # nothing in the way: the scenario is returned as it is
    assert free_starts(bare, CFG) == (bare, [])


def test_a_48_wedge_near_the_fence_spawns_inside_the_arena_apart():
    sc = with_vehicles(parse_scenario({**_scenario([]), "start": [40, 300]}), 48)  # wedge behind, past the fence
    moved_sc, moved = free_starts(sc, CFG)
    assert moved
    pos = S.spawn_states(moved_sc, 48, CFG)[:, :2]
    assert np.all(pos >= CFG.safety.spawn_clearance_m)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(48) * 1e9
    assert d.min() >= CFG.safety.spawn_spacing_m - 1e-9


def test_explicit_colliding_starts_are_refused_in_one_line():
    starts = [[300, 300 + 10 * (k - 4)] for k in range(6)]  # UAV 5 (the leader) on the start
    starts[2] = [starts[1][0] + 0.5, starts[1][1] + 1.0]  # 1.1 m from UAV 2's start: the discs overlap
    sc = parse_scenario(_scenario([], {"starts": starts}))
    with pytest.raises(ScenarioError) as exc:
        free_starts(sc, CFG)
    assert "starts[1] and starts[2]" in str(exc.value) and "\n" not in str(exc.value)
    # apart, they are flown as written
    starts[2] = [320, 300]
    ok = parse_scenario(_scenario([], {"starts": starts}))
    assert free_starts(ok, CFG) == (ok, [])


def test_eval_vehicles_reports_moved_slots_and_refuses_bad_input(tmp_path, capsys):
    bare = with_vehicles(parse_scenario(_scenario([])), 12)
    want = bare.formation_starts(bare.consensus(CFG.consensus))
    f = tmp_path / "blocked.json"
    f.write_text(json.dumps({**_scenario([{"shape": "square", "center": list(want[3]), "side": 10}]),
                             "max_steps": 5}))
    assert main(["eval", "-s", str(f), "-c", "apf", "--vehicles", "12", "--json", "--no-progress"]) == 0
    out = capsys.readouterr()
    assert "spawn: moved 1 start slot(s) to free space: UAV 4" in out.err
    res = json.loads(out.out.strip().splitlines()[-1])
    assert [m[0] for m in res["moved_starts"]["spawn"]] == [4] and res["inter_vehicle_collisions"] == 0
    assert main(["eval", "-s", str(f), "-c", "apf", "--vehicles", "1"]) != 0
    err = capsys.readouterr().err.strip()
    assert err.endswith("--vehicles must be in 2..250 (MAVLink system ids)") and "Traceback" not in err
