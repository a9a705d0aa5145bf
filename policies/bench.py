"""`uavbridge bench train`: env-steps/s of the vectorised env and gradient-steps/s of TD3.

Figures, not a timed test. The baseline is one env stepped alone (B = 1) in the same run;
the batched env's ratio to it is printed.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from uavbridge.scenario import generate

from policies.env import VecLeaderEnv, list_sampler
from policies.td3 import TD3, ReplayBuffer, TD3Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--envs", type=int, default=32)
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--seconds", type=float, default=3.0, help="time per measurement (default 3)")
    p.add_argument("--layout", default="ext/1")


def _rate(fn, seconds: float) -> float:
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        n += fn()
    return n / (time.perf_counter() - t0)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    scs = generate("train", 64, 1)
    rates = {}
    for b in (1, args.envs):
        env = VecLeaderEnv(list_sampler(scs), b, layout=args.layout, max_obstacles=max(len(s.obstacles) for s in scs))
        env.reset(seed=0)
        zero = np.zeros((b, 4), np.float32)
        rates[b] = _rate(lambda: (env.step(zero), b)[1], args.seconds)
        print(f"env B={b:3d}: {rates[b]:9.0f} env-steps/s")
    print(f"batched / single: {rates[args.envs] / rates[1]:.1f}x")
    d = env.obs_dim
    agent = TD3(d, TD3Config(hidden=args.hidden))
    buf = ReplayBuffer(20_000, d)
    rng = np.random.default_rng(0)
    buf.add(rng.standard_normal((20_000, d)).astype(np.float32), rng.uniform(-1, 1, (20_000, 4)).astype(np.float32),
            rng.standard_normal(20_000).astype(np.float32), rng.standard_normal((20_000, d)).astype(np.float32),
            np.zeros(20_000, np.float32))
    g = _rate(lambda: (agent.update(buf.sample(agent.rng, agent.cfg.batch_size)), 1)[1], args.seconds)
    print(f"TD3 hidden={args.hidden} batch={agent.cfg.batch_size}: {g:9.0f} gradient-steps/s (1 thread)")
    print(f"env steps per gradient step at balance: {rates[args.envs] / g:.1f}")
    return 0
