"""Real calls of the pipeline's numpy pieces, recorded once and replayed against any tree:
the outputs compared bit for bit, the CPU per call timed.

    python uavbridge/tools/call_replay.py capture OUT.pkl -- MODULE [ARGS...]
    python uavbridge/tools/call_replay.py replay OUT.pkl [OUT.pkl ...] [--reps N] [--only TEXT]

``capture`` runs ``python -m MODULE ARGS`` (e.g. ``uavbridge eval ...`` or
``uavbridge.tools.swarm_probe ...``) with the functions of :data:`PURE` and the memories'
``update`` methods of :data:`METHODS` wrapped: up to :data:`MAX_CALLS` calls of each
(the first :data:`FIRST_CALLS`, then every 7th; both can be set from the environment) are
written with their arguments and results (a method's: its memory's state before and after;
a function's: its arguments after it too, for a memory passed in). ``replay`` (run with ``PYTHONPATH`` = the tree to
test) calls the same functions of the tree it imports on the recorded arguments and
compares every result and memory state byte for byte (dtype, shape, the bytes: -0.0 is
not 0.0, NaN payloads count), then times each function over its recorded calls (best of
``--reps`` passes, µs a call). Exit status 1 on any difference. A measuring tool, not part
of the pipeline.
"""

from __future__ import annotations

import copy
import importlib
import os
import pickle
import runpy
import sys
import time
from typing import Any

import numpy as np

#: the wrapped functions, module -> names
PURE = {"uavbridge.models.sensor": ["perceive", "local_minima", "sector_points", "sector_runs", "nearest_minimum",
                                    "point_sectors", "nearest_obstacle", "distances_to_cm", "scan_m_from_surface"],
        "uavbridge.models.obstacle_motion": ["closing_speed"],
        "uavbridge.models.trail": ["corridor_blocked"],
        "uavbridge.models.kinematics": ["velocity_ned", "step", "wrap_pi", "clip_command"],
        "uavbridge.models.safety": ["safety_filter", "fence_points", "_hazards", "_safe_speed",
                                    "_jerk_filter", "_holonomic_filter", "stopping_distance",
                                    "stopping_distance_known", "speed_for_distance"],
        "uavbridge.models.consensus": ["follower_control", "consensus_accel", "obstacle_accel", "separation_accel",
                                       "approach_damping", "accel_to_command", "formation_pace",
                                       "leader_separation_force"],
        "uavbridge.models.apf": ["clip_norm", "rotate", "tangent_side", "repulsive", "escape_vortex"],
        "uavbridge.models.airframe": ["clip_norm"]}
#: the wrapped memory methods, "Class.method" -> module
METHODS = {"LeaderTrail.update": "uavbridge.models.trail", "ObstacleMotion.update": "uavbridge.models.obstacle_motion"}
MAX_CALLS = int(os.environ.get("CALL_REPLAY_MAX", "400"))
#: every call up to this many, then every 7th (``CALL_REPLAY_FIRST``; a batch of 200 rows is large)
FIRST_CALLS = int(os.environ.get("CALL_REPLAY_FIRST", "150"))
_PRELOAD = ("uavbridge.step", "uavbridge.sim", "uavbridge.runtime.cores", "policies.env")


def _capture(out_path: str, target: str, argv: list[str]) -> None:
    rec: dict[str, dict[str, Any]] = {}

    def keep(name: str) -> bool:
        r = rec.setdefault(name, {"n": 0, "calls": []})
        r["n"] += 1
        return len(r["calls"]) < MAX_CALLS and (r["n"] <= FIRST_CALLS or r["n"] % 7 == 0)

    def wrap(name, f):
        def w(*a, **k):
            if not keep(name):
                return f(*a, **k)
            a0, k0 = copy.deepcopy(a), copy.deepcopy(k)
            r = f(*a, **k)  # the arguments after it too: a memory passed in (an escape) is updated in place
            rec[name]["calls"].append((a0, k0, copy.deepcopy(r), copy.deepcopy((a, k))))
            return r
        return w

    def wrap_method(name, f):
        def w(self, *a, **k):
            if not keep(name):
                return f(self, *a, **k)
            before, a0, k0 = copy.deepcopy(self.__dict__), copy.deepcopy(a), copy.deepcopy(k)
            r = f(self, *a, **k)
            rec[name]["calls"].append((before, a0, k0, copy.deepcopy(r), copy.deepcopy(self.__dict__)))
            return r
        return w

    for m in _PRELOAD:
        try:
            importlib.import_module(m)
        except ImportError:
            pass
    for modname, names in PURE.items():
        mod = importlib.import_module(modname)
        for nm in names:
            orig = getattr(mod, nm, None)
            if orig is None:
                continue
            wrapped = wrap(f"{modname}.{nm}", orig)
            for m in list(sys.modules.values()):  # every `from ... import name` too
                if getattr(m, "__name__", "").startswith(("uavbridge", "policies", "sim_sitl")):
                    for attr, val in list(vars(m).items()):
                        if val is orig:
                            setattr(m, attr, wrapped)
    for name, modname in METHODS.items():
        cls_name, meth = name.split(".")
        cls = getattr(importlib.import_module(modname), cls_name)
        setattr(cls, meth, wrap_method(name, getattr(cls, meth)))

    def dump() -> None:
        with open(out_path, "wb") as fh:
            pickle.dump(rec, fh)
        print("captured", {k: len(v["calls"]) for k, v in rec.items()}, file=sys.stderr)

    real_exit = os._exit

    def exit_after_dump(code: int) -> None:  # the probe leaves with os._exit
        dump()
        real_exit(code)

    os._exit = exit_after_dump  # type: ignore[assignment]
    sys.argv = [target] + argv
    try:
        runpy.run_module(target, run_name="__main__", alter_sys=True)
    finally:
        dump()


def same(a: Any, b: Any, path: str = "result") -> str | None:
    """None when a and b are equal bit for bit, else where they differ."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return f"{path}: {type(a).__name__} vs {type(b).__name__}"
        if a.dtype != b.dtype or a.shape != b.shape:
            return f"{path}: {a.dtype}{a.shape} vs {b.dtype}{b.shape}"
        return None if np.ascontiguousarray(a).tobytes() == np.ascontiguousarray(b).tobytes() else f"{path}: values"
    if isinstance(a, (tuple, list)):
        if type(a) is not type(b) or len(a) != len(b):
            return f"{path}: {type(a).__name__} of {len(a)} vs {type(b).__name__}"
        return next((d for i, (x, y) in enumerate(zip(a, b)) if (d := same(x, y, f"{path}[{i}]"))), None)
    if isinstance(a, dict):
        if not isinstance(b, dict) or set(a) != set(b):
            return f"{path}: keys"
        return next((d for k in a if (d := same(a[k], b[k], f"{path}.{k}"))), None)
    if isinstance(a, float) and isinstance(b, float):
        return None if np.float64(a).tobytes() == np.float64(b).tobytes() else f"{path}: {a!r} vs {b!r}"
    if type(a) is not type(b):
        return f"{path}: {type(a).__name__} vs {type(b).__name__}"
    if type(a).__eq__ is object.__eq__ and hasattr(a, "__dict__"):  # a memory: its state
        return same(vars(a), vars(b), f"{path}.__dict__")
    try:
        return None if a == b else f"{path}: {a!r} vs {b!r}"
    except (TypeError, ValueError):  # an object without a plain equality (a config): not compared
        return None


def _batch(args: tuple) -> int:
    """The rows of a call: the leading size of its first argument of two dimensions or more."""
    return next((a.shape[0] for a in args if isinstance(a, np.ndarray) and a.ndim >= 2), 1)


def _by_batch(calls: list) -> dict[str, list]:
    """A function's calls by their rows (B=1, B=2-9, B=10-99, B>=100): per-call cost is
    numpy's per-call overhead at one row, the arithmetic at 200."""
    out: dict[str, list] = {}
    for c in calls:
        b = _batch(c[0])
        key = "B=1" if b == 1 else "B=2-9" if b < 10 else "B=10-99" if b < 100 else "B>=100"
        out.setdefault(key, []).append(c)
    return dict(sorted(out.items(), key=lambda kv: ["B=1", "B=2-9", "B=10-99", "B>=100"].index(kv[0])))


def _replay(paths: list[str], reps: int, only: str | None) -> int:
    bad = 0
    for path in paths:
        with open(path, "rb") as fh:
            rec = pickle.load(fh)
        for name in sorted(rec):
            calls = rec[name]["calls"]
            if not calls or (only and only not in name):
                continue
            if name in METHODS:
                cls_name, meth = name.split(".")
                cls = getattr(importlib.import_module(METHODS[name]), cls_name)
                f = getattr(cls, meth)

                def fresh(before):
                    o = cls.__new__(cls)
                    o.__dict__.update(copy.deepcopy(before))
                    return o
                for i, (before, a, k, r, after) in enumerate(calls):
                    o = fresh(before)
                    got = f(o, *copy.deepcopy(a), **copy.deepcopy(k))
                    d = same(r, got) or same(after, o.__dict__, "state")
                    if d:
                        bad += 1
                        print(f"DIFF {path} {name} call {i}: {d}")
                        break
                best = float("inf")
                for _ in range(reps):
                    objs = [(fresh(c[0]), c[1], c[2]) for c in calls]
                    t0 = time.process_time()
                    for o, a, k in objs:
                        f(o, *a, **k)
                    best = min(best, time.process_time() - t0)
            else:
                mod, fn = name.rsplit(".", 1)
                if fn not in PURE.get(mod, ()):  # captured by another version of this list
                    print(f"{os.path.basename(path):16s} {name:50s} skipped (not in PURE)")
                    continue
                f = getattr(importlib.import_module(mod), fn)
                for i, (a, k, r, *after) in enumerate(calls):
                    a1, k1 = copy.deepcopy(a), copy.deepcopy(k)
                    d = same(r, f(*a1, **k1)) or (same(after[0], (a1, k1), "arguments after") if after else None)
                    if d:
                        bad += 1
                        print(f"DIFF {path} {name} call {i}: {d}")
                        break
                for bucket, group in _by_batch(calls).items():
                    best = float("inf")
                    for _ in range(reps):
                        t0 = time.process_time()
                        for a, k, *_r in group:
                            f(*a, **k)
                        best = min(best, time.process_time() - t0)
                    print(f"{os.path.basename(path):16s} {name:50s} {bucket:>7s} {len(group):4d} calls "
                          f"{best / len(group) * 1e6:9.1f} us/call")
                continue
            print(f"{os.path.basename(path):16s} {name:50s} {'all':>7s} {len(calls):4d} calls "
                  f"{best / len(calls) * 1e6:9.1f} us/call")
    print("differences:", bad)
    return 1 if bad else 0


def main() -> None:
    args = sys.argv[1:]
    if len(args) >= 4 and args[0] == "capture" and args[2] == "--":
        _capture(args[1], args[3], args[4:])
        return
    if len(args) >= 2 and args[0] == "replay":
        reps, only, paths = 5, None, []
        it = iter(args[1:])
        for a in it:
            if a == "--reps":
                reps = int(next(it, "5"))
            elif a == "--only":
                only = next(it, None)
            else:
                paths.append(a)
        sys.exit(_replay(paths, reps, only))
    print("usage: call_replay.py capture OUT.pkl -- MODULE [ARGS...] | replay OUT.pkl... [--reps N] [--only TEXT]",
          file=sys.stderr)
    sys.exit(2)


if __name__ == "__main__":
    main()
