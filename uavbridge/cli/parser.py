"""The argument parser every sub-command uses: a bad flag is one line, never a usage dump."""

from __future__ import annotations

import argparse
import json
import sys

from uavbridge.errors import UserError


class CliParser(argparse.ArgumentParser):
    """``argparse`` whose errors raise :class:`UserError` (``main`` prints one line
    ``uavbridge: error: ...`` and exits 2) instead of printing usage and exiting."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise UserError(f"{self.prog}: {message} (see --help)")


def print_json_line(obj: object) -> None:
    """One JSON object on the last line of stdout."""
    sys.stdout.write(json.dumps(obj, sort_keys=True) + "\n")
    sys.stdout.flush()
