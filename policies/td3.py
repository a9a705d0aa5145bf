"""TD3 (Fujimoto et al. 2018) for the leader policy: twin critics, target-policy smoothing
with clipped noise, delayed actor updates, soft target updates. Defaults from Table III.

The networks live in policies.networks; this module holds the update and the replay
buffer only. Nothing here is imported by loaders or exporters.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F

from policies.networks import Critic, LeaderPolicy


@dataclass(frozen=True)
class TD3Config:
    """Table III defaults."""

    replay_size: int = 200_000  # Table III: experience replay size
    batch_size: int = 128  # Table III: batch size
    actor_lr: float = 1e-3  # Table III: learning rates 1e-3 .. 3e-3
    critic_lr: float = 1e-3
    tau: float = 0.01  # Table III: soft update coefficient
    gamma: float = 0.95  # Table III: discount factor
    warmup_steps: int = 5_000  # Table III: random-action warm-up
    policy_noise: float = 0.1  # Table III: target policy smoothing noise σ
    noise_clip: float = 0.25  # CHOICE: clip of the smoothing noise
    exploration_noise: float = 0.1  # CHOICE: Gaussian exploration noise σ
    policy_delay: int = 2  # TD3: actor/target update every 2 critic updates
    hidden: int = 256

    def __post_init__(self) -> None:
        if not (0 < self.tau <= 1 and 0 < self.gamma < 1):
            raise ValueError("need 0 < tau <= 1 and 0 < gamma < 1")
        if self.batch_size <= 0 or self.replay_size < self.batch_size or self.policy_delay < 1:
            raise ValueError("bad batch/replay/policy_delay")


def soft_update(target: torch.nn.Module, source: torch.nn.Module, tau: float) -> None:
    """θ' ← τ θ + (1 − τ) θ' (parameters only; buffers are copied)."""
    with torch.no_grad():
        for tp, sp in zip(target.parameters(), source.parameters()):
            tp.mul_(1.0 - tau).add_(sp, alpha=tau)
        for tb, sb in zip(target.buffers(), source.buffers()):
            tb.copy_(sb)


class ReplayBuffer:
    """Ring buffer of (s, a, r, s', done) as float32 numpy arrays."""

    def __init__(self, size: int, obs_dim: int, act_dim: int = 4):
        self.size = size
        self.obs = np.zeros((size, obs_dim), np.float32)
        self.act = np.zeros((size, act_dim), np.float32)
        self.rew = np.zeros(size, np.float32)
        self.next_obs = np.zeros((size, obs_dim), np.float32)
        self.done = np.zeros(size, np.float32)
        self.ptr = 0
        self.full = False

    def __len__(self) -> int:
        return self.size if self.full else self.ptr

    def add(self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray, done: np.ndarray) -> None:
        n = obs.shape[0]
        idx = (self.ptr + np.arange(n)) % self.size
        self.obs[idx], self.act[idx], self.rew[idx] = obs, act, rew
        self.next_obs[idx], self.done[idx] = next_obs, done
        if self.ptr + n >= self.size:
            self.full = True
        self.ptr = int((self.ptr + n) % self.size)

    def sample(self, rng: np.random.Generator, batch: int) -> tuple[np.ndarray, ...]:
        idx = rng.integers(0, len(self), batch)
        return self.obs[idx], self.act[idx], self.rew[idx], self.next_obs[idx], self.done[idx]

    def state_dict(self) -> dict:
        n = len(self)
        return {"obs": self.obs[:n].copy(), "act": self.act[:n].copy(), "rew": self.rew[:n].copy(),
                "next_obs": self.next_obs[:n].copy(), "done": self.done[:n].copy(), "ptr": self.ptr, "full": self.full}

    def load_state_dict(self, d: dict) -> None:
        n = len(d["rew"])
        self.obs[:n], self.act[:n], self.rew[:n] = d["obs"], d["act"], d["rew"]
        self.next_obs[:n], self.done[:n] = d["next_obs"], d["done"]
        self.ptr, self.full = int(d["ptr"]), bool(d["full"])


class TD3:
    def __init__(self, obs_dim: int, cfg: TD3Config, seed: int = 0, device: str = "cpu",
                 k_att_range: tuple[float, float] = (0.3, 1.5), k_rep_range: tuple[float, float] = (50.0, 300.0)):
        self.cfg = cfg
        self.device = torch.device(device)
        torch.manual_seed(seed)
        self.rng = np.random.default_rng(seed)
        self.actor = LeaderPolicy(obs_dim, 4, cfg.hidden, k_att_range, k_rep_range).to(self.device)
        self.critic1 = Critic(obs_dim, 4, cfg.hidden).to(self.device)
        self.critic2 = Critic(obs_dim, 4, cfg.hidden).to(self.device)
        self.actor_t = copy.deepcopy(self.actor)
        self.critic1_t = copy.deepcopy(self.critic1)
        self.critic2_t = copy.deepcopy(self.critic2)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(list(self.critic1.parameters()) + list(self.critic2.parameters()), lr=cfg.critic_lr)
        self.updates = 0

    def act(self, obs: np.ndarray, noise: float = 0.0) -> np.ndarray:
        with torch.no_grad():
            a = self.actor(torch.as_tensor(obs, dtype=torch.float32, device=self.device)).cpu().numpy()
        if noise > 0:
            a = a + self.rng.normal(0.0, noise, a.shape)
        return np.clip(a, -1.0, 1.0).astype(np.float32)

    def update(self, batch: tuple[np.ndarray, ...]) -> dict[str, float]:
        cfg = self.cfg
        o, a, r, o2, d = (torch.as_tensor(x, device=self.device) for x in batch)
        with torch.no_grad():
            noise = (torch.randn_like(a) * cfg.policy_noise).clamp(-cfg.noise_clip, cfg.noise_clip)
            a2 = (self.actor_t(o2) + noise).clamp(-1.0, 1.0)
            q_t = torch.min(self.critic1_t(o2, a2), self.critic2_t(o2, a2)).squeeze(1)
            y = r + cfg.gamma * (1.0 - d) * q_t
        q1 = self.critic1(o, a).squeeze(1)
        q2 = self.critic2(o, a).squeeze(1)
        critic_loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.updates += 1
        out = {"critic_loss": critic_loss.item(), "q": q1.detach().mean().item()}
        if self.updates % cfg.policy_delay == 0:
            actor_loss = -self.critic1(o, self.actor(o)).mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            soft_update(self.actor_t, self.actor, cfg.tau)
            soft_update(self.critic1_t, self.critic1, cfg.tau)
            soft_update(self.critic2_t, self.critic2, cfg.tau)
            out["actor_loss"] = actor_loss.item()
        return out

    def state_dict(self) -> dict:
        mods = ("actor", "critic1", "critic2", "actor_t", "critic1_t", "critic2_t", "actor_opt", "critic_opt")
        return {"cfg": asdict(self.cfg), "updates": self.updates, "rng": self.rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(), **{m: getattr(self, m).state_dict() for m in mods}}

    def load_state_dict(self, d: dict) -> None:
        for m in ("actor", "critic1", "critic2", "actor_t", "critic1_t", "critic2_t", "actor_opt", "critic_opt"):
            getattr(self, m).load_state_dict(d[m])
        self.updates = int(d["updates"])
        self.rng.bit_generator.state = d["rng"]
        torch.set_rng_state(d["torch_rng"])


__all__ = ["TD3", "TD3Config", "ReplayBuffer", "soft_update"]
