"""`uavbridge plot-training`: the paper's Figs 6-8 from a training CSV (episodes.csv).

Fig 6: mean reward per block of 50 episodes; Fig 7: success rate per block;
Fig 8: cumulative successes. One PNG each (FILE-reward.png, -success.png, -cumulative.png).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np

from uavbridge.errors import UserError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("csv", help="episodes.csv written by `uavbridge train`")
    p.add_argument("--out", default=None, help="PNG path prefix (default: next to the CSV)")
    p.add_argument("--block", type=int, default=50, help="episodes per point (default 50)")


def read_episodes(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(returns, success 0/1) arrays of a training CSV; UserError on a bad file."""
    try:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise UserError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise UserError(f"{path}: not a text CSV") from None
    if not rows:
        raise UserError(f"{path}: no episodes")
    try:
        ret = np.array([float(r["return"]) for r in rows])
        succ = np.array([int(r["success"]) for r in rows])
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{path}: not a `uavbridge train` episodes CSV (needs return and success columns)") from None
    return ret, succ


def plot_training(ret: np.ndarray, succ: np.ndarray, prefix: str, block: int) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(ret) // block
    if n == 0:
        n, block = 1, len(ret)
    x = (np.arange(n) + 1) * block
    mean_ret = ret[: n * block].reshape(n, block).mean(axis=1)
    rate = succ[: n * block].reshape(n, block).mean(axis=1)
    files = []
    for suffix, y, ylabel, title, xs in (
        ("reward", mean_ret, f"mean reward per {block} episodes", "Fig. 6 — training reward", x),
        ("success", 100 * rate, f"success rate per {block} episodes (%)", "Fig. 7 — success rate", x),
        ("cumulative", np.cumsum(succ), "cumulative successes", "Fig. 8 — cumulative success", np.arange(1, len(succ) + 1)),
    ):
        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(xs, y, lw=1.5)
        ax.set_xlabel("episode")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        out = f"{prefix}-{suffix}.png"
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=110)
        plt.close(fig)
        files.append(out)
    return files


def run(args: argparse.Namespace) -> int:
    if args.block <= 0:
        raise UserError("--block must be > 0")
    path = Path(args.csv)
    ret, succ = read_episodes(path)
    prefix = args.out[:-4] if args.out and args.out.endswith(".png") else (args.out or str(path.with_suffix("")))
    files = plot_training(ret, succ, prefix, args.block)
    print("wrote " + ", ".join(files))
    return 0
