"""The TD3-APF leader's observation: ONE builder, used by training and by the flying leader.

Pure numpy (runs on board; no torch). Two named layouts:

* ``paper21/1`` — the paper's 21-entry state s_t (eq 13): s_kin (4), s_nav (2), s_risk (5),
  s_force (4), s_meta (6). The paper's counts only reach 21 one way; the table below is
  the one reading used everywhere.
* ``ext/1`` — paper21 followed by memory and coarse perception summaries that the paper's
  state lacks (stagnation indicator, range sectors in the goal frame, arena-wall proximity,
  distance behind the best distance so far). Deep U-traps need them.

Positions in the tables (x, y, and the fences x = 0, x = X, ...) are relative to the
arena's origin (its south-west corner ``arena_min_m``): an arena [x0, x0 + X] x [y0, y0 + Y]
gives the numbers of [0, X] x [0, Y]. The table text is part of the layout hash, so it
keeps the origin-0 wording of the shipped policies.

Everything obstacle-related comes from the *perceived* points (``rel_m``/``mask`` from
:func:`uavbridge.models.sensor.perceive`), never from the world.

"prev_action" (s_meta) is the previous step's physical gains ``[k_att, k_rep, cos θ, sin θ]``
— what a :class:`~uavbridge.policy_leader.PolicyController` gets back from its ``gains_fn``.
CHOICE: the raw (ã3, ã4) are not recoverable from θ alone (only the direction of
(1 + ã3, ã4) is), so the observation uses the physical deflection vector (cos θ, sin θ)
instead of the raw action; training and flight therefore see the same numbers.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from uavbridge.config import Config
from uavbridge.models.apf import attractive, repulsive
from uavbridge.models.kinematics import wrap_pi
from uavbridge.models.sensor import nearest_obstacle

#: number of goal-frame range sectors in ext/1
N_SECTORS = 8
#: long memory window (steps) of ext/1's displacement entry
LONG_WINDOW = 100
#: distance scale (m) of ext/1's "behind best" entry
BEHIND_SCALE_M = 100.0


@dataclass(frozen=True)
class ObsEntry:
    index: int
    name: str
    meaning: str
    normalisation: str
    source: str


@dataclass(frozen=True)
class ObsLayout:
    version: str
    table: tuple[ObsEntry, ...]

    @property
    def dim(self) -> int:
        return len(self.table)

    def text(self) -> str:
        rows = [f"{e.index}\t{e.name}\t{e.meaning}\t{e.normalisation}\t{e.source}" for e in self.table]
        return self.version + "\n" + "\n".join(rows) + "\n"

    @property
    def hash(self) -> str:
        return hashlib.sha256(self.text().encode("utf-8")).hexdigest()

    def index(self, name: str) -> int:
        for e in self.table:
            if e.name == name:
                return e.index
        raise KeyError(name)


_P21 = [
    # s_kin (4)
    ("x_n", "leader north position", "2 x / X_arena - 1", "state[:, 0]"),
    ("y_n", "leader east position", "2 y / Y_arena - 1", "state[:, 1]"),
    ("psi_n", "heading ψ (clockwise from north)", "wrap_pi(ψ) / π", "state[:, 2]"),
    ("v_n", "speed", "v / v_max", "state[:, 3]"),
    # s_nav (2)
    ("goal_dist_n", "distance to goal", "|g - p| / arena diagonal", "goal_m - state[:, :2]"),
    ("goal_bearing_n", "goal bearing relative to heading", "wrap_pi(atan2(g - p) - ψ) / π", "goal_m, state"),
    # s_risk (5)
    ("obs_dx_n", "nearest perceived obstacle point, north offset", "Δx / R_sense (0 if none)", "sensor.nearest_obstacle(rel_m, mask)"),
    ("obs_dy_n", "nearest perceived obstacle point, east offset", "Δy / R_sense (0 if none)", "sensor.nearest_obstacle(rel_m, mask)"),
    ("obs_dist_n", "nearest perceived obstacle distance", "min(d / R_sense, 1) (1 if none)", "sensor.nearest_obstacle(rel_m, mask)"),
    ("zone_warning", "nearest obstacle inside the 50 m warning range", "1 if d < R_out else 0", "ApfConfig.warning_range_m"),
    ("zone_hazard", "nearest obstacle inside the 30 m hazard range", "1 if d < R_in else 0", "ApfConfig.hazard_range_m"),
    # s_force (4), under the gains in force (the previous step's)
    ("f_att_x_n", "attractive force, north", "F / F_att_max", "apf.attractive(prev k_att)"),
    ("f_att_y_n", "attractive force, east", "F / F_att_max", "apf.attractive(prev k_att)"),
    ("f_rep_x_n", "deflected repulsive force, north", "F / F_rep_max", "apf.repulsive(prev k_rep, prev θ)"),
    ("f_rep_y_n", "deflected repulsive force, east", "F / F_rep_max", "apf.repulsive(prev k_rep, prev θ)"),
    # s_meta (6)
    ("prev_k_att_n", "previous k_att", "linear [k_att_min, k_att_max] -> [-1, 1] (eq 15 inverse)", "prev_action[:, 0]"),
    ("prev_k_rep_n", "previous k_rep", "linear [k_rep_min, k_rep_max] -> [-1, 1] (eq 16 inverse)", "prev_action[:, 1]"),
    ("prev_cos_theta", "previous deflection vector, cos θ", "as is", "prev_action[:, 2]"),
    ("prev_sin_theta", "previous deflection vector, sin θ", "as is", "prev_action[:, 3]"),
    ("time_n", "steps flown", "t / max_steps (0 without memory)", "ObsMemory.step"),
    ("progress_n", "last step's progress d_{t-1} - d_t", "clip(Δd / (v_max Δt), -1, 1) (0 without memory)", "ObsMemory.progress_m"),
]

_EXT = [
    ("stag_n", "stagnation indicator over the escape window", "1 - clip(disp_W / (W Δt v_cruise), 0, 1); 0 until full", "ObsMemory (EscapeConfig.window_steps)"),
    ("stuck", "net displacement over the window below min_progress_m", "0/1", "ObsMemory (EscapeConfig.min_progress_m)"),
    ("long_stag_n", "stagnation over the long window", "1 - clip(disp_L / (L Δt v_cruise), 0, 1); 0 until full", f"ObsMemory (L = {LONG_WINDOW})"),
    ("behind_best_n", "distance to goal minus the best distance so far", f"clip(Δ / {BEHIND_SCALE_M:g} m, 0, 1)", "ObsMemory.best_dist_m"),
] + [
    (f"sector{j}_n", f"nearest perceived point in goal-frame sector {j} ({j * 360 // N_SECTORS}° from the goal bearing, clockwise)",
     "1 - min(d / R_sense, 1) (0 if none)", "perceived rel_m, mask")
    for j in range(N_SECTORS)
] + [
    ("obs_along_n", "nearest obstacle offset along the goal direction", "/ R_sense", "sensor.nearest_obstacle, goal_m"),
    ("obs_across_n", "nearest obstacle offset across the goal direction (clockwise +)", "/ R_sense", "sensor.nearest_obstacle, goal_m"),
    ("head_goal_cos", "cos(ψ - goal bearing)", "as is", "state, goal_m"),
    ("head_goal_sin", "sin(ψ - goal bearing)", "as is", "state, goal_m"),
    ("wall_south_n", "proximity of the x = 0 fence", "1 - min(x / R_sense, 1)", "arena_max_m"),
    ("wall_north_n", "proximity of the x = X fence", "1 - min((X - x) / R_sense, 1)", "arena_max_m"),
    ("wall_west_n", "proximity of the y = 0 fence", "1 - min(y / R_sense, 1)", "arena_max_m"),
    ("wall_east_n", "proximity of the y = Y fence", "1 - min((Y - y) / R_sense, 1)", "arena_max_m"),
]


def _layout(version: str, rows: list[tuple[str, str, str, str]]) -> ObsLayout:
    return ObsLayout(version, tuple(ObsEntry(i, *r) for i, r in enumerate(rows)))


LAYOUTS: dict[str, ObsLayout] = {
    "paper21/1": _layout("paper21/1", _P21),
    "ext/1": _layout("ext/1", _P21 + _EXT),
}
#: short aliases accepted by :func:`get_layout`
ALIASES = {"paper21": "paper21/1", "ext": "ext/1"}
DEFAULT_LAYOUT = "ext/1"


def get_layout(version: str) -> ObsLayout:
    v = ALIASES.get(version, version)
    if v not in LAYOUTS:
        raise KeyError(f"unknown observation layout {version!r} (one of {', '.join(LAYOUTS)})")
    return LAYOUTS[v]


def initial_gains(cfg: Config, batch: int) -> np.ndarray:
    """(B, 4) "previous action" before the first step: the gains of action 0 (mid ranges, θ = 0)."""
    a = cfg.apf
    g = np.empty((batch, 4))
    g[:, 0] = 0.5 * (a.k_att_min + a.k_att_max)
    g[:, 1] = 0.5 * (a.k_rep_min + a.k_rep_max)
    g[:, 2] = 1.0
    g[:, 3] = 0.0
    return g


class ObsMemory:
    """What the observation remembers between steps, for a batch of B leaders.

    Call :meth:`push` once per step with the current position *before* building the
    observation, and :meth:`record_gains` with the gains chosen for that step.
    """

    def __init__(self, cfg: Config, batch: int = 0):
        self.cfg = cfg
        self.window = cfg.escape.window_steps
        self.hist_len = max(LONG_WINDOW, self.window) + 1
        self.reset(batch)

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None:
        if rows is None or self.hist.shape[0] != batch:
            self.hist = np.zeros((batch, self.hist_len, 2))
            self.count = np.zeros(batch, dtype=int)
            self.prev_dist_m = np.full(batch, np.nan)
            self.best_dist_m = np.full(batch, np.inf)
            self.progress_m = np.zeros(batch)
            self.disp_w_m = np.zeros(batch)
            self.disp_l_m = np.zeros(batch)
            self.prev_gains = initial_gains(self.cfg, batch)
        else:
            rows = np.asarray(rows)
            self.count[rows] = 0
            self.prev_dist_m[rows] = np.nan
            self.best_dist_m[rows] = np.inf
            self.progress_m[rows] = 0.0
            self.disp_w_m[rows] = 0.0
            self.disp_l_m[rows] = 0.0
            self.prev_gains[rows] = initial_gains(self.cfg, len(rows))

    def keep(self, rows: np.ndarray) -> None:
        """Keep only the rows ``rows`` (the others ended)."""
        for name in ("hist", "count", "prev_dist_m", "best_dist_m", "progress_m", "disp_w_m", "disp_l_m",
                     "prev_gains"):
            setattr(self, name, getattr(self, name)[rows])

    @property
    def step(self) -> np.ndarray:
        """(B,) steps flown before the current observation."""
        return np.maximum(self.count - 1, 0)

    def push(self, pos_m: np.ndarray, goal_m: np.ndarray, rows: np.ndarray | None = None) -> None:
        """Record this step's positions (B, 2) (only ``rows`` of them when given)."""
        n = pos_m.shape[0]
        sel = np.ones(n, bool) if rows is None else np.isin(np.arange(n), rows)
        b = np.flatnonzero(sel)
        self.hist[b, self.count[b] % self.hist_len] = pos_m[b]
        count = np.where(sel, self.count + 1, self.count)
        ar = np.arange(n)
        w_idx = (count - 1 - self.window) % self.hist_len
        l_idx = (count - 1 - LONG_WINDOW) % self.hist_len
        disp_w = np.where(count > self.window, np.linalg.norm(pos_m - self.hist[ar, w_idx], axis=-1), np.inf)
        disp_l = np.where(count > LONG_WINDOW, np.linalg.norm(pos_m - self.hist[ar, l_idx], axis=-1), np.inf)
        d = np.linalg.norm(goal_m - pos_m, axis=-1)
        progress = np.where(np.isnan(self.prev_dist_m), 0.0, self.prev_dist_m - d)
        self.count = count
        self.disp_w_m = np.where(sel, disp_w, self.disp_w_m)
        self.disp_l_m = np.where(sel, disp_l, self.disp_l_m)
        self.progress_m = np.where(sel, progress, self.progress_m)
        self.prev_dist_m = np.where(sel, d, self.prev_dist_m)
        self.best_dist_m = np.where(sel, np.minimum(self.best_dist_m, d), self.best_dist_m)

    def record_gains(self, gains: np.ndarray) -> None:
        self.prev_gains = np.asarray(gains, dtype=float).copy()


def _to_unit(v: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return 2.0 * (v - lo) / (hi - lo) - 1.0


def build_observation(layout_version: str, state: np.ndarray, goal_m: np.ndarray, rel_m: np.ndarray,
                      mask: np.ndarray, prev_action: np.ndarray, arena_min_m: np.ndarray, arena_max_m: np.ndarray,
                      cfg: Config, memory: ObsMemory | None = None,
                      max_steps: np.ndarray | int | None = None) -> np.ndarray:
    """The (B, dim) float32 observation of ``layout_version`` (see ``LAYOUTS[...].table``).

    state (B, 4) [x, y, ψ, v]; goal_m (B, 2); rel_m (B, K, 2) and mask (B, K) perceived
    points; prev_action (B, 4) previous physical gains [k_att, k_rep, cos θ, sin θ];
    arena_min_m / arena_max_m (B, 2) or (2,) the arena's [north, east] lower / upper bounds;
    max_steps (B,) or scalar: the mission's step budget (time_n; None: cfg.max_steps); memory: the batch's
    :class:`ObsMemory` after this step's :meth:`ObsMemory.push` (None: memory entries 0).
    Every entry lies in [-1, 1] by construction (the final clip only guards rounding).
    """
    lay = get_layout(layout_version)
    state = np.asarray(state, dtype=float)
    b = state.shape[0]
    goal_m = np.asarray(goal_m, dtype=float)
    lo = np.broadcast_to(np.asarray(arena_min_m, dtype=float), (b, 2))
    hi = np.broadcast_to(np.asarray(arena_max_m, dtype=float), (b, 2))
    arena = hi - lo  # [X, Y] extents
    prev = np.asarray(prev_action, dtype=float)
    apf, kin, sen = cfg.apf, cfg.kin, cfg.sensor
    r_sense = sen.range_m
    pos = state[:, :2]
    psi = state[:, 2]
    out = np.zeros((b, lay.dim), dtype=np.float64)
    # s_kin
    out[:, 0] = 2.0 * (pos[:, 0] - lo[:, 0]) / arena[:, 0] - 1.0
    out[:, 1] = 2.0 * (pos[:, 1] - lo[:, 1]) / arena[:, 1] - 1.0
    out[:, 2] = wrap_pi(psi) / np.pi
    out[:, 3] = state[:, 3] / kin.v_max_m_s
    # s_nav
    to_goal = goal_m - pos
    dist = np.linalg.norm(to_goal, axis=-1)
    goal_bearing = np.arctan2(to_goal[:, 1], to_goal[:, 0])
    out[:, 4] = dist / np.linalg.norm(arena, axis=-1)
    out[:, 5] = wrap_pi(goal_bearing - psi) / np.pi
    # s_risk
    near_rel, near_d = nearest_obstacle(rel_m, mask)
    seen = np.isfinite(near_d)
    out[:, 6] = near_rel[:, 0] / r_sense
    out[:, 7] = near_rel[:, 1] / r_sense
    out[:, 8] = np.where(seen, np.minimum(np.where(seen, near_d, 0.0) / r_sense, 1.0), 1.0)
    out[:, 9] = (near_d < apf.warning_range_m).astype(float)
    out[:, 10] = (near_d < apf.hazard_range_m).astype(float)
    # s_force under the gains in force
    theta_prev = np.arctan2(prev[:, 3], prev[:, 2])
    out[:, 11:13] = attractive(pos, goal_m, prev[:, 0], apf) / apf.f_att_max
    out[:, 13:15] = repulsive(rel_m, mask, prev[:, 1], theta_prev, apf) / apf.f_rep_max
    # s_meta
    out[:, 15] = _to_unit(prev[:, 0], apf.k_att_min, apf.k_att_max)
    out[:, 16] = _to_unit(prev[:, 1], apf.k_rep_min, apf.k_rep_max)
    out[:, 17] = prev[:, 2]
    out[:, 18] = prev[:, 3]
    if memory is not None:
        ms = cfg.max_steps if max_steps is None else np.asarray(max_steps, dtype=float)
        out[:, 19] = memory.step / ms
        out[:, 20] = np.clip(memory.progress_m / (kin.v_max_m_s * kin.dt_s), -1.0, 1.0)
    if lay.version == "paper21/1":
        return np.clip(out, -1.0, 1.0).astype(np.float32)
    # ext/1 ------------------------------------------------------------------------------
    i = 21
    if memory is not None:
        w_scale = memory.window * kin.dt_s * apf.v_cruise_m_s
        l_scale = LONG_WINDOW * kin.dt_s * apf.v_cruise_m_s
        fw = np.isfinite(memory.disp_w_m)
        fl = np.isfinite(memory.disp_l_m)
        out[:, i] = np.where(fw, 1.0 - np.clip(np.where(fw, memory.disp_w_m, 0.0) / w_scale, 0.0, 1.0), 0.0)
        out[:, i + 1] = (fw & (np.where(fw, memory.disp_w_m, np.inf) < cfg.escape.min_progress_m)).astype(float)
        out[:, i + 2] = np.where(fl, 1.0 - np.clip(np.where(fl, memory.disp_l_m, 0.0) / l_scale, 0.0, 1.0), 0.0)
        out[:, i + 3] = np.clip((dist - np.minimum(memory.best_dist_m, dist)) / BEHIND_SCALE_M, 0.0, 1.0)
    i += 4
    # goal-frame sectors from the perceived points
    d_pts = np.linalg.norm(rel_m, axis=-1)
    brg = np.arctan2(rel_m[..., 1], rel_m[..., 0]) - goal_bearing[:, None]
    width = 2.0 * np.pi / N_SECTORS
    sec = np.floor(np.mod(brg + 0.5 * width, 2.0 * np.pi) / width).astype(int) % N_SECTORS
    prox = np.where(mask, 1.0 - np.minimum(d_pts / r_sense, 1.0), 0.0)
    onehot = sec[..., None] == np.arange(N_SECTORS)
    out[:, i:i + N_SECTORS] = np.max(np.where(onehot & mask[..., None], prox[..., None], 0.0), axis=1) if rel_m.shape[1] else 0.0
    i += N_SECTORS
    cg, sg = np.cos(goal_bearing), np.sin(goal_bearing)
    out[:, i] = (near_rel[:, 0] * cg + near_rel[:, 1] * sg) / r_sense
    out[:, i + 1] = (-near_rel[:, 0] * sg + near_rel[:, 1] * cg) / r_sense
    out[:, i + 2] = np.cos(psi - goal_bearing)
    out[:, i + 3] = np.sin(psi - goal_bearing)
    i += 4
    out[:, i] = 1.0 - np.minimum((pos[:, 0] - lo[:, 0]) / r_sense, 1.0)
    out[:, i + 1] = 1.0 - np.minimum((hi[:, 0] - pos[:, 0]) / r_sense, 1.0)
    out[:, i + 2] = 1.0 - np.minimum((pos[:, 1] - lo[:, 1]) / r_sense, 1.0)
    out[:, i + 3] = 1.0 - np.minimum((hi[:, 1] - pos[:, 1]) / r_sense, 1.0)
    return np.clip(out, -1.0, 1.0).astype(np.float32)


__all__ = ["LAYOUTS", "DEFAULT_LAYOUT", "ObsLayout", "ObsEntry", "ObsMemory", "build_observation",
           "get_layout", "initial_gains"]
