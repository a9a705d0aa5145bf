"""Batched evaluation of a leader controller over many scenarios (no I/O)."""

from __future__ import annotations

from typing import Callable

import numpy as np

from uavbridge.config import Config
from uavbridge.leader import LeaderController
from uavbridge.scenario import Scenario
from uavbridge.sim import EpisodeResults, run_episodes, summarize


def _topology_key(sc: Scenario, cfg: Config) -> tuple:
    c = sc.consensus(cfg.consensus)
    return (c.n_uav, c.leader_id, c.observes_leader, c.follower_edges)  # offsets may differ per row


def evaluate_results(scenarios: list[Scenario], controller: LeaderController, cfg: Config, formation: bool = False,
                     batch: int = 256, progress: Callable[[int], None] | None = None) -> EpisodeResults:
    """Fly all scenarios in batches (grouped by formation topology); results in input order."""
    groups: dict[tuple, list[int]] = {}
    for i, sc in enumerate(scenarios):
        groups.setdefault(_topology_key(sc, cfg) if formation else (), []).append(i)
    n = len(scenarios)
    outcome, steps, clear = np.zeros(n, int), np.zeros(n, int), np.zeros(n)
    fin, mx, ivc, fcol = np.zeros(n), np.zeros(n), np.zeros(n, int), np.zeros(n, int)
    for idx in groups.values():
        for k in range(0, len(idx), batch):
            part = idx[k:k + batch]
            done = [0]

            def tick(m: int, done: list[int] = done) -> None:
                if progress is not None and m > done[0]:
                    progress(m - done[0])
                    done[0] = m

            r = run_episodes([scenarios[i] for i in part], controller, cfg, formation=formation, progress=tick)
            outcome[part], steps[part], clear[part] = r.outcome, r.steps, r.min_clearance_m
            if formation:
                fin[part], mx[part] = r.final_rmse_m, r.max_rmse_m
                ivc[part], fcol[part] = r.inter_vehicle_collisions, r.follower_collisions
    res = EpisodeResults([sc.name for sc in scenarios], outcome, steps, clear)
    if formation:
        res.final_rmse_m, res.max_rmse_m, res.inter_vehicle_collisions, res.follower_collisions = fin, mx, ivc, fcol
    return res


def evaluate(scenarios: list[Scenario], controller: LeaderController, cfg: Config, formation: bool = False,
             batch: int = 256, progress: Callable[[int], None] | None = None) -> dict:
    """The summary dict of :func:`uavbridge.sim.summarize` for all scenarios."""
    return summarize(evaluate_results(scenarios, controller, cfg, formation, batch, progress))
