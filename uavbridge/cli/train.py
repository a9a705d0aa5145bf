"""`uavbridge train`: train the TD3-APF leader policy (progress bar, CSV, checkpoints)."""

from __future__ import annotations

import argparse
import math
import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

from uavbridge.errors import UserError
from uavbridge.observation import LAYOUTS, get_layout

from policies.reward import RewardConfig
from policies.td3 import TD3Config
from policies.train import TrainConfig, command_line, train


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/train", help="output folder (default runs/train)")
    p.add_argument("--layout", default="ext/1", help="observation layout: " + ", ".join(LAYOUTS) + " (default ext/1)")
    p.add_argument("--steps", type=int, default=1_200_000, help="env steps (Table III: 1,500 x 800)")
    p.add_argument("--time-limit-min", type=float, default=60.0, help="stop after this many minutes (default 60)")
    p.add_argument("--envs", type=int, default=32, help="environments stepped as one batch (default 32)")
    p.add_argument("--steps-per-update", type=int, default=4, help="env steps per gradient step (default 4)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--gamma", type=float, default=0.95)
    p.add_argument("--lr", type=float, default=1e-3, help="actor and critic learning rate (Table III 1e-3..3e-3)")
    p.add_argument("--warmup", type=int, default=5000)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--replay", type=int, default=200_000)
    p.add_argument("--expl-noise", type=float, default=0.1)
    p.add_argument("--eval-every", type=int, default=100_000, help="env steps between selection-set evaluations")
    p.add_argument("--selection-count", type=int, default=96, help="held-out scenarios flown at each evaluation")
    p.add_argument("--reward", action="append", default=[], metavar="NAME=VALUE",
                   help="override a RewardConfig constant (policies/reward.py), repeatable")
    p.add_argument("--resume", action="store_true", help="continue from OUT/ckpt.pt")
    p.add_argument("--ship", metavar="FILE", help="copy the best policy (.pt + .json) here at the end")
    p.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    try:
        layout = get_layout(args.layout).version
    except KeyError as exc:
        raise UserError(str(exc.args[0])) from None
    if args.device == "cuda":
        import torch
        if not torch.cuda.is_available():
            raise UserError("--device cuda: no CUDA device available")
    for name in ("steps", "envs", "steps_per_update", "hidden", "batch_size", "replay"):
        if getattr(args, name) <= 0:
            raise UserError(f"--{name.replace('_', '-')} must be > 0")
    for name, lo, hi in (("lr", 0.0, 1.0), ("expl_noise", -1e-12, 10.0), ("time_limit_min", 0.0, 1e6)):
        v = getattr(args, name, None)
        if v is not None and not (lo < v <= hi):  # NaN fails every comparison
            raise UserError(f"--{name.replace('_', '-')} must be in ({lo:g}, {hi:g}], got {v}")
    try:
        td3 = replace(TD3Config(), gamma=args.gamma, actor_lr=args.lr, critic_lr=args.lr, warmup_steps=args.warmup,
                      batch_size=args.batch_size, replay_size=args.replay, hidden=args.hidden,
                      exploration_noise=args.expl_noise)
        rkw = {}
        for item in args.reward:
            name, _, value = item.partition("=")
            if name not in RewardConfig.__dataclass_fields__ or not value:
                raise UserError(f"--reward {item!r}: expected NAME=VALUE with NAME one of {', '.join(RewardConfig.__dataclass_fields__)}")
            try:
                rkw[name] = type(getattr(RewardConfig(), name))(float(value))
            except ValueError:
                raise UserError(f"--reward {item!r}: {value!r} is not a number") from None
            if not math.isfinite(float(value)):
                raise UserError(f"--reward {item!r}: must be finite")
        tc = TrainConfig(reward=RewardConfig(**rkw), layout=layout, n_envs=args.envs, total_env_steps=args.steps,
                         time_limit_s=args.time_limit_min * 60.0, env_steps_per_update=args.steps_per_update,
                         seed=args.seed, device=args.device, eval_every=args.eval_every,
                         checkpoint_every=args.eval_every, selection_count=args.selection_count, td3=td3)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    bar = tqdm(total=args.steps, unit="step", file=sys.stderr, disable=args.no_progress, smoothing=0.05)

    def progress(n: int, stats: dict) -> None:
        bar.update(n)
        bar.set_postfix(ep=stats["episode"], ret=f"{stats['mean_return']:.1f}", succ50=f"{stats['success50']:.0%}",
                        sps=f"{stats['env_steps_s']:.0f}", refresh=False)

    summary = train(tc, args.out, resume=args.resume, command=command_line(), progress=progress)
    bar.close()
    print(json.dumps({k: v for k, v in summary.items()}, default=str))
    if args.ship:
        best = Path(args.out) / "best.pt"
        src = best if best.is_file() else Path(args.out) / "policy.pt"
        dst = Path(args.ship)
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)
        shutil.copyfile(src.with_suffix(".json"), dst.with_suffix(".json"))
        print(f"shipped {src} -> {dst}")
    return 0
