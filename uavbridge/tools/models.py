"""`uavbridge bench models`: vehicle-steps/s of the core models in the offline simulator.

Each figure times :func:`uavbridge.sim.run_episodes` itself, so one vehicle-step is the
whole reference step: range scan (72 sectors) -> perception -> APF field -> force ->
[a_c, ω_c] -> kinematics -> movers -> outcome checks. A batch of B generated worlds with
exactly ``--obstacles`` obstacles each (a quarter of them moving) flies one leader per
world for ``--steps`` steps; the batch of 1 flies the same worlds one at a time, and the
ratio between the two is the gain from batching. Run pinned to one core.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace

import numpy as np

from uavbridge.cli.parser import print_json_line
from uavbridge.config import DEFAULT, Config
from uavbridge.errors import UserError
from uavbridge.leader import ApfController
from uavbridge.models.apf import attractive, repulsive
from uavbridge.models.control import force_to_velocity, setpoint_to_command
from uavbridge.models.kinematics import step as kin_step
from uavbridge.models.sensor import perceive, scan_cm
from uavbridge.models.world import collided, stack_worlds, step_obstacles
from uavbridge.scenario import Scenario, generate
from uavbridge.sim import run_episodes

TARGET_VEHICLE_STEPS_S = 20_000.0  # issue 2: batch of 256 among 25 obstacles, one core


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch", type=int, default=256, help="vehicles (one per world) in the batched run (default 256)")
    p.add_argument("--obstacles", type=int, default=25, help="obstacles per world (default 25)")
    p.add_argument("--steps", type=int, default=200, help="steps per episode (default 200)")
    p.add_argument("--single", type=int, default=8, help="worlds flown one at a time for the batch-of-1 figure (default 8)")
    p.add_argument("--repeat", type=int, default=3, help="timed repetitions; the best is reported (default 3)")
    p.add_argument("--core", type=int, default=None, help="CPU core to pin to (default: the lowest allowed)")
    p.add_argument("--seed", type=int, default=0, help="generator seed (default 0)")
    p.add_argument("--k-att", type=float, default=None, help="apf k_att (default: the configured fixed gain)")
    p.add_argument("--k-rep", type=float, default=None, help="apf k_rep (default: the configured fixed gain)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line of stdout")


def _worlds(batch: int, obstacles: int, steps: int, seed: int) -> list[Scenario]:
    scs = generate("validation", batch, seed, n_obstacles=(obstacles, obstacles))
    return [replace(sc, max_steps=steps) for sc in scs]


def _rate(scenarios: list[Scenario], cfg: Config, batch: int) -> tuple[float, int, float]:
    """(vehicle-steps/s, vehicle-steps, wall s) flying ``scenarios`` in batches of ``batch``."""
    total_steps = 0
    t0 = time.perf_counter()
    for k in range(0, len(scenarios), batch):
        res = run_episodes(scenarios[k:k + batch], ApfController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default), cfg)
        total_steps += int(np.sum(res.steps))
    wall = time.perf_counter() - t0
    return total_steps / wall, total_steps, wall


def _stages(scenarios: list[Scenario], cfg: Config, steps: int) -> dict[str, float]:
    """Microseconds per batch step of each public model function (no outcome bookkeeping)."""
    world = stack_worlds([sc.world() for sc in scenarios])
    b = len(scenarios)
    state = np.array([[[sc.start_m[0], sc.start_m[1], sc.heading_rad, 0.0]] for sc in scenarios])
    goal = np.array([sc.goal_m for sc in scenarios], float)
    kin, apf = cfg.kin, cfg.apf
    k_att, k_rep, theta = np.full(b, apf.k_att_default), np.full(b, apf.k_rep_default), np.zeros(b)
    lo, hi = world.arena_min_m[:, None, :], world.arena_max_m[:, None, :]
    acc = dict.fromkeys(("scan", "perceive", "field", "command", "kinematics", "obstacles", "collision"), 0.0)
    for _ in range(steps):
        t = [time.perf_counter()]
        scan = scan_cm(state[..., :2], world, cfg.sensor)
        t.append(time.perf_counter())
        rel, mask = perceive(scan, cfg.sensor)
        t.append(time.perf_counter())
        force = attractive(state[:, 0, :2], goal, k_att, apf) + repulsive(rel[:, 0], mask[:, 0], k_rep, theta, apf)
        t.append(time.perf_counter())
        cmd = setpoint_to_command(state, force_to_velocity(force, apf, apf.v_cruise_m_s)[:, None, :], kin)
        t.append(time.perf_counter())
        state = kin_step(state, cmd, kin, lo, hi)
        t.append(time.perf_counter())
        world = step_obstacles(world, kin.dt_s)
        t.append(time.perf_counter())
        collided(state[..., :2], world, kin.vehicle_radius_m)
        t.append(time.perf_counter())
        for name, a, z in zip(acc, t[:-1], t[1:]):
            acc[name] += z - a
    return {k: 1e6 * v / steps for k, v in acc.items()}


def run(args: argparse.Namespace) -> int:
    for flag in ("batch", "obstacles", "steps", "single", "repeat"):
        if getattr(args, flag) <= 0 and not (flag == "obstacles" and args.obstacles == 0):
            raise UserError(f"--{flag} must be > 0")
    allowed = sorted(os.sched_getaffinity(0))
    core = allowed[0] if args.core is None else args.core
    if core not in allowed:
        raise UserError(f"--core {core}: not one of this process's cores {allowed}")
    cfg = DEFAULT
    k_att = cfg.apf.k_att_default if args.k_att is None else args.k_att
    k_rep = cfg.apf.k_rep_default if args.k_rep is None else args.k_rep
    cfg = replace(cfg, apf=replace(cfg.apf, k_att_default=k_att, k_rep_default=k_rep))
    scs = _worlds(max(args.batch, args.single), args.obstacles, args.steps, args.seed)
    batched, singles = scs[:args.batch], scs[:args.single]
    os.sched_setaffinity(0, {core})
    try:
        _rate(singles[:1], cfg, 1)  # warm-up (imports, caches)
        best_b = max((_rate(batched, cfg, args.batch) for _ in range(args.repeat)), key=lambda r: r[0])
        best_1 = max((_rate(singles, cfg, 1) for _ in range(args.repeat)), key=lambda r: r[0])
        stages = _stages(batched, cfg, min(args.steps, 50))
    finally:
        os.sched_setaffinity(0, set(allowed))
    ratio = best_b[0] / best_1[0]
    met = best_b[0] >= TARGET_VEHICLE_STEPS_S
    print(f"core models, pinned to core {core}; {args.obstacles} obstacles per world, {args.steps} steps per episode, "
          f"apf k_att {k_att:g} k_rep {k_rep:g} (scan + perception + APF + command + kinematics + movers + outcome checks; run_episodes)")
    print(f"  batch of {args.batch:4d}: {best_b[0]:10,.0f} vehicle-steps/s  ({best_b[1]} vehicle-steps in {best_b[2]:.2f} s)")
    print(f"  batch of    1: {best_1[0]:10,.0f} vehicle-steps/s  ({best_1[1]} vehicle-steps in {best_1[2]:.2f} s, "
          f"{args.single} worlds one at a time)")
    print(f"  batching gain: {ratio:.1f}x   target {TARGET_VEHICLE_STEPS_S:,.0f} vehicle-steps/s at batch 256: "
          f"{'met' if met else 'NOT met'}")
    print(f"  per batch step of {args.batch} (us): " + "  ".join(f"{k} {v:.0f}" for k, v in stages.items()))
    sys.stdout.flush()
    if args.json:
        print_json_line({"suite": "models", "core": core, "batch": args.batch, "obstacles": args.obstacles,
                         "steps": args.steps, "batch_vehicle_steps_s": best_b[0], "single_vehicle_steps_s": best_1[0],
                         "ratio": ratio, "target_vehicle_steps_s": TARGET_VEHICLE_STEPS_S, "target_met": met,
                         "stage_us_per_batch_step": stages})
    return 0
