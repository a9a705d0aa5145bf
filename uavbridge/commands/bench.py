"""`uavbridge bench SUITE`: benchmarks that print figures, as ratios to a baseline
measured in the same run. Each suite lives in its own module with
``add_arguments(parser)`` and ``run(args) -> int``."""

from __future__ import annotations

import argparse
import importlib

from uavbridge.errors import UserError

SUITES: dict[str, str] = {
    "models": "uavbridge.bench.models",  # vehicle-steps/s of the core models
    "sitl": "sim_sitl.bench",  # SITL CPU, latency, lockstep ceiling
    "runtime": "uavbridge.runtime.bench",  # agent tick latency, Zenoh latency, swarm CPU
    "train": "policies.bench",  # env-steps/s, gradient-steps/s
    "export": "deploy.bench",  # inference latency of each artefact
    "faults": "uavbridge.runtime.fault_matrix",  # fault -> outcome table (issue 7)
    "soak": "uavbridge.runtime.soak",  # long real-time flight loop: RSS, latency, state age
}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("suite", help="one of: " + ", ".join(SUITES))
    p.add_argument("rest", nargs=argparse.REMAINDER, help="the suite's own options")


def run(args: argparse.Namespace) -> int:
    if args.suite not in SUITES:
        raise UserError(f"unknown benchmark suite {args.suite!r} (one of {', '.join(SUITES)})")
    try:
        mod = importlib.import_module(SUITES[args.suite])
    except ModuleNotFoundError:
        raise UserError(f"benchmark suite {args.suite!r} is not available in this build") from None
    from uavbridge.cli import _Parser

    p = _Parser(prog=f"uavbridge bench {args.suite}")
    mod.add_arguments(p)
    return int(mod.run(p.parse_args(args.rest)) or 0)
