"""Scenario loader rejections (one line naming file and field), the CLI's error line, the generator."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from uavbridge.cli import main
from uavbridge.scenario import ScenarioError, builtin, builtin_names, generate, load_scenario, parse_scenario, resolve

GOOD = {
    "name": "t", "arena": {"width": 600, "height": 600}, "start": [80, 300], "goal": [520, 300],
    "obstacles": [{"shape": "circle", "center": [300, 275], "radius": 15},
                  {"shape": "square", "center": [300, 400], "side": 20, "velocity": [5, 0]}],
}


def write(tmp_path, data, name="s.json"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else json.dumps(data), encoding="utf-8")
    return p


def variant(**changes):
    d = copy.deepcopy(GOOD)
    for path, value in changes.items():
        keys = path.split("__")
        tgt = d
        for k in keys[:-1]:
            tgt = tgt[int(k)] if isinstance(tgt, list) else tgt[k]
        last = keys[-1]
        if value is DELETE:
            del tgt[last]
        elif isinstance(tgt, list):
            tgt[int(last)] = value
        else:
            tgt[last] = value
    return d


DELETE = object()


def test_good_file_loads(tmp_path):
    sc = load_scenario(write(tmp_path, GOOD))
    assert sc.name == "t" and len(sc.obstacles) == 2 and sc.goal_radius_m == 10.0 and sc.max_steps == 800
    assert sc.obstacles[1].half_m == 10.0 and sc.obstacles[1].velocity_m_s == (5.0, 0.0)


@pytest.mark.parametrize("data, field", [
    (variant(goal=DELETE), "goal"),
    (variant(obstacles=DELETE), "obstacles"),
    (variant(arena__width=DELETE), "arena"),
    (variant(obstacles__0__radius=DELETE), "obstacles[0].radius"),
    (variant(obstacles__0__shape="triangle"), "obstacles[0].shape"),
    (variant(obstacles__0__radius=0), "obstacles[0].radius"),
    (variant(obstacles__0__radius=-5), "obstacles[0].radius"),
    (variant(obstacles__1__side=0), "obstacles[1].side"),
    (variant(obstacles__1__side=-1.5), "obstacles[1].side"),
    (variant(arena__height=0), "arena.height"),
    (variant(goal_radius=-1), "goal_radius"),
    (variant(max_steps=0), "max_steps"),
    (variant(max_steps=1.5), "max_steps"),
    (variant(start=[-5, 300]), "start"),
    (variant(goal=[700, 300]), "goal"),
    (variant(start=[300, 280]), "start"),  # inside the circle
    (variant(goal=[305, 405]), "goal"),  # inside the square
    (variant(start=[300, "x"]), "start"),
    (variant(start=[300]), "start"),
    (variant(obstacles__0__center=[700, 300]), "obstacles[0].center"),
    (variant(obstacles__1__velocity=[1, 2, 3]), "obstacles[1].velocity"),
    (variant(extra=1), "extra"),
    (variant(formation={"foo": 1}), "formation.foo"),
    (variant(formation={"k_p": -1}), "formation.k_p"),
    (variant(formation={"starts": [[1, 2]]}), "formation.starts"),
    (variant(formation={"offsets": [[0, 0], [1]]}), "formation.offsets[1]"),
    (variant(formation={"leader_id": 9}), "formation"),
    (variant(formation={"leader_id": 2.5}), "formation.leader_id"),
    (variant(formation={"leader_id": True}), "formation.leader_id"),
    (variant(formation={"observes_leader": [1.0, 2.0]}), "formation.observes_leader[0]"),
    (variant(formation={"edges": [[1, 2.5]]}), "formation.edges[0]"),
    (variant(formation={"edges": [[1]]}), "formation.edges[0]"),
    (variant(formation={"edges": "ab"}), "formation.edges"),
    (variant(formation={"starts": [[-50, 0]] * 6}), "formation.starts[0]"),
    (variant(formation={"starts": [[50, 50], [300, 280]] + [[50, 50]] * 4}), "formation.starts[1]"),  # in the circle
    (variant(formation=[1, 2]), "formation"),
    (variant(name=""), "name"),
    ([1, 2], "top level"),
    ("null", "top level"),
])
def test_bad_files_give_one_line_naming_file_and_field(tmp_path, data, field):
    p = write(tmp_path, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"{p}: {field}"), msg
    assert "np." not in msg  # plain numbers, not numpy reprs


@pytest.mark.parametrize("text, field", [
    ('{"name": "t", "arena": {"width": 600, "height": 600}, "start": [NaN, 300], "goal": [520, 300], "obstacles": []}',
     "start"),
    ('{"name": "t", "arena": {"width": 600, "height": 600}, "start": [80, 300], "goal": [520, 300], '
     '"obstacles": [{"shape": "circle", "center": [300, 275], "radius": Infinity}]}', "obstacles[0].radius"),
    ('{"name": "t", "arena": {"width": -Infinity, "height": 600}, "start": [80, 300], "goal": [520, 300], '
     '"obstacles": []}', "arena.width"),
    ('{"name": "t", "arena": {"width": 600, "height": 600}, "start": [80, 300], "goal": [520, 300], '
     '"start_heading": NaN, "obstacles": []}', "start_heading"),
])
def test_nan_and_infinity_literals_are_rejected(tmp_path, text, field):
    assert json.loads(text)  # Python's json accepts these literals: the loader must not
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError, match=r"must be finite") as exc:
        load_scenario(p)
    assert str(exc.value).startswith(f"{p}: {field}")


@pytest.mark.parametrize("text", ['{"name": "t", ', "", "[1, 2,]", '{"a": 1}}'])
def test_invalid_json_names_the_file_and_position(tmp_path, text):
    p = write(tmp_path, text)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: invalid JSON at line ") and "\n" not in msg


def test_unreadable_and_non_utf8_files(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.json")
    p = tmp_path / "latin.json"
    p.write_bytes(b'{"name": "\xe9"}')
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(p)


def test_cli_prints_one_error_line_and_exits_2(tmp_path, capsys):
    bad = write(tmp_path, variant(obstacles__0__radius=0), "bad.json")
    assert main(["eval", "--scenario", str(bad), "--no-progress"]) == 2
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("uavbridge: error: ") and "obstacles[0].radius" in lines[0]
    assert str(bad) in lines[0] and out == ""


def test_cli_error_for_an_unknown_builtin_and_bad_flags(capsys):
    assert main(["eval", "--scenario", "no-such-scenario"]) == 2
    assert main(["eval", "--scenario", "open", "--k-att", "9"]) == 2
    assert main(["eval", "--generate", "nonsense"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("uavbridge: error: ") for line in err)


def test_folder_of_scenarios_and_builtins(tmp_path):
    write(tmp_path, GOOD, "b.json")
    write(tmp_path, variant(name="a"), "a.json")
    assert [s.name for s in resolve(str(tmp_path))] == ["a", "t"]  # sorted by file name
    assert {"open", "several", "symmetric-trap"} <= set(builtin_names())
    for name in builtin_names():
        assert builtin(name).name == name


# ----------------------------------------------------------------------------- generator

def test_generator_is_deterministic_and_sets_differ():
    a, b = generate("validation", 20, 0), generate("validation", 20, 0)
    assert a == b
    train = generate("train", 20, 0)
    assert not {s.start_m for s in a} & {s.start_m for s in train}
    assert generate("validation", 5, 1) != generate("validation", 5, 0)[:5]
    assert generate("validation", 30, 0)[:20] == a  # a prefix of a larger set


@pytest.mark.parametrize("kind", ["validation", "train", "dynamic", "trap"])
def test_every_generated_scenario_round_trips_through_the_loader(kind):
    for sc in generate(kind, 25, 7):
        again = parse_scenario(json.loads(json.dumps(sc.to_json())), sc.name)
        assert again == sc
        assert np.linalg.norm(np.subtract(sc.goal_m, sc.start_m)) >= 420.0
        assert 18 <= len(sc.obstacles) <= 30


def test_generated_formation_scenarios_keep_the_wedge_clear():
    for sc in generate("validation", 10, 3, formation=True):
        parse_scenario(sc.to_json(), sc.name)
        starts = sc.formation_starts(sc.consensus())
        d = np.min([[np.hypot(*(np.asarray(o.center_m) - p)) - o.half_m * 1.5 for o in sc.obstacles] for p in starts])
        assert d > 0


def test_generator_rejects_an_unknown_set():
    with pytest.raises(ScenarioError, match="unknown set"):
        generate("nonsense", 3, 0)


def test_cli_generated_sets_keep_the_wedge_clear_for_formation_runs():
    import argparse

    from uavbridge.cli.args import scenarios_from_args

    ns = argparse.Namespace(generate="validation", count=4, seed=0, scenario=None)
    assert scenarios_from_args(ns) == generate("validation", 4, 0)
    ns.formation = True
    assert scenarios_from_args(ns) == generate("validation", 4, 0, formation=True)
