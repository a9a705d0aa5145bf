"""Scenario files: schema, loader with one-line errors, built-ins and the generator.

Schema (optional keys may be absent)::

    {"name": str, "arena": {"width": 600, "height": 600}, "start": [x, y], "goal": [x, y],
     "start_heading": rad?, "goal_radius": m? (10), "max_steps": int? (800),
     "obstacles": [{"shape": "circle", "center": [x, y], "radius": r, "velocity": [vx, vy]?},
                   {"shape": "square", "center": [x, y], "side": s, "velocity": [vx, vy]?}],
     "formation": {"offsets": [[x, y], ...]?, "starts": [[x, y], ...]?, "leader_id": int?,
                   "k_p": float?, "k_v": float?}?}

Coordinates are NED metres: x north in [0, height], y east in [0, width]. Headings are
radians clockwise from north.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from uavbridge.config import ConsensusConfig, KinematicsConfig
from uavbridge.models.world import CIRCLE, SQUARE, World, surface_distance


class ScenarioError(ValueError):
    """A scenario file is malformed; the message is one line naming file and field (control
    characters a file's keys or values carry are shown escaped, so it stays one line)."""

    def __init__(self, msg: str) -> None:
        super().__init__(re.sub(r"[\x00-\x1f\x7f]", lambda m: repr(m.group())[1:-1], str(msg)))


@dataclass(frozen=True)
class Obstacle:
    shape: str  # "circle" | "square"
    center_m: tuple[float, float]
    size_m: float  # radius (circle) or side (square)
    velocity_m_s: tuple[float, float] = (0.0, 0.0)

    @property
    def half_m(self) -> float:
        return self.size_m if self.shape == "circle" else self.size_m / 2.0


@dataclass(frozen=True)
class Scenario:
    name: str
    arena_m: tuple[float, float]  # (width: east extent, height: north extent)
    start_m: tuple[float, float]
    goal_m: tuple[float, float]
    obstacles: tuple[Obstacle, ...] = ()
    start_heading_rad: float | None = None
    goal_radius_m: float = 10.0
    max_steps: int = 800
    formation: dict[str, Any] | None = field(default=None, compare=False)
    #: [north, east] of the arena's south-west corner (the lower bound of eq 9's clip)
    arena_origin_m: tuple[float, float] = (0.0, 0.0)

    @property
    def arena_min_m(self) -> np.ndarray:
        """[north, east] lower bounds of the arena (its origin)."""
        return np.array(self.arena_origin_m, dtype=float)

    @property
    def arena_max_m(self) -> np.ndarray:
        """[north, east] upper bounds = origin + [height, width]."""
        return self.arena_min_m + np.array([self.arena_m[1], self.arena_m[0]], dtype=float)

    def inside_arena(self, p: Any, closed: bool = False) -> bool:
        """Whether the point [north, east] lies inside the arena (open, or closed bounds)."""
        lo, hi = self.arena_min_m, self.arena_max_m
        if closed:
            return bool(lo[0] <= p[0] <= hi[0] and lo[1] <= p[1] <= hi[1])
        return bool(lo[0] < p[0] < hi[0] and lo[1] < p[1] < hi[1])

    @property
    def heading_rad(self) -> float:
        if self.start_heading_rad is not None:
            return float(self.start_heading_rad) % (2 * math.pi)
        d = np.subtract(self.goal_m, self.start_m)
        return float(math.atan2(d[1], d[0])) % (2 * math.pi)

    def world(self) -> World:
        m = len(self.obstacles)
        return World(
            centers_m=np.array([o.center_m for o in self.obstacles], float).reshape(1, m, 2),
            half_m=np.array([o.half_m for o in self.obstacles], float).reshape(1, m),
            kind=np.array([CIRCLE if o.shape == "circle" else SQUARE for o in self.obstacles], np.int8).reshape(1, m),
            vel_m_s=np.array([o.velocity_m_s for o in self.obstacles], float).reshape(1, m, 2),
            mask=np.ones((1, m), bool),
            arena_max_m=self.arena_max_m[None, :],
            arena_min_m=self.arena_min_m[None, :],
        )

    def consensus(self, base: ConsensusConfig | None = None) -> ConsensusConfig:
        """The consensus config with this scenario's formation overrides applied."""
        base = base or ConsensusConfig()
        f = self.formation or {}
        kw: dict[str, Any] = {}
        if "offsets" in f:
            kw["offsets_ned_m"] = tuple(tuple(map(float, o)) for o in f["offsets"])
            kw["n_uav"] = len(f["offsets"])
        for key in ("leader_id", "k_p", "k_v"):
            if key in f:
                kw[key] = f[key]
        if "observes_leader" in f:
            kw["observes_leader"] = tuple(f["observes_leader"])
        if "edges" in f:
            kw["follower_edges"] = tuple(tuple(e) for e in f["edges"])
        if "offsets_frame" in f:
            kw["offsets_frame"] = f["offsets_frame"]
        cc = replace(base, **kw) if kw else base
        if cc.offsets_frame == "mission":
            # rotate the mission-frame wedge into NED by the start→goal bearing, once
            d = np.subtract(self.goal_m, self.start_m)
            b = math.atan2(d[1], d[0])
            c, s = math.cos(b), math.sin(b)
            ned = tuple((round(c * x - s * y, 9), round(s * x + c * y, 9)) for x, y in cc.offsets_ned_m)
            cc = replace(cc, offsets_ned_m=ned, offsets_frame="ned")
        return cc

    def formation_starts(self, cc: ConsensusConfig) -> np.ndarray:
        """(N, 2) initial positions: given, or start + 1.5·δ_i0 (an initial formation error)."""
        f = self.formation or {}
        if "starts" in f:
            return np.asarray(f["starts"], float)
        return np.asarray(self.start_m, float) + 1.5 * np.asarray(cc.offsets_ned_m, float)

    def to_json(self) -> dict[str, Any]:
        obs = []
        for o in self.obstacles:
            d: dict[str, Any] = {"shape": o.shape, "center": list(o.center_m)}
            d["radius" if o.shape == "circle" else "side"] = o.size_m
            if any(o.velocity_m_s):
                d["velocity"] = list(o.velocity_m_s)
            obs.append(d)
        out: dict[str, Any] = {
            "name": self.name, "arena": {"width": self.arena_m[0], "height": self.arena_m[1],
                                         **({"origin": list(self.arena_origin_m)} if any(self.arena_origin_m) else {})},
            "start": list(self.start_m), "goal": list(self.goal_m),
            "goal_radius": self.goal_radius_m, "max_steps": self.max_steps, "obstacles": obs,
        }
        if self.start_heading_rad is not None:
            out["start_heading"] = self.start_heading_rad
        if self.formation is not None:
            out["formation"] = self.formation
        return out


# ----------------------------------------------------------------------------- loading

@dataclass(frozen=True)
class Limits:
    """CHOICE: bounds of a loadable scenario. Beyond them a file is refused by field, so an
    absurd but well-typed value (an arena of 1e300 m, 10**30 steps, a mover at 1e300 m/s)
    can never reach the models as inf/NaN or exhaust memory."""

    max_extent_m: float = 100_000.0  # arena width/height, |offset|, obstacle size
    max_speed_m_s: float = 100.0  # |obstacle velocity|
    max_steps: int = 1_000_000
    max_obstacles: int = 10_000
    max_heading_rad: float = 64.0  # |start_heading| (about 10 turns)
    max_gain: float = 100.0  # formation k_p, k_v
    max_name_chars: int = 200
    max_file_bytes: int = 16 * 1024 * 1024


LIMITS = Limits()


def _num(src: str, where: str, v: Any, positive: bool = False, max_abs: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(f"{src}: {where}: expected a number, got {json.dumps(v)[:40]}")
    try:
        x = float(v)
    except OverflowError:
        raise ScenarioError(f"{src}: {where}: number out of range") from None
    if not math.isfinite(x):
        raise ScenarioError(f"{src}: {where}: must be finite, got {v}")
    if positive and x <= 0:
        raise ScenarioError(f"{src}: {where}: must be > 0, got {v}")
    if max_abs is not None and abs(x) > max_abs:
        raise ScenarioError(f"{src}: {where}: |{x:g}| exceeds the limit {max_abs:g}")
    return x


def _vec(src: str, where: str, v: Any, max_abs: float | None = LIMITS.max_extent_m) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        raise ScenarioError(f"{src}: {where}: expected [x, y], got {json.dumps(v)[:40]}")
    return (_num(src, where, v[0], max_abs=max_abs), _num(src, where, v[1], max_abs=max_abs))


def parse_scenario(data: Any, src: str = "<scenario>") -> Scenario:
    """Validate a decoded JSON object; raise ScenarioError with a one-line message."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{src}: top level: expected an object")
    for key in ("name", "arena", "start", "goal", "obstacles"):
        if key not in data:
            raise ScenarioError(f"{src}: {key}: missing key")
    known = {"name", "arena", "start", "goal", "start_heading", "goal_radius", "max_steps", "obstacles", "formation"}
    extra = sorted(set(data) - known)
    if extra:
        raise ScenarioError(f"{src}: {extra[0]}: unknown key")
    if not isinstance(data["name"], str) or not data["name"]:
        raise ScenarioError(f"{src}: name: expected a non-empty string")
    if len(data["name"]) > LIMITS.max_name_chars or not data["name"].isprintable():
        raise ScenarioError(f"{src}: name: at most {LIMITS.max_name_chars} printable characters")
    arena = data["arena"]
    if not isinstance(arena, dict) or "width" not in arena or "height" not in arena:
        raise ScenarioError(f"{src}: arena: expected {{\"width\": w, \"height\": h}}")
    w = _num(src, "arena.width", arena["width"], positive=True, max_abs=LIMITS.max_extent_m)
    h = _num(src, "arena.height", arena["height"], positive=True, max_abs=LIMITS.max_extent_m)
    extra = sorted(set(arena) - {"width", "height", "origin"})
    if extra:
        raise ScenarioError(f"{src}: arena.{extra[0]}: unknown key")
    origin = _vec(src, "arena.origin", arena["origin"]) if "origin" in arena else (0.0, 0.0)
    start = _vec(src, "start", data["start"])
    goal = _vec(src, "goal", data["goal"])
    heading = None
    if "start_heading" in data:
        heading = _num(src, "start_heading", data["start_heading"], max_abs=LIMITS.max_heading_rad)
    goal_radius = _num(src, "goal_radius", data.get("goal_radius", 10.0), positive=True, max_abs=min(w, h))
    ms = data.get("max_steps", 800)
    if isinstance(ms, bool) or not isinstance(ms, int) or not 0 < ms <= LIMITS.max_steps:
        raise ScenarioError(f"{src}: max_steps: expected an integer in 1..{LIMITS.max_steps}, "
                            f"got {json.dumps(ms)[:40]}")
    if not isinstance(data["obstacles"], list):
        raise ScenarioError(f"{src}: obstacles: expected a list")
    if len(data["obstacles"]) > LIMITS.max_obstacles:
        raise ScenarioError(f"{src}: obstacles: {len(data['obstacles'])} obstacles, at most {LIMITS.max_obstacles}")
    obstacles = []
    for k, o in enumerate(data["obstacles"]):
        where = f"obstacles[{k}]"
        if not isinstance(o, dict):
            raise ScenarioError(f"{src}: {where}: expected an object")
        shape = o.get("shape")
        if shape not in ("circle", "square"):
            raise ScenarioError(f"{src}: {where}.shape: unknown shape {json.dumps(shape)[:40]} (circle or square)")
        size_key = "radius" if shape == "circle" else "side"
        for key in ("center", size_key):
            if key not in o:
                raise ScenarioError(f"{src}: {where}.{key}: missing key")
        allowed = {"shape", "center", size_key, "velocity"}
        extra = sorted(set(o) - allowed)
        if extra:
            raise ScenarioError(f"{src}: {where}.{extra[0]}: unknown key for a {shape}")
        center = _vec(src, f"{where}.center", o["center"])
        size = _num(src, f"{where}.{size_key}", o[size_key], positive=True, max_abs=max(w, h))
        vel = _vec(src, f"{where}.velocity", o["velocity"], LIMITS.max_speed_m_s) if "velocity" in o else (0.0, 0.0)
        if math.hypot(*vel) > LIMITS.max_speed_m_s:
            raise ScenarioError(f"{src}: {where}.velocity: faster than {LIMITS.max_speed_m_s:g} m/s")
        obstacles.append(Obstacle(shape, center, size, vel))
    formation = data.get("formation")
    if formation is not None and not isinstance(formation, dict):
        raise ScenarioError(f"{src}: formation: expected an object")
    sc = Scenario(name=data["name"], arena_m=(w, h), start_m=start, goal_m=goal, obstacles=tuple(obstacles),
                  start_heading_rad=heading, goal_radius_m=goal_radius, max_steps=ms, formation=formation,
                  arena_origin_m=origin)
    lo, hi = sc.arena_min_m, sc.arena_max_m
    for label, p in (("start", start), ("goal", goal)):
        if not sc.inside_arena(p):
            raise ScenarioError(f"{src}: {label}: {list(p)} is outside the arena "
                                f"(x in ({lo[0]:g}, {hi[0]:g}), y in ({lo[1]:g}, {hi[1]:g}))")
    for k, o in enumerate(obstacles):
        if not sc.inside_arena(o.center_m, closed=True):
            raise ScenarioError(f"{src}: obstacles[{k}].center: {list(o.center_m)} is outside the arena")
    if obstacles:
        world = sc.world()
        pts = np.array([[start, goal]], float)
        d, _ = surface_distance(pts, world)
        radius = KinematicsConfig().vehicle_radius_m
        for n, label in enumerate(("start", "goal")):
            k = int(np.argmin(d[0, n]))
            if d[0, n, k] <= radius:
                raise ScenarioError(f"{src}: {label}: {pts[0, n].tolist()} is inside obstacles[{k}]")
    if formation is not None:
        _check_formation(src, sc)
    return sc


def _check_formation(src: str, sc: Scenario) -> None:
    f = sc.formation or {}
    known = {"offsets", "starts", "leader_id", "k_p", "k_v", "observes_leader", "edges", "offsets_frame"}
    extra = sorted(set(f) - known)
    if extra:
        raise ScenarioError(f"{src}: formation.{extra[0]}: unknown key")
    for key in ("offsets", "starts"):
        if key in f:
            if not isinstance(f[key], list) or not f[key]:
                raise ScenarioError(f"{src}: formation.{key}: expected a list of [x, y]")
            if len(f[key]) > 250:
                raise ScenarioError(f"{src}: formation.{key}: at most 250 UAVs (MAVLink system ids)")
            for k, v in enumerate(f[key]):
                _vec(src, f"formation.{key}[{k}]", v, max(sc.arena_m))
    for key in ("k_p", "k_v"):
        if key in f:
            _num(src, f"formation.{key}", f[key], positive=True, max_abs=LIMITS.max_gain)
    # UAV ids are integers (a float id such as 2.5 would pass the range checks and crash later)
    if "leader_id" in f:
        _int_id(src, "formation.leader_id", f["leader_id"])
    if "observes_leader" in f:
        if not isinstance(f["observes_leader"], list):
            raise ScenarioError(f"{src}: formation.observes_leader: expected a list of UAV ids")
        for k, i in enumerate(f["observes_leader"]):
            _int_id(src, f"formation.observes_leader[{k}]", i)
    if "edges" in f:
        if not isinstance(f["edges"], list):
            raise ScenarioError(f"{src}: formation.edges: expected a list of [i, j] UAV id pairs")
        for k, e in enumerate(f["edges"]):
            if not isinstance(e, list) or len(e) != 2:
                raise ScenarioError(f"{src}: formation.edges[{k}]: expected [i, j], got {json.dumps(e)[:40]}")
            for i in e:
                _int_id(src, f"formation.edges[{k}]", i)
    try:
        cc = sc.consensus()
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"{src}: formation: {exc}") from None
    if "starts" in f:
        if len(f["starts"]) != cc.n_uav:
            raise ScenarioError(f"{src}: formation.starts: expected {cc.n_uav} positions, got {len(f['starts'])}")
        starts = np.asarray(f["starts"], float)
        for k, p in enumerate(starts):
            if not sc.inside_arena(p):
                raise ScenarioError(f"{src}: formation.starts[{k}]: {p.tolist()} is outside the arena")
        if sc.obstacles:
            d, _ = surface_distance(starts[None], sc.world())
            radius = KinematicsConfig().vehicle_radius_m
            for k in range(len(starts)):
                m = int(np.argmin(d[0, k]))
                if d[0, k, m] <= radius:
                    raise ScenarioError(f"{src}: formation.starts[{k}]: {starts[k].tolist()} is inside obstacles[{m}]")


def _int_id(src: str, where: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ScenarioError(f"{src}: {where}: expected an integer UAV id, got {json.dumps(v)[:40]}")
    return v


def load_scenario(path: str | Path) -> Scenario:
    """Load one JSON scenario file (one-line ScenarioError on any problem)."""
    p = Path(path)
    try:
        if p.stat().st_size > LIMITS.max_file_bytes:
            raise ScenarioError(f"{p}: larger than {LIMITS.max_file_bytes // (1024 * 1024)} MiB")
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{p}: not UTF-8 text") from None
    try:
        data = json.loads(text, object_pairs_hook=_no_duplicates)
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{p}: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except RecursionError:
        raise ScenarioError(f"{p}: JSON nested too deeply") from None
    except _DuplicateKey as exc:
        raise ScenarioError(f"{p}: {exc.args[0]}: duplicate key") from None
    return parse_scenario(data, str(p))


class _DuplicateKey(ValueError):
    pass


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


def builtin_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("uavbridge.scenarios").iterdir() if p.name.endswith(".json"))


def builtin(name: str) -> Scenario:
    ref = resources.files("uavbridge.scenarios") / f"{name}.json"
    if not ref.is_file():
        raise ScenarioError(f"{name}: no such built-in scenario (built-ins: {', '.join(builtin_names())})")
    return parse_scenario(json.loads(ref.read_text(encoding="utf-8")), f"builtin:{name}")


def resolve(spec: str) -> list[Scenario]:
    """A built-in name, a JSON file, or a folder of JSON files (sorted by name)."""
    p = Path(spec)
    if p.is_dir():
        files = sorted(p.glob("*.json"))
        if not files:
            raise ScenarioError(f"{p}: folder holds no .json scenario files")
        return [load_scenario(f) for f in files]
    if p.suffix == ".json" or p.exists():
        return [load_scenario(p)]
    return [builtin(spec)]


def resolve_one(spec: str, purpose: str) -> Scenario:
    """Exactly one scenario from ``spec`` (name or file); ScenarioError otherwise."""
    scs = resolve(spec)
    if len(scs) != 1:
        raise ScenarioError(f"--scenario {spec}: holds {len(scs)} scenarios; {purpose} flies one")
    return scs[0]


# ----------------------------------------------------------------------------- generator

_SALT = {"validation": 0x5A11D, "train": 0x7EA1, "dynamic": 0xD1A, "trap": 0x7AA9}


def generate(kind: str, count: int, seed: int, n_obstacles: tuple[int, int] = (18, 30),
             moving_fraction: float = 0.25, formation: bool = False) -> list[Scenario]:
    """Deterministic scenarios of the paper's environment (§IV.A): 600 x 600 m, circles of
    r = 15, squares of side 15, movers at 5 m/s, start and goal >= 420 m apart.

    ``kind`` salts the seed ("validation" and "train" never share a scenario for the same
    seed). Some obstacles are dropped on the start-goal corridor so most episodes meet
    obstacles. With ``formation`` the start area keeps room for the six-UAV wedge.
    """
    if kind not in _SALT:
        raise ScenarioError(f"--generate: unknown set {kind!r} (one of {', '.join(_SALT)})")
    rng = np.random.default_rng([seed, _SALT[kind]])
    out = []
    cc = ConsensusConfig()
    for n in range(count):
        out.append(_one(rng, f"{kind}-{seed}-{n:04d}", n_obstacles, moving_fraction, formation, cc))
    return out


def _one(rng: np.random.Generator, name: str, n_obs: tuple[int, int], moving_fraction: float,
         formation: bool, cc: ConsensusConfig) -> Scenario:
    size = 600.0
    margin = 70.0 if formation else 30.0
    while True:
        start = rng.uniform(margin, size - margin, 2)
        goal = rng.uniform(30.0, size - 30.0, 2)
        if np.linalg.norm(goal - start) >= 420.0:
            break
    keep_out = [(start, 90.0 if formation else 40.0), (goal, 35.0)]
    if formation:
        probe = Scenario(name=name, arena_m=(size, size), start_m=tuple(start), goal_m=tuple(goal))
        for p0 in probe.formation_starts(probe.consensus(cc)):
            keep_out.append((p0, 30.0))
    obstacles: list[Obstacle] = []
    n = int(rng.integers(n_obs[0], n_obs[1] + 1))
    tries = 0
    while len(obstacles) < n and tries < 10000:
        tries += 1
        if rng.random() < 0.4:  # on the corridor
            t = rng.uniform(0.15, 0.85)
            lateral = rng.normal(0.0, 25.0)
            d = (goal - start) / np.linalg.norm(goal - start)
            c = start + t * (goal - start) + lateral * np.array([-d[1], d[0]])
        else:
            c = rng.uniform(15.0, size - 15.0, 2)
        if not (15.0 <= c[0] <= size - 15.0 and 15.0 <= c[1] <= size - 15.0):
            continue
        if any(np.linalg.norm(c - p) < r + 15.0 for p, r in keep_out):
            continue
        if any(np.linalg.norm(c - np.asarray(o.center_m)) < 25.0 for o in obstacles):
            continue
        shape = "circle" if rng.random() < 0.5 else "square"
        size_m = 15.0 if shape == "circle" else 15.0
        vel = (0.0, 0.0)
        if rng.random() < moving_fraction:
            a = rng.uniform(0, 2 * np.pi)
            vel = (float(5.0 * np.cos(a)), float(5.0 * np.sin(a)))
        obstacles.append(Obstacle(shape, (float(c[0]), float(c[1])), size_m, vel))
    return Scenario(name=name, arena_m=(size, size), start_m=(float(start[0]), float(start[1])),
                    goal_m=(float(goal[0]), float(goal[1])), obstacles=tuple(obstacles))
