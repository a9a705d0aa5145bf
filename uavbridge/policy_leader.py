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
from uavbridge.leader import FieldOutput, LeaderContext, TrapEscape, field_force
from uavbridge.observation import ObsMemory, build_observation, get_layout

GainsFn = Callable[[np.ndarray], np.ndarray]


class PolicyController:
    """Leader controller driven by a learned ``gains_fn`` (None: the gains come from outside,
    as in the RL environment, which calls :meth:`observe` and :meth:`apply` itself).

    The one owner of the observation memory: every caller (offline simulator, RL
    environment, onboard agent) feeds it a :class:`LeaderContext` carrying the mission's
    arena bounds and max_steps, and the MAVLink view of the vehicle.
    """

    def __init__(self, gains_fn: GainsFn | None, cfg: Config, layout_version: str, name: str = "td3-apf"):
        self.gains_fn = gains_fn
        self.cfg = cfg
        self.layout = get_layout(layout_version)
        self.name = name
        self.memory = ObsMemory(cfg, 0)
        #: the batch's rows as :meth:`reset` numbered them, those :meth:`keep` kept: which
        #: rows an observation batch holds, for a ``gains_fn`` that treats rows apart
        self.row_ids = np.arange(0)
        #: the trap escape after the policy's field (None: off, ``LeaderConfig.trap_escape``)
        self.trap = TrapEscape(cfg) if cfg.leader.trap_escape else None

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None:
        self.memory.reset(batch, rows)
        if self.trap is not None:
            self.trap.reset(batch, rows)
        if rows is None or len(self.row_ids) != batch:
            self.row_ids = np.arange(batch)

    def keep(self, rows: np.ndarray) -> None:
        self.memory.keep(rows)
        if self.trap is not None:
            self.trap.keep(rows)
        self.row_ids = self.row_ids[rows]

    def observe(self, ctx: LeaderContext, rows: np.ndarray | None = None) -> np.ndarray:
        """Push this step into the memory (all rows, or only ``rows``) and return the
        observation of every row (B, D) float32."""
        b = ctx.state.shape[0]
        if self.memory.count.shape[0] != b:
            self.reset(b)
        self.memory.push(ctx.pos_m, ctx.goal_m, rows)
        return build_observation(self.layout.version, ctx.state, ctx.goal_m, ctx.rel_m, ctx.mask,
                                 self.memory.prev_gains, ctx.arena_min_m, ctx.arena_max_m, self.cfg, self.memory,
                                 ctx.max_steps)

    def apply(self, ctx: LeaderContext, gains: np.ndarray) -> FieldOutput:
        """Record this step's physical gains (B, 4) [k_att, k_rep, cos θ, sin θ] and return
        the field they give."""
        gains = np.asarray(gains, dtype=float).reshape(ctx.state.shape[0], 4)
        self.memory.record_gains(gains)
        theta = np.arctan2(gains[:, 3], gains[:, 2])
        fo = field_force(ctx, gains[:, 0], gains[:, 1], theta, self.cfg.apf)
        return fo if self.trap is None else self.trap.act(ctx, fo)

    def act(self, ctx: LeaderContext) -> FieldOutput:
        obs = self.observe(ctx)
        return self.apply(ctx, self.gains_fn(obs))


__all__ = ["PolicyController", "GainsFn"]
