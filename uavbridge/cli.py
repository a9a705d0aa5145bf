"""`uavbridge` command line: the one place that wires the packages together.

Each sub-command lives in its own module exposing ``add_arguments(parser)`` and
``run(args) -> int``; only the chosen one is imported. Bad input ends with one line
``uavbridge: error: ...`` and exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys

from uavbridge.errors import UserError

#: name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "eval": ("uavbridge.commands.evaluate", "fly episodes in the offline simulator and print success rates"),
    "plot": ("uavbridge.commands.plot", "fly one scenario offline and draw trajectories, formation error and controls"),
    "bench": ("uavbridge.commands.bench", "benchmarks that print figures (models, ...)"),
    "train": ("policies.cli_train", "train the TD3-APF leader policy"),
    "plot-training": ("policies.cli_plot_training", "draw training curves (paper Figs 6-8) from a training CSV"),
    "sitl": ("sim_sitl.cli", "run the bundled MAVLink SITL swarm"),
    "fly": ("uavbridge.runtime.cli_fly", "fly the swarm: SITL + agents over Zenoh + MAVLink"),
    "agent": ("uavbridge.runtime.cli_agent", "run one onboard agent (leader or follower)"),
    "router": ("uavbridge.runtime.cli_router", "run a Zenoh router (TLS/mTLS, access control) from a --zenoh-config file"),
    "export": ("deploy.cli", "export the leader policy (TorchScript, ONNX)"),
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, no usage dump
        raise UserError(f"{self.prog}: {message} (see --help)")


def _top_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="uavbridge", description="TD3-APF leader + consensus followers over MAVLink and Zenoh")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (_mod, help_) in COMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        return _main(argv)
    except UserError as exc:
        print(f"uavbridge: error: {exc}", file=sys.stderr)
        return 2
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
    modname, help_ = COMMANDS[name]
    try:
        mod = importlib.import_module(modname)
    except ModuleNotFoundError as exc:
        if exc.name and modname.startswith(exc.name):
            raise UserError(f"command {name!r} is not available in this build") from None
        raise
    parser = _Parser(prog=f"uavbridge {name}", description=help_)
    mod.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    return int(mod.run(args) or 0)


def print_json_line(obj: object) -> None:
    """One JSON object on the last line of stdout."""
    sys.stdout.write(json.dumps(obj, sort_keys=True) + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    sys.exit(main())
