"""Batched evaluation of a leader controller over many scenarios (no I/O)."""

from __future__ import annotations

from typing import Callable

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
    parts: list[tuple[list[int], EpisodeResults]] = []
    for idx in groups.values():
        for k in range(0, len(idx), batch):
            part = idx[k:k + batch]
            done = [0]

            def tick(m: int, done: list[int] = done) -> None:
                if progress is not None and m > done[0]:
                    progress(m - done[0])
                    done[0] = m

            parts.append((part, run_episodes([scenarios[i] for i in part], controller, cfg, formation=formation,
                                             progress=tick)))
    return EpisodeResults.gather([sc.name for sc in scenarios], parts)


def evaluate(scenarios: list[Scenario], controller: LeaderController, cfg: Config, formation: bool = False,
             batch: int = 256, progress: Callable[[int], None] | None = None) -> dict:
    """The summary dict of :func:`uavbridge.sim.summarize` for all scenarios."""
    return summarize(evaluate_results(scenarios, controller, cfg, formation, batch, progress))
