"""TD3 networks. The actor carries its observation normalisation and the action →
physical-gain mapping (eqs 14-16) as buffers, so both travel with the weights.

``LeaderPolicy.forward(obs[B, D]) -> action[B, 4]`` in [-1, 1] (what TD3 trains);
``LeaderPolicy.gains(obs[B, D]) -> [B, 4] = (k_att, k_rep, cos θ, sin θ)`` in physical
units, with θ = atan2(ã4, 1 + ã3) (uavbridge.models.apf.deflection_angle).
"""

from __future__ import annotations

import torch
from torch import nn


def action_to_gains(action: torch.Tensor, k_att_range: torch.Tensor, k_rep_range: torch.Tensor) -> torch.Tensor:
    """eqs 15-16 linear maps plus the deflection of eq 14's (ã3, ã4): [B, 4] physical."""
    a = action.clamp(-1.0, 1.0)
    k_att = k_att_range[0] + (a[:, 0] + 1.0) * 0.5 * (k_att_range[1] - k_att_range[0])
    k_rep = k_rep_range[0] + (a[:, 1] + 1.0) * 0.5 * (k_rep_range[1] - k_rep_range[0])
    c = 1.0 + a[:, 2]
    s = a[:, 3]
    norm = torch.sqrt(c * c + s * s)
    corner = norm < 1e-12
    safe = torch.where(corner, torch.ones_like(norm), norm)
    cos_t = torch.where(corner, torch.ones_like(c), c / safe)
    sin_t = torch.where(corner, torch.zeros_like(s), s / safe)
    return torch.stack([k_att, k_rep, cos_t, sin_t], dim=1)


class LeaderPolicy(nn.Module):
    """Deterministic actor μ(s): MLP with tanh output, plus normalisation/mapping buffers."""

    def __init__(self, obs_dim: int, act_dim: int = 4, hidden: int = 256,
                 k_att_range: tuple[float, float] = (0.3, 1.5), k_rep_range: tuple[float, float] = (50.0, 300.0)):
        super().__init__()
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, act_dim), nn.Tanh(),
        )
        self.register_buffer("obs_mean", torch.zeros(obs_dim))
        self.register_buffer("obs_std", torch.ones(obs_dim))
        self.register_buffer("k_att_range", torch.tensor(k_att_range, dtype=torch.float32))
        self.register_buffer("k_rep_range", torch.tensor(k_rep_range, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net((obs - self.obs_mean) / self.obs_std)

    def gains(self, obs: torch.Tensor) -> torch.Tensor:
        return action_to_gains(self.forward(obs), self.k_att_range, self.k_rep_range)


class Critic(nn.Module):
    """Q(s, a): MLP on the concatenated (normalised) observation and action."""

    def __init__(self, obs_dim: int, act_dim: int = 4, hidden: int = 256):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim + act_dim, hidden), nn.ReLU(),
            nn.Linear(hidden, hidden), nn.ReLU(),
            nn.Linear(hidden, 1),
        )

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=1))
