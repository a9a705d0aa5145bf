"""`uavbridge` command line: the one place that wires the packages together.

Each sub-command is one module of this package exposing ``add_arguments(parser)`` and
``run(args) -> int``; the arguments several commands share (scenario, controller, fault
injection, Zenoh) are defined once in :mod:`uavbridge.cli.args`. Only the chosen
command's module is imported (a plain import in :func:`command_module`: ``uavbridge sitl``
and every agent process start without torch). Bad input ends with one line
``uavbridge: error: ...`` and exit status 2, never a traceback.
"""

from __future__ import annotations

import logging
import sys
from types import ModuleType

from uavbridge.cli.parser import CliParser, print_json_line
from uavbridge.errors import UserError

__all__ = ["COMMANDS", "CliParser", "command_module", "main", "print_json_line"]

#: name -> one-line help
COMMANDS: dict[str, str] = {
    "eval": "fly episodes in the offline simulator and print success rates",
    "plot": "fly one scenario offline and draw trajectories, formation error and controls",
    "bench": "benchmarks that print figures (models, sitl, runtime, train, export, faults, soak)",
    "train": "train the TD3-APF leader policy",
    "plot-training": "draw training curves (paper Figs 6-8) from a training CSV",
    "sitl": "run the bundled MAVLink SITL swarm",
    "fly": "fly the swarm: SITL + agents over Zenoh + MAVLink",
    "agent": "run one onboard agent (leader or follower)",
    "router": "run a Zenoh router (TLS/mTLS, access control) from a --zenoh-config file",
    "export": "export the leader policy (TorchScript, ONNX)",
}


def command_module(name: str) -> ModuleType:
    """The module of sub-command ``name`` (``add_arguments``, ``run``)."""
    match name:
        case "eval":
            from uavbridge.cli import evaluate as mod
        case "plot":
            from uavbridge.cli import plot as mod
        case "bench":
            from uavbridge.cli import bench as mod
        case "train":
            from uavbridge.cli import train as mod
        case "plot-training":
            from uavbridge.cli import plot_training as mod
        case "sitl":
            from uavbridge.cli import sitl as mod
        case "fly":
            from uavbridge.cli import fly as mod
        case "agent":
            from uavbridge.cli import agent as mod
        case "router":
            from uavbridge.cli import router as mod
        case "export":
            from uavbridge.cli import export as mod
        case _:
            raise UserError(f"unknown command {name!r} (one of {', '.join(COMMANDS)})")
    return mod


def _top_parser() -> CliParser:
    p = CliParser(prog="uavbridge", description="TD3-APF leader + consensus followers over MAVLink and Zenoh")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=CliParser)
    for name, help_ in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return _main(argv)
    except UserError as exc:
        print(f"uavbridge: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:
        from uavbridge.mavlink.link import LinkError

        if not isinstance(exc, LinkError):
            raise
        print(f"uavbridge: error: MAVLink link: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("uavbridge: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 1


def _main(argv: list[str]) -> int:
    verbose = "-v" in argv or "--verbose" in argv
    argv = [a for a in argv if a not in ("-v", "--verbose")]
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if not argv or argv[0] in ("-h", "--help"):
        _top_parser().print_help()
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        raise UserError(f"unknown command {name!r} (one of {', '.join(COMMANDS)})")
    mod = command_module(name)
    parser = CliParser(prog=f"uavbridge {name}", description=COMMANDS[name])
    mod.add_arguments(parser)
    return int(mod.run(parser.parse_args(argv[1:])) or 0)
