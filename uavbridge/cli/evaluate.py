"""`uavbridge eval`: batched offline episodes; rates, optional JSON and plot."""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import numpy as np
from tqdm import tqdm

from uavbridge.cli import args as A
from uavbridge.cli.parser import print_json_line
from uavbridge.config import DEFAULT
from uavbridge.errors import UserError
from uavbridge.evaluation import evaluate_results
from uavbridge.models.metrics import SUCCESS
from uavbridge.plotting import plot_flight
from uavbridge.sim import EpisodeResults, run_episodes, summarize


def add_arguments(p: argparse.ArgumentParser) -> None:
    A.add_scenario_arguments(p, sets=True)
    A.add_controller_arguments(p, multiple=True)
    p.add_argument("--formation", action="store_true", help="fly the six-UAV formation (leader + consensus followers)")
    p.add_argument("--vehicles", type=int, default=None, metavar="N",
                   help="fly a formation of N vehicles (2..250; implies --formation): the wedge of `uavbridge fly "
                        "--vehicles`, leader 1 at its apex, every follower observing it, edges chained 2-3-..-N")
    p.add_argument("--no-safety-filter", action="store_true",
                   help="fly without the safety filter (config SafetyConfig.enabled; for before/after figures)")
    A.add_airframe_argument(p)
    p.add_argument("--batch", type=int, default=256, help="episodes per batch (default 256)")
    p.add_argument("--json", action="store_true", help="print one JSON object on the last line of stdout")
    p.add_argument("--plot", metavar="FILE", help="also fly one scenario again, recorded, and write a PNG")
    p.add_argument("--plot-episode", choices=("first", "worst"), default="first",
                   help="which scenario --plot draws: the first of the set (default) or the worst episode (a "
                        "formation's: swarm failure first, then contacts, then the largest slot error at the end; "
                        "alone: a leader failure first, then the smallest clearance)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _spawn_in_free_space(scenarios: list, vehicles: int | None, cfg) -> tuple[list, dict]:
    """The scenarios flown by ``vehicles`` (the fly wedge; None: their own formation), with
    blocked start slots moved to free ones (:func:`uavbridge.spawn.free_starts`); the moves
    are reported on stderr, one line per scenario."""
    from uavbridge.flight.plan import with_vehicles  # the one wedge builder (fly's)
    from uavbridge.scenario import ScenarioError
    from uavbridge.spawn import free_starts, moved_line
    out, moved = [], {}
    for sc in scenarios:
        try:
            sc, mv = free_starts(with_vehicles(sc, vehicles), cfg)
        except ScenarioError as exc:
            raise UserError(str(exc)) from None
        out.append(sc)
        if mv:
            moved[sc.name] = mv
            print(moved_line(sc.name, mv), file=sys.stderr)
    if moved:
        print(f"moved start slots in {len(moved)} of {len(scenarios)} scenarios "
              f"({sum(len(v) for v in moved.values())} slots)", file=sys.stderr)
    return out, moved


def worst_episode(res: EpisodeResults) -> int:
    """Index of the worst episode of a set: a formation's swarm failure before a success,
    then the most contacts (follower-obstacle + inter-vehicle), then the largest slot error
    at the end (a leader that did not arrive counts as infinitely far); alone, a leader
    failure before a success, then the smallest obstacle clearance."""
    if res.swarm_success is None:
        return int(np.lexsort((res.min_clearance_m, res.outcome == SUCCESS))[0])
    slot = np.where(np.isnan(res.slot_error_m), np.inf, res.slot_error_m)
    contacts = res.follower_collisions + res.inter_vehicle_collisions
    return int(np.lexsort((-slot, -contacts, res.swarm_success))[0])


def run(args: argparse.Namespace) -> int:
    if args.batch <= 0:
        raise UserError("--batch must be > 0")
    cfg = A.config_with_airframe(DEFAULT, args.airframe)
    if args.no_safety_filter:
        cfg = replace(cfg, safety=replace(cfg.safety, enabled=False))
    if args.vehicles is not None:
        args.formation = True
    scenarios = A.scenarios_from_args(args)
    moved: dict[str, list] = {}
    if args.formation:
        scenarios, moved = _spawn_in_free_space(scenarios, args.vehicles, cfg)
    names = A.controller_names(args)
    summaries = {}
    for name in names:
        ctl = A.make_controller(name, args.k_att, args.k_rep, args.policy, cfg)
        t0 = time.perf_counter()
        bar = tqdm(total=len(scenarios), desc=f"eval {name}", unit="ep", file=sys.stderr,
                   disable=args.no_progress or len(scenarios) < 4, leave=False)
        results = evaluate_results(scenarios, ctl, cfg, formation=args.formation, batch=args.batch,
                                   progress=bar.update)
        summary = summarize(results)
        bar.close()
        summary["controller"] = name
        if args.formation:
            summary["moved_starts"] = {k: [[m.uav_id, list(m.from_m), list(m.to_m)] for m in v] for k, v in moved.items()}
        summary["wall_s"] = round(time.perf_counter() - t0, 3)
        summaries[name] = summary
        line = (f"{name:<10} episodes {summary['episodes']:4d}  success {summary['success']:6.1%}  "
                f"collision {summary['collision']:6.1%}  out-of-bounds {summary['out_of_bounds']:6.1%}  "
                f"timeout {summary['timeout']:6.1%}  mean steps (success) "
                f"{summary['mean_steps_success'] if summary['mean_steps_success'] is not None else float('nan'):6.1f}")
        if args.formation:
            num = lambda x: "n/a" if x is None else f"{x:.2f}"  # noqa: E731
            line += (f"\n           swarm success {summary['swarm_success']:6.1%}  RMSE at arrival median "
                     f"{num(summary['rmse_arrival_median_m'])} / p90 {num(summary['rmse_arrival_p90_m'])} m  "
                     f"settled median {num(summary['rmse_settled_median_m'])} / p90 "
                     f"{num(summary['rmse_settled_p90_m'])} m  mean RMSE {summary['mean_rmse_m']:.2f} m  "
                     f"min gap {num(summary['min_inter_vehicle_gap_m'])} m  "
                     f"inter-vehicle collisions {summary['inter_vehicle_collisions']}  "
                     f"follower obstacle hits {summary['follower_obstacle_collisions']} "
                     f"({summary['episodes_follower_obstacle_contact']} episodes)")
        print(line + f"  ({summary['wall_s']:.1f} s)", flush=True)
        if args.plot:
            ctl.reset(1)
            pick = scenarios[worst_episode(results) if args.plot_episode == "worst" else 0]
            res = run_episodes([pick], A.make_controller(name, args.k_att, args.k_rep, args.policy, cfg), cfg,
                               formation=args.formation, record=True)
            out = args.plot if len(names) == 1 else args.plot.replace(".png", f"-{name}.png")
            files = plot_flight(pick, res, cfg, out, title=f"{pick.name} — {name}")
            print("wrote " + ", ".join(files))
    if args.json:
        print_json_line(summaries[names[0]] if len(names) == 1 else {"controllers": summaries})
    return 0
