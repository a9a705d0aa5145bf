"""Second-order consensus for followers, eqs 17-21, plus their own safety terms.

The edge form used everywhere (offline batch and on board one follower):

    u_i = −Σ_j w_ij [k_p (p_i − p_j − (δ_i − δ_j)) + k_v (v_i − v_j)]          (eq 21)

where j runs over the follower's neighbours; the leader is a neighbour with w = d_i and
δ_leader = 0 (eq 18), followers with w = a_ij and δ_ij = δ_i0 − δ_j0 (eq 20).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uavbridge.config import ConsensusConfig, KinematicsConfig
from uavbridge.models.apf import clip_norm, repulsive_magnitude


@dataclass(frozen=True)
class Topology:
    """Dense neighbour tables for N vehicles (0-based rows = UAV id − 1).

    nbr (N, J) int neighbour rows (padding: self), weight (N, J) (0 for padding),
    offsets_m (N, 2) δ_i0, leader (row index), edges (E, 2) rows for eq 32.
    """

    nbr: np.ndarray
    weight: np.ndarray
    offsets_m: np.ndarray
    leader: int
    edges: np.ndarray

    @classmethod
    def from_config(cls, cc: ConsensusConfig) -> "Topology":
        n = cc.n_uav
        lists: list[list[tuple[int, float]]] = [[] for _ in range(n)]
        lead = cc.leader_id - 1
        for i in cc.observes_leader:
            lists[i - 1].append((lead, 1.0))
        for i, j in cc.follower_edges:
            lists[i - 1].append((j - 1, 1.0))
            lists[j - 1].append((i - 1, 1.0))
        width = max(1, max(len(x) for x in lists))
        nbr = np.tile(np.arange(n)[:, None], (1, width))
        weight = np.zeros((n, width))
        for i, row in enumerate(lists):
            for k, (j, w) in enumerate(row):
                nbr[i, k], weight[i, k] = j, w
        edges = np.array([(a - 1, b - 1) for a, b in cc.edges()], dtype=int).reshape(-1, 2)
        return cls(nbr=nbr, weight=weight, offsets_m=np.asarray(cc.offsets_ned_m, float), leader=lead, edges=edges)

    def neighbours_of(self, row: int) -> list[tuple[int, float]]:
        """(neighbour row, weight) pairs of one vehicle."""
        return [(int(j), float(w)) for j, w in zip(self.nbr[row], self.weight[row]) if w > 0]


def consensus_accel(
    p_i: np.ndarray, v_i: np.ndarray, off_i: np.ndarray,
    p_j: np.ndarray, v_j: np.ndarray, off_j: np.ndarray, w_ij: np.ndarray,
    k_p: float, k_v: float,
) -> np.ndarray:
    """eq 21 for followers: self (..., 2), neighbours (..., J, 2), weights (..., J)."""
    e_p = (p_i[..., None, :] - p_j) - (off_i[..., None, :] - off_j)
    e_v = v_i[..., None, :] - v_j
    return -np.sum(w_ij[..., None] * (k_p * e_p + k_v * e_v), axis=-2)


def swarm_consensus(pos_m: np.ndarray, vel_m_s: np.ndarray, topo: Topology, cc: ConsensusConfig) -> np.ndarray:
    """eq 21 for all rows at once: pos/vel (..., N, 2) -> u (..., N, 2); leader row is 0."""
    p_j = pos_m[..., topo.nbr, :]  # (..., N, J, 2)
    v_j = vel_m_s[..., topo.nbr, :]
    off_j = topo.offsets_m[topo.nbr]
    u = consensus_accel(pos_m, vel_m_s, topo.offsets_m, p_j, v_j, off_j, topo.weight, cc.k_p, cc.k_v)
    u[..., topo.leader, :] = 0.0
    return u


def obstacle_accel(rel_m: np.ndarray, mask: np.ndarray, cc: ConsensusConfig) -> np.ndarray:
    """A follower's own eq-19 repulsion from its perceived points, as m/s^2 (..., 2)."""
    rho = np.linalg.norm(rel_m, axis=-1)
    safe = np.where(rho > 1e-9, rho, 1.0)
    mag = repulsive_magnitude(rho, cc.k_rep_follower, cc.rho0_follower_m, 0.02)
    mag = np.where(mask & (rho > 1e-9), mag, 0.0)
    return np.sum(mag[..., None] * (-rel_m / safe[..., None]), axis=-2)


def separation_accel(p_i: np.ndarray, p_others: np.ndarray, mask: np.ndarray, cc: ConsensusConfig, kin: KinematicsConfig) -> np.ndarray:
    """Inter-vehicle separation in eq-19 form on disc-to-disc distance: (..., 2)."""
    rel = p_others - p_i[..., None, :]
    dist = np.linalg.norm(rel, axis=-1)
    gap = dist - 2.0 * kin.vehicle_radius_m
    safe = np.where(dist > 1e-9, dist, 1.0)
    mag = repulsive_magnitude(np.maximum(gap, 0.0), cc.k_sep, cc.separation_range_m, 0.05)
    mag = np.where(mask & (dist > 1e-9), mag, 0.0)
    return np.sum(mag[..., None] * (-rel / safe[..., None]), axis=-2)


def follower_accel(
    consensus: np.ndarray, obstacle: np.ndarray, separation: np.ndarray, cc: ConsensusConfig
) -> np.ndarray:
    """eq 17: u = F_nav + F_form (consensus) + F_avd (+ separation), norm-limited to u_max."""
    return clip_norm(consensus + obstacle + separation, cc.u_max_m_s2)


def accel_to_velocity(vel_m_s: np.ndarray, u: np.ndarray, kin: KinematicsConfig) -> np.ndarray:
    """Second-order model's next velocity v + u·Δt, capped at v_max (the unicycle's target)."""
    return clip_norm(vel_m_s + u * kin.dt_s, kin.v_max_m_s)
