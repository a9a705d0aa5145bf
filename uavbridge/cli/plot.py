"""`uavbridge plot`: fly one scenario offline (recorded) and write the flight's PNG."""

from __future__ import annotations

import argparse

from uavbridge.cli import args as A
from uavbridge.config import DEFAULT
from uavbridge.models.metrics import OUTCOME_NAMES
from uavbridge.plotting import plot_flight
from uavbridge.sim import run_episodes


def add_arguments(p: argparse.ArgumentParser) -> None:
    A.add_scenario_arguments(p, "symmetric-trap")
    A.add_controller_arguments(p)
    p.add_argument("--formation", action="store_true", help="fly the six-UAV formation")
    A.add_airframe_argument(p)
    p.add_argument("--out", "-o", default="flight.png", help="PNG to write (default flight.png)")


def run(args: argparse.Namespace) -> int:
    scs = [A.load_one_scenario(args.scenario, "plot")]
    name = A.controller_name(args)
    cfg = A.config_with_airframe(DEFAULT, args.airframe)
    res = run_episodes(scs, A.make_controller(name, args.k_att, args.k_rep, args.policy, cfg), cfg,
                       formation=args.formation, record=True)
    files = plot_flight(scs[0], res, cfg, args.out, title=f"{scs[0].name} — {name}")
    print(f"{scs[0].name}: {OUTCOME_NAMES[int(res.outcome[0])]} after {int(res.steps[0])} steps; wrote {', '.join(files)}")
    return 0
