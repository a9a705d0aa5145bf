"""Generators of the local-minimum and dynamic scenario sets, and the script that writes them.

``python -m policies.make_scenarios`` (re)writes the committed sets
``policies/scenarios/local-minima/*.json`` (seed 0) and ``policies/scenarios/dynamic/*.json``
(seed 0). Training draws from the same generators with other seeds (>= 100).

local minima (cycling through the four kinds, each perturbed by the seed):
  pair   two circles placed symmetrically about the start-goal line (a narrow slot between them)
  single one circle or square exactly on the start-goal line
  u      a concave U of squares on the line, opening toward the start
  gap    a wall of squares across the line with a narrow gap on it
dynamic: 5 m/s movers timed to cross the start-goal line as the leader gets there,
  single movers and convoys in single file (moving walls), plus a few static obstacles.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from uavbridge.scenario import Obstacle, Scenario, parse_scenario

ARENA_M = 600.0
KINDS = ("pair", "single", "u", "gap")
#: unit directions of the start→goal line for square structures (keeps them symmetric)
_AXES = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))


def _line(rng: np.random.Generator, axis_aligned: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """start, goal, unit direction of a random start-goal line >= 420 m long."""
    if axis_aligned:
        d = np.array(_AXES[int(rng.integers(4))])
    else:
        a = rng.uniform(0, 2 * np.pi)
        d = np.array([np.cos(a), np.sin(a)])
    length = rng.uniform(420.0, 480.0) if axis_aligned else 430.0
    mid = np.full(2, ARENA_M / 2) + rng.uniform(-40, 40, 2) * (1 - np.abs(d))  # slide across the line only
    start = mid - 0.5 * length * d
    goal = mid + 0.5 * length * d
    return start, goal, d


def _ok(c: np.ndarray) -> bool:
    return bool(np.all(c >= 10.0) and np.all(c <= ARENA_M - 10.0))


def _squares_along(p0: np.ndarray, p1: np.ndarray, side: float, spacing: float) -> list[np.ndarray]:
    n = max(1, int(round(np.linalg.norm(p1 - p0) / spacing)) + 1)
    return [p0 + (p1 - p0) * k / max(n - 1, 1) for k in range(n)]


def local_minimum(rng: np.random.Generator, kind: str, name: str) -> Scenario:
    axis = kind in ("u", "gap", "single")
    start, goal, d = _line(rng, axis)
    n = np.array([-d[1], d[0]])
    length = float(np.linalg.norm(goal - start))
    c = start + d * length * rng.uniform(0.42, 0.58)
    obs: list[Obstacle] = []
    if kind == "pair":
        r = rng.uniform(12.0, 18.0)
        gap = rng.uniform(12.0, 22.0)
        for s in (-1, 1):
            p = c + s * n * (r + gap / 2)
            obs.append(Obstacle("circle", (float(p[0]), float(p[1])), float(r)))
    elif kind == "single":
        if rng.random() < 0.5:
            obs.append(Obstacle("circle", (float(c[0]), float(c[1])), float(rng.uniform(15.0, 30.0))))
        else:
            obs.append(Obstacle("square", (float(c[0]), float(c[1])), float(rng.uniform(20.0, 45.0))))
    elif kind == "u":
        side = 15.0
        half_w = side * rng.integers(2, 5)  # back wall half-width 30..60 m
        depth = side * rng.integers(2, 5)  # arms 30..60 m toward the start
        pts = _squares_along(c - n * half_w, c + n * half_w, side, side)
        for s in (-1, 1):
            pts += _squares_along(c + s * n * half_w - d * side, c + s * n * half_w - d * depth, side, side)
        for p in pts:
            obs.append(Obstacle("square", (float(p[0]), float(p[1])), side))
    elif kind == "gap":
        side = 15.0
        gap = rng.uniform(14.0, 22.0)
        arm = side * rng.integers(3, 6)
        for s in (-1, 1):
            p0 = c + s * n * (gap / 2 + side / 2)
            for p in _squares_along(p0, p0 + s * n * arm, side, side):
                obs.append(Obstacle("square", (float(p[0]), float(p[1])), side))
    else:
        raise ValueError(kind)
    obs = [o for o in obs if _ok(np.asarray(o.center_m))]
    return parse_scenario(Scenario(name, (ARENA_M, ARENA_M), (float(start[0]), float(start[1])),
                                   (float(goal[0]), float(goal[1])), tuple(obs)).to_json(), name)


def local_minima(count: int, seed: int) -> list[Scenario]:
    rng = np.random.default_rng([seed, 0x10CA1])
    return [local_minimum(rng, KINDS[i % len(KINDS)], f"lm-{KINDS[i % len(KINDS)]}-{seed}-{i:03d}") for i in range(count)]


def dynamic_one(rng: np.random.Generator, name: str) -> Scenario:
    start, goal, d = _line(rng, False)
    n = np.array([-d[1], d[0]])
    length = float(np.linalg.norm(goal - start))
    obs: list[Obstacle] = []
    speed, r = 5.0, 15.0
    cruise = 18.0  # m/s, roughly the leader's mean speed
    for k in range(int(rng.integers(2, 5))):
        t = rng.uniform(0.25, 0.8)
        cross = start + d * length * t
        arrive_s = length * t / cruise + rng.normal(0.0, 1.5)
        side = rng.choice([-1.0, 1.0])
        vel = -side * n * speed
        convoy = k == 0 or rng.random() < 0.4
        file_len = int(rng.integers(3, 6)) if convoy else 1
        spacing = rng.uniform(33.0, 40.0)
        head = cross + side * n * speed * arrive_s  # where the head starts so it crosses on time
        for j in range(file_len):
            p = head + side * n * spacing * j - side * n * spacing * (file_len // 2)
            p = np.clip(p, 20.0, ARENA_M - 20.0)
            if np.linalg.norm(p - start) < 70.0 or np.linalg.norm(p - goal) < 40.0:
                continue
            if any(np.linalg.norm(p - np.asarray(o.center_m)) < 31.0 for o in obs):
                continue
            obs.append(Obstacle("circle", (float(p[0]), float(p[1])), r, (float(vel[0]), float(vel[1]))))
    for _ in range(int(rng.integers(3, 8))):
        p = rng.uniform(20.0, ARENA_M - 20.0, 2)
        if np.linalg.norm(p - start) < 60.0 or np.linalg.norm(p - goal) < 40.0:
            continue
        if any(np.linalg.norm(p - np.asarray(o.center_m)) < 35.0 for o in obs):
            continue
        obs.append(Obstacle("square" if rng.random() < 0.5 else "circle", (float(p[0]), float(p[1])), 15.0))
    return parse_scenario(Scenario(name, (ARENA_M, ARENA_M), (float(start[0]), float(start[1])),
                                   (float(goal[0]), float(goal[1])), tuple(obs)).to_json(), name)


def dynamic(count: int, seed: int) -> list[Scenario]:
    rng = np.random.default_rng([seed, 0xD7A])
    return [dynamic_one(rng, f"dyn-{seed}-{i:03d}") for i in range(count)]


def write_set(scenarios: list[Scenario], folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for old in folder.glob("*.json"):
        old.unlink()
    for sc in scenarios:
        (folder / f"{sc.name}.json").write_text(json.dumps(sc.to_json(), indent=1) + "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(Path(__file__).parent / "scenarios"))
    p.add_argument("--count", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    write_set(local_minima(a.count, a.seed), Path(a.out) / "local-minima")
    write_set(dynamic(a.count, a.seed), Path(a.out) / "dynamic")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
