"""Hostile scenario files: every kind of bad value gives one line naming the file and the
field (ScenarioError), never another exception; what the loader accepts flies.

The fuzzer takes a valid scenario with a formation block, replaces one value anywhere in
the document (or deletes a key, or adds one) with arbitrary JSON, and loads it."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from uavbridge.config import Config
from uavbridge.leader import ApfController
from uavbridge.scenario import ScenarioError, load_scenario, parse_scenario
from uavbridge.sim import run_episodes

BASE = {
    "name": "fuzz", "arena": {"width": 300, "height": 300}, "start": [40, 50], "goal": [250, 260],
    "start_heading": 0.5, "goal_radius": 10, "max_steps": 40,
    "obstacles": [{"shape": "circle", "center": [150, 150], "radius": 12, "velocity": [0.0, 2.0]},
                  {"shape": "square", "center": [100, 200], "side": 10}],
    "formation": {"offsets": [[0, 0], [-20, -20], [-20, 20], [-40, -40], [-40, 40], [-40, 0]],
                  "leader_id": 1, "k_p": 0.8, "k_v": 1.4, "observes_leader": [2, 3],
                  "edges": [[2, 3], [4, 2], [5, 3], [6, 2], [6, 3]]},
}

SRC = "fuzz.json"

json_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-(10**30), max_value=10**30),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
    st.sampled_from([0, -1, 1e-300, 1e300, -1e300, 2**63, 2**64 + 1, 1e15, "", "circle", "square", [], {}]),
)
json_value = st.recursive(json_leaf, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                            st.dictionaries(st.text(max_size=8), kids, max_size=4)),
                          max_leaves=8)


def _paths(doc, prefix=()):
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, prefix + (i,))


PATHS = [p for p in _paths(BASE) if p]


def _mutate(doc, path, op, value):
    doc = copy.deepcopy(doc)
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    last = path[-1]
    if op == "delete":
        del parent[last]
    elif op == "add" and isinstance(parent, dict):
        parent[f"{last}_extra"] = value
    elif op == "add" and isinstance(parent, list):
        parent.append(value)
    else:
        parent[last] = value
    return doc


def _check_loaded(sc) -> None:
    """What the loader accepts must be usable: finite numbers, a world and a short flight."""
    w = sc.world()
    for a in (w.centers_m, w.half_m, w.vel_m_s, w.arena_max_m):
        assert np.all(np.isfinite(a))
    cc = sc.consensus(Config().consensus)
    assert np.all(np.isfinite(np.asarray(cc.offsets_ned_m, float)))
    short = type(sc)(**{**sc.__dict__, "max_steps": min(sc.max_steps, 5)})
    cfg = Config()
    res = run_episodes([short], ApfController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default), cfg, formation=True)
    assert res.outcome.shape == (1,)


def _load(data):
    try:
        sc = parse_scenario(data, SRC)
    except ScenarioError as exc:
        msg = str(exc)
        assert "\n" not in msg and msg.startswith(f"{SRC}: "), msg
        assert len(msg) < 300, msg
        return None
    _check_loaded(sc)
    return sc


def test_base_document_is_valid():
    assert _load(copy.deepcopy(BASE)) is not None


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(path=st.sampled_from(PATHS), op=st.sampled_from(["replace", "replace", "delete", "add"]), value=json_value)
def test_any_single_bad_value_is_one_line_or_flies(path, op, value):
    _load(_mutate(BASE, path, op, value))


@pytest.mark.parametrize("path, value, field", [
    (("arena", "width"), 1e300, "arena.width"),
    (("arena", "height"), 10**30, "arena.height"),
    (("max_steps",), 10**30, "max_steps"),
    (("goal_radius",), 1e300, "goal_radius"),
    (("obstacles", 0, "velocity"), [1e300, 0.0], "obstacles[0].velocity"),
    (("obstacles", 0, "radius"), 1e300, "obstacles[0].radius"),
    (("start_heading",), 1e300, "start_heading"),
    (("formation", "k_p"), 1e300, "formation.k_p"),
    (("formation", "offsets", 1), [1e300, 0.0], "formation.offsets[1]"),
    (("formation", "leader_id"), 10**30, "formation: leader_id"),
    (("formation", "edges", 0), [2, 2], "formation"),
    (("name",), "two\nlines", "name"),
    (("name",), "x" * 10_000, "name"),
])
def test_absurd_but_well_typed_values_are_refused_by_field(path, value, field):
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(_mutate(BASE, path, "replace", value), SRC)
    msg = str(exc.value)
    assert "\n" not in msg and f"{SRC}: {field}" in msg, msg


def test_deeply_nested_and_huge_files_are_one_line(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(deep)
    assert "\n" not in str(exc.value) and str(deep) in str(exc.value)
    huge = tmp_path / "huge.json"
    doc = copy.deepcopy(BASE)
    doc["obstacles"] = [{"shape": "circle", "center": [150, 150], "radius": 1}] * 200_000
    huge.write_text(json.dumps(doc))
    with pytest.raises(ScenarioError) as exc:
        load_scenario(huge)
    assert "obstacles" in str(exc.value) and "\n" not in str(exc.value)


def test_duplicate_keys_are_refused(tmp_path):
    f = tmp_path / "dup.json"
    text = json.dumps(BASE)
    f.write_text(text.replace('"max_steps": 40', '"max_steps": 40, "max_steps": 50'))
    with pytest.raises(ScenarioError, match="max_steps: duplicate key"):
        load_scenario(f)


def test_every_builtin_is_within_the_bounds():
    from uavbridge.scenario import builtin, builtin_names

    for name in builtin_names():
        sc = builtin(name)
        assert math.isfinite(sc.goal_radius_m)
