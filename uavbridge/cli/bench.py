"""`uavbridge bench SUITE`: benchmarks that print figures, as ratios to a baseline
measured in the same run. Each suite is a module with ``add_arguments(parser)`` and
``run(args) -> int``; only the chosen one is imported."""

from __future__ import annotations

import argparse
from types import ModuleType

from uavbridge.cli.parser import CliParser
from uavbridge.errors import UserError

#: suite -> what it measures
SUITES: dict[str, str] = {
    "models": "vehicle-steps/s of the core models",
    "sitl": "SITL CPU, latency, lockstep ceiling",
    "runtime": "agent tick latency, Zenoh latency, swarm CPU",
    "train": "env-steps/s, gradient-steps/s",
    "export": "inference latency of each artefact",
    "faults": "fault -> outcome table (issue 7)",
    "soak": "long real-time flight loop: RSS, latency, state age",
}


def suite_module(name: str) -> ModuleType:
    match name:
        case "models":
            from uavbridge.tools import models as mod
        case "sitl":
            from sim_sitl import bench as mod
        case "runtime":
            from uavbridge.tools import runtime_bench as mod
        case "train":
            from policies import bench as mod
        case "export":
            from deploy import bench as mod
        case "faults":
            from uavbridge.tools import fault_matrix as mod
        case "soak":
            from uavbridge.tools import soak as mod
        case _:
            raise UserError(f"unknown benchmark suite {name!r} (one of {', '.join(SUITES)})")
    return mod


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("suite", help="; ".join(f"{k}: {v}" for k, v in SUITES.items()))
    p.add_argument("rest", nargs=argparse.REMAINDER, help="the suite's own options")


def run(args: argparse.Namespace) -> int:
    mod = suite_module(args.suite)
    p = CliParser(prog=f"uavbridge bench {args.suite}", description=SUITES[args.suite])
    mod.add_arguments(p)
    return int(mod.run(p.parse_args(args.rest)) or 0)
