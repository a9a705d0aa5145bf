"""`uavbridge plot`: fly one scenario offline (recorded) and write the flight's PNG."""

from __future__ import annotations

import argparse

from uavbridge.commands.common import add_controller_arguments, make_controller, controller_names
from uavbridge.config import DEFAULT
from uavbridge.errors import UserError
from uavbridge.plotting import plot_flight
from uavbridge.scenario import ScenarioError, resolve_one
from uavbridge.sim import run_episodes
from uavbridge.models.metrics import OUTCOME_NAMES


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", "-s", default="symmetric-trap", help="built-in name or JSON file")
    add_controller_arguments(p)
    p.add_argument("--formation", action="store_true", help="fly the six-UAV formation")
    p.add_argument("--out", "-o", default="flight.png", help="PNG to write (default flight.png)")


def run(args: argparse.Namespace) -> int:
    try:
        scs = [resolve_one(args.scenario, "plot")]
    except ScenarioError as exc:
        raise UserError(str(exc)) from None
    names = controller_names(args)
    if len(names) != 1:
        raise UserError("--controller: plot takes one controller")
    cfg = DEFAULT
    res = run_episodes(scs, make_controller(names[0], args, cfg), cfg, formation=args.formation, record=True)
    files = plot_flight(scs[0], res, cfg, args.out, title=f"{scs[0].name} — {names[0]}")
    print(f"{scs[0].name}: {OUTCOME_NAMES[int(res.outcome[0])]} after {int(res.steps[0])} steps; wrote {', '.join(files)}")
    return 0
