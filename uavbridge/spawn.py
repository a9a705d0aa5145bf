"""Formations of any size spawned in free space (CHOICE, docs/models.md "Spawning").

A scenario without explicit ``formation.starts`` spawns its followers at start + 1.5·δ_i0
(:meth:`Scenario.formation_starts`). A slot there may land on an obstacle, too near one,
outside the arena or on another vehicle (a 48-UAV wedge is ~130 m deep); such a slot is
moved to the nearest free point of a 1 m grid around it, and the scenario gets the result
as its explicit starts, so the offline simulator and the SITL spawn the same swarm. A
scenario that lists its own starts is flown as written, or refused (one line) when two of
them overlap; a start inside an obstacle is refused when the file is loaded.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from uavbridge.config import Config
from uavbridge.models.world import surface_distance
from uavbridge.scenario import Scenario, ScenarioError

#: radius (m) of the search for a free slot around a blocked one; grid step (m)
SEARCH_RADIUS_M = 150.0
SEARCH_STEP_M = 1.0


@dataclass(frozen=True)
class MovedSlot:
    """One follower start moved off an obstacle: UAV id, from, to (NED m)."""

    uav_id: int
    from_m: tuple[float, float]
    to_m: tuple[float, float]

    def text(self) -> str:
        return (f"UAV {self.uav_id} ({self.from_m[0]:.1f}, {self.from_m[1]:.1f}) -> "
                f"({self.to_m[0]:.1f}, {self.to_m[1]:.1f})")


def moved_line(name: str, moved: list[MovedSlot], most: int = 4) -> str:
    """The one line a command prints for a scenario whose start slots moved."""
    return (f"{name}: moved {len(moved)} start slot(s) to free space: " + ", ".join(m.text() for m in moved[:most])
            + (" ..." if len(moved) > most else ""))


def _search_grid() -> np.ndarray:
    """(P, 2) offsets of the search grid, nearest first (0 first)."""
    k = int(SEARCH_RADIUS_M / SEARCH_STEP_M)
    ax = np.arange(-k, k + 1) * SEARCH_STEP_M
    g = np.stack(np.meshgrid(ax, ax, indexing="ij"), axis=-1).reshape(-1, 2)
    r = np.linalg.norm(g, axis=-1)
    g = g[r <= SEARCH_RADIUS_M]
    r = r[r <= SEARCH_RADIUS_M]
    return g[np.lexsort((g[:, 1], g[:, 0], r))]


def check_explicit_starts(sc: Scenario, cfg: Config) -> None:
    """Refuse (one-line ScenarioError) explicit starts of two vehicles whose discs overlap."""
    f = sc.formation or {}
    if "starts" not in f:
        return
    cc = sc.consensus(cfg.consensus)
    pos = np.asarray(f["starts"], float).copy()
    pos[cc.leader_id - 1] = sc.start_m
    d = np.where(np.eye(len(pos), dtype=bool), np.inf, np.linalg.norm(pos[:, None] - pos[None], axis=-1))
    i, j = np.unravel_index(int(np.argmin(d)), d.shape)
    if d[i, j] <= 2.0 * cfg.kin.vehicle_radius_m:
        a, b = sorted((int(i), int(j)))
        raise ScenarioError(f"{sc.name}: formation.starts[{a}] and starts[{b}] are {d[i, j]:.2f} m apart: "
                            f"the vehicles would touch (discs of {cfg.kin.vehicle_radius_m:g} m)")


def free_starts(sc: Scenario, cfg: Config) -> tuple[Scenario, list[MovedSlot]]:
    """``sc`` with its formation's default starts moved into free space, and what moved.

    A follower slot is free when it lies inside the arena by ``spawn_clearance_m``, at least
    that far from every obstacle surface (their positions at step 0) and at least
    ``spawn_spacing_m`` (centre to centre) from every vehicle placed before it (the leader
    first, then UAV ids in order). Nothing moved: ``sc`` itself. Explicit starts: checked
    (:func:`check_explicit_starts`) and kept."""
    f = sc.formation or {}
    if "starts" in f:
        check_explicit_starts(sc, cfg)
        return sc, []
    cc = sc.consensus(cfg.consensus)
    if cc.n_uav <= 1:
        return sc, []
    sf = cfg.safety
    want = np.asarray(sc.formation_starts(cc), float).copy()
    lead = cc.leader_id - 1
    want[lead] = sc.start_m
    world = sc.world()
    lo = np.asarray(sc.arena_min_m, float) + sf.spawn_clearance_m
    hi = np.asarray(sc.arena_max_m, float) - sf.spawn_clearance_m
    placed = [want[lead]]
    out = want.copy()
    moved: list[MovedSlot] = []
    grid = None
    for i in [k for k in range(cc.n_uav) if k != lead]:
        p = want[i]
        if _free(p[None], world, np.asarray(placed), lo, hi, sf)[0]:
            placed.append(p)
            continue
        grid = _search_grid() if grid is None else grid
        cand = p + grid
        ok = _free(cand, world, np.asarray(placed), lo, hi, sf)
        if not ok.any():
            raise ScenarioError(f"{sc.name}: no free start within {SEARCH_RADIUS_M:g} m of UAV {i + 1}'s slot "
                                f"({p[0]:.1f}, {p[1]:.1f})")
        q = cand[int(np.argmax(ok))]
        out[i] = q
        placed.append(q)
        moved.append(MovedSlot(i + 1, (float(p[0]), float(p[1])), (float(q[0]), float(q[1]))))
    if not moved:
        return sc, []
    return replace(sc, formation={**f, "starts": [[float(x), float(y)] for x, y in out]}), moved


def _free(points: np.ndarray, world, placed: np.ndarray, lo: np.ndarray, hi: np.ndarray, sf) -> np.ndarray:
    """(P,) whether each point is a free spawn slot."""
    ok = np.all((points >= lo) & (points <= hi), axis=-1)
    if world.centers_m.shape[1]:
        d, _ = surface_distance(points[None], world)
        ok &= d[0].min(axis=-1) >= sf.spawn_clearance_m
    if placed.size:
        ok &= np.linalg.norm(points[:, None] - placed[None], axis=-1).min(axis=-1) >= sf.spawn_spacing_m
    return ok


__all__ = ["MovedSlot", "check_explicit_starts", "free_starts", "moved_line", "SEARCH_RADIUS_M"]
