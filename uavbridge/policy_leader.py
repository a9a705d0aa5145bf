"""The TD3-APF leader as a :class:`~uavbridge.leader.LeaderController` (numpy only).

A policy is any ``gains_fn(obs (B, D) float32) -> (B, 4) [k_att, k_rep, cos θ, sin θ]``:
the torch actor in training/eval, a TorchScript or ONNX session on board. This class
keeps the observation memory (previous gains, stagnation windows, best distance) and
builds the observation with :func:`uavbridge.observation.build_observation` — the same
call the training environment makes — then applies the gains with ``field_force``.

The previous action fed back into s_meta is the physical gains returned by ``gains_fn``
(see uavbridge.observation's docstring): nothing needs inverting.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from uavbridge.config import Config
from uavbridge.leader import FieldOutput, LeaderContext, field_force
from uavbridge.observation import ObsMemory, build_observation, get_layout

GainsFn = Callable[[np.ndarray], np.ndarray]


class PolicyController:
    """Leader controller driven by a learned ``gains_fn``.

    ``arena_max_m`` ([X north, Y east] extent) is used when the context carries no
    ``arena_max_m`` attribute (the offline simulator's 600 x 600 m arenas by default).
    """

    def __init__(self, gains_fn: GainsFn, cfg: Config, layout_version: str,
                 arena_max_m: tuple[float, float] = (600.0, 600.0), name: str = "td3-apf"):
        self.gains_fn = gains_fn
        self.cfg = cfg
        self.layout = get_layout(layout_version)
        self.arena_max_m = np.asarray(arena_max_m, dtype=float)
        self.name = name
        self.memory = ObsMemory(cfg, 0)

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None:
        self.memory.reset(batch, rows)

    def observe(self, ctx: LeaderContext) -> np.ndarray:
        """Push this step into the memory and return the observation (B, D) float32."""
        b = ctx.state.shape[0]
        if self.memory.count.shape[0] != b:
            self.memory.reset(b)
        self.memory.push(ctx.pos_m, ctx.goal_m)
        arena = getattr(ctx, "arena_max_m", None)
        arena = self.arena_max_m if arena is None else arena
        return build_observation(self.layout.version, ctx.state, ctx.goal_m, ctx.rel_m, ctx.mask,
                                 self.memory.prev_gains, arena, self.cfg, self.memory)

    def act(self, ctx: LeaderContext) -> FieldOutput:
        obs = self.observe(ctx)
        gains = np.asarray(self.gains_fn(obs), dtype=float).reshape(obs.shape[0], 4)
        self.memory.record_gains(gains)
        theta = np.arctan2(gains[:, 3], gains[:, 2])
        return field_force(ctx, gains[:, 0], gains[:, 1], theta, self.cfg.apf)


__all__ = ["PolicyController", "GainsFn"]
