"""TD3-APF training loop: vectorised env, TD3 updates, CSV log, checkpoints, best-policy selection.

Reads top to bottom: build the scenario pool → env → agent; loop {act, step, store,
update}; every ``eval_every`` env steps fly a held-out selection set (generated with
seeds no other set uses — never the validation set) through the offline simulator with
the real :class:`~uavbridge.policy_leader.PolicyController` and keep the best actor.
"""

from __future__ import annotations

import csv
import logging
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from uavbridge.config import DEFAULT, Config
from uavbridge.evaluation import evaluate
from uavbridge.models.metrics import OUTCOME_NAMES, SUCCESS
from uavbridge.observation import get_layout
from uavbridge.scenario import Scenario, generate

from policies.checkpoint import save_policy
from policies.controller import controller_from_policy
from policies.env import VecLeaderEnv
from policies.make_scenarios import dynamic, local_minima
from policies.reward import RewardConfig
from policies.td3 import TD3, ReplayBuffer, TD3Config

log = logging.getLogger(__name__)

#: seeds of the held-out selection set (never the validation set's generator + seed 0)
SELECTION_SEED = 7777


@dataclass(frozen=True)
class TrainConfig:
    layout: str = "ext/1"
    n_envs: int = 32
    total_env_steps: int = 1_200_000  # Table III: 1,500 episodes x 800 steps
    time_limit_s: float = 3600.0  # stop (and save) after this much wall time
    env_steps_per_update: int = 4  # one gradient step per this many env steps
    seed: int = 1
    device: str = "cpu"
    eval_every: int = 100_000
    checkpoint_every: int = 100_000
    pool_train: int = 1200  # generated "train" scenarios (seeds = seed + 1000)
    pool_local_minima: int = 300  # local-minimum generator (seed + 100)
    pool_dynamic: int = 300  # dynamic generator (seed + 100)
    selection_count: int = 96
    td3: TD3Config = field(default_factory=TD3Config)
    reward: RewardConfig = field(default_factory=RewardConfig)

    def __post_init__(self) -> None:
        if self.n_envs <= 0 or self.total_env_steps <= 0 or self.env_steps_per_update <= 0:
            raise ValueError("n_envs, total_env_steps and env_steps_per_update must be > 0")


def scenario_pool(tc: TrainConfig) -> tuple[list[Scenario], list[float]]:
    """Training scenarios and their sampling weights (train 60 %, local minima 20 %, dynamic 20 %)."""
    pools = [(generate("train", tc.pool_train, tc.seed + 1000), 0.6),
             (local_minima(tc.pool_local_minima, tc.seed + 100), 0.2),
             (dynamic(tc.pool_dynamic, tc.seed + 100), 0.2)]
    pools = [(p, w) for p, w in pools if p]
    scs, weights = [], []
    for p, w in pools:
        scs += p
        weights += [w / len(p)] * len(p)
    wsum = sum(weights)
    return scs, [w / wsum for w in weights]


def selection_set(count: int) -> list[Scenario]:
    k = max(count // 4, 1)
    return (generate("train", count - 2 * k, SELECTION_SEED) + local_minima(k, SELECTION_SEED)
            + dynamic(k, SELECTION_SEED))


def code_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).resolve().parent)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _metadata(tc: TrainConfig, cfg: Config, env_steps: int, wall_s: float, command: str, extra: dict) -> dict:
    lay = get_layout(tc.layout)
    a = cfg.apf
    return {"obs_layout_version": lay.version, "obs_layout_hash": lay.hash,
            "action_ranges": {"k_att": [a.k_att_min, a.k_att_max], "k_rep": [a.k_rep_min, a.k_rep_max],
                              "theta": "atan2(a4, 1 + a3) in [-pi/2, pi/2]"},
            "seed": tc.seed, "env_steps": int(env_steps), "train_wall_s": round(wall_s, 1),
            "code_commit": code_commit(), "command": command,
            "train_config": {k: v for k, v in asdict(tc).items() if k not in ("td3", "reward")},
            "td3": asdict(tc.td3), "reward": asdict(tc.reward), **extra}


def evaluate_actor(actor: torch.nn.Module, layout: str, scenarios: list[Scenario], cfg: Config) -> dict:
    ctl = controller_from_policy(actor, layout, cfg)
    return evaluate(scenarios, ctl, cfg, batch=256)


def train(tc: TrainConfig, out_dir: str | Path, cfg: Config = DEFAULT, resume: bool = False, command: str = "",
          progress: Callable[[int, dict], None] | None = None) -> dict:
    """Train; writes out_dir/{episodes.csv, ckpt.pt, policy.pt, best.pt}. Returns a summary."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(1)
    np.random.seed(tc.seed)
    lay = get_layout(tc.layout)
    scs, weights = scenario_pool(tc)
    cum = np.cumsum(weights)
    m_max = max(len(s.obstacles) for s in scs)

    def sampler(rng: np.random.Generator) -> Scenario:
        return scs[min(int(np.searchsorted(cum, rng.random())), len(scs) - 1)]

    env = VecLeaderEnv(sampler, tc.n_envs, cfg, lay.version, tc.reward, seed=tc.seed, max_obstacles=m_max)
    a = cfg.apf
    agent = TD3(lay.dim, tc.td3, seed=tc.seed, device=tc.device,
                k_att_range=(a.k_att_min, a.k_att_max), k_rep_range=(a.k_rep_min, a.k_rep_max))
    buf = ReplayBuffer(tc.td3.replay_size, lay.dim)
    sel = selection_set(tc.selection_count)
    env_steps, episodes, wall0 = 0, 0, 0.0
    best = {"success": -1.0}
    ckpt = out / "ckpt.pt"
    if resume and ckpt.is_file():
        blob = torch.load(ckpt, map_location="cpu", weights_only=False)
        agent.load_state_dict(blob["agent"])
        buf.load_state_dict(blob["replay"])
        env_steps, episodes, wall0, best = blob["env_steps"], blob["episodes"], blob["wall_s"], blob["best"]
        env.rng.bit_generator.state = blob["env_rng"]
        log.info("resumed from %s at %d env steps", ckpt, env_steps)
    csv_path = out / "episodes.csv"
    new_csv = not (resume and csv_path.is_file())
    fcsv = csv_path.open("w" if new_csv else "a", newline="")
    writer = csv.writer(fcsv)
    if new_csv:
        writer.writerow(["episode", "env_steps", "return", "length", "outcome", "success", "scenario", "wall_s"])
    obs = env.reset()
    ep_ret = np.zeros(tc.n_envs)
    ep_len = np.zeros(tc.n_envs, int)
    recent_ret: list[float] = []
    recent_succ: list[int] = []
    t0 = time.perf_counter()
    next_eval = (env_steps // tc.eval_every + 1) * tc.eval_every
    next_ckpt = (env_steps // tc.checkpoint_every + 1) * tc.checkpoint_every
    grad_steps = 0
    update_debt = 0.0
    start_steps = env_steps

    def wall() -> float:
        return wall0 + time.perf_counter() - t0

    def save_ckpt() -> None:
        torch.save({"agent": agent.state_dict(), "replay": buf.state_dict(), "env_steps": env_steps,
                    "episodes": episodes, "wall_s": wall(), "best": best, "env_rng": env.rng.bit_generator.state,
                    "train_config": asdict(tc)}, out / "ckpt.pt.tmp")
        (out / "ckpt.pt.tmp").replace(ckpt)
        save_policy(out / "policy.pt", agent.actor, _metadata(tc, cfg, env_steps, wall(), command, {}))

    def run_eval() -> None:
        nonlocal best
        summ = evaluate_actor(agent.actor, lay.version, sel, cfg)
        score = summ["success"] - 0.5 * summ["collision"]
        log.info("selection set at %d env steps: success %.1f%% collision %.1f%% oob %.1f%% timeout %.1f%%",
                 env_steps, 100 * summ["success"], 100 * summ["collision"], 100 * summ["out_of_bounds"], 100 * summ["timeout"])
        with (out / "selection.csv").open("a") as f:
            f.write(f"{env_steps},{summ['success']:.4f},{summ['collision']:.4f},{summ['out_of_bounds']:.4f},"
                    f"{summ['timeout']:.4f},{wall():.1f}\n")
        if score > best.get("score", -1e9):
            best = {"score": score, "success": summ["success"], "collision": summ["collision"], "env_steps": env_steps}
            save_policy(out / "best.pt", agent.actor, _metadata(tc, cfg, env_steps, wall(), command,
                                                                {"selection": {k: summ[k] for k in ("success", "collision", "out_of_bounds", "timeout")}}))

    try:
        while env_steps < tc.total_env_steps and wall() < tc.time_limit_s:
            if env_steps < tc.td3.warmup_steps:
                act = env.rng.uniform(-1.0, 1.0, (tc.n_envs, 4)).astype(np.float32)
            else:
                act = agent.act(obs, tc.td3.exploration_noise)
            nobs, rew, term, trunc, info = env.step(act)
            buf.add(obs, act, rew, info["final_obs"], term.astype(np.float32))
            ep_ret += rew
            ep_len += 1
            env_steps += tc.n_envs
            for r in np.flatnonzero(term | trunc):
                o = int(info["outcome"][r])
                episodes += 1
                writer.writerow([episodes, env_steps, f"{ep_ret[r]:.3f}", int(ep_len[r]), OUTCOME_NAMES[o], int(o == SUCCESS),
                                 info["names"][r], f"{wall():.1f}"])
                recent_ret = (recent_ret + [float(ep_ret[r])])[-50:]
                recent_succ = (recent_succ + [int(o == SUCCESS)])[-50:]
                ep_ret[r], ep_len[r] = 0.0, 0
            obs = nobs
            if len(buf) >= max(tc.td3.batch_size, tc.td3.warmup_steps):
                update_debt += tc.n_envs / tc.env_steps_per_update
                while update_debt >= 1.0:
                    agent.update(buf.sample(agent.rng, tc.td3.batch_size))
                    grad_steps += 1
                    update_debt -= 1.0
            if progress is not None:
                el = max(time.perf_counter() - t0, 1e-9)
                progress(tc.n_envs, {"episode": episodes, "mean_return": float(np.mean(recent_ret)) if recent_ret else 0.0,
                                     "success50": float(np.mean(recent_succ)) if recent_succ else 0.0,
                                     "env_steps_s": (env_steps - start_steps) / el})
            if env_steps >= next_eval:
                fcsv.flush()
                run_eval()
                next_eval += tc.eval_every
            if env_steps >= next_ckpt:
                save_ckpt()
                next_ckpt += tc.checkpoint_every
    finally:
        fcsv.close()
    if env_steps >= tc.td3.warmup_steps:
        run_eval()
    save_ckpt()
    el = time.perf_counter() - t0
    return {"env_steps": env_steps, "episodes": episodes, "grad_steps": grad_steps, "wall_s": wall(),
            "env_steps_s": (env_steps - start_steps) / max(el, 1e-9), "grad_steps_s": grad_steps / max(el, 1e-9), "best": best, "out": str(out)}


def command_line() -> str:
    return "uavbridge " + " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("uavbridge") else " ".join(sys.argv)


__all__ = ["TrainConfig", "train", "scenario_pool", "selection_set", "evaluate_actor"]
