"""TD3-APF training environment: one leader flying a scenario (gymnasium API).

:class:`VecLeaderEnv` steps B leaders as one numpy batch; :class:`LeaderEnv` is the
``gymnasium.Env`` of one of them and calls the very same :meth:`VecLeaderEnv._advance`.
The order of operations is the offline simulator's (uavbridge.sim.run_episodes):
scan → perceive → (observation, action) → field → setpoint_to_command → kinematics.step
→ step_obstacles → outcome checks, with the same models. The observation comes from
uavbridge.observation (the function the flying leader uses), the action→gains map from
policies.networks.action_to_gains (the one that travels with the weights).
"""

from __future__ import annotations

from typing import Callable

import gymnasium as gym
import numpy as np
import torch

from uavbridge.config import DEFAULT, Config
from uavbridge.leader import LeaderContext, StagnationDetector, field_force
from uavbridge.models import kinematics as kin_mod
from uavbridge.models.control import force_to_velocity, setpoint_to_command
from uavbridge.models.metrics import COLLISION, OUT_OF_BOUNDS, RUNNING, SUCCESS, TIMEOUT
from uavbridge.models.sensor import nearest_obstacle, perceive, scan_cm
from uavbridge.models.world import World, collided, out_of_bounds, step_obstacles
from uavbridge.observation import DEFAULT_LAYOUT, ObsMemory, build_observation, get_layout
from uavbridge.scenario import Scenario

from policies.networks import action_to_gains
from policies.reward import RewardConfig, reward

#: a sampler returns the next scenario to fly, given the env's generator
Sampler = Callable[[np.random.Generator], Scenario]


def gains_from_action(action: np.ndarray, cfg: Config) -> np.ndarray:
    """(B, 4) physical gains [k_att, k_rep, cos θ, sin θ] of raw actions, via the network's map."""
    a = cfg.apf
    with torch.no_grad():
        g = action_to_gains(torch.as_tensor(np.asarray(action, dtype=np.float32)),
                            torch.tensor([a.k_att_min, a.k_att_max]), torch.tensor([a.k_rep_min, a.k_rep_max]))
    return g.numpy().astype(float)


def list_sampler(scenarios: list[Scenario]) -> Sampler:
    """Uniformly random scenario from a list."""
    scs = list(scenarios)

    def sample(rng: np.random.Generator) -> Scenario:
        return scs[int(rng.integers(len(scs)))]

    return sample


class VecLeaderEnv:
    """B independent leaders, auto-reset: a finished row is refilled from the sampler.

    ``step`` returns (obs, reward, terminated, truncated, info); for rows that ended,
    ``info["final_obs"]`` holds the last observation and ``obs`` the new episode's first.
    """

    def __init__(self, sampler: Sampler, n_envs: int, cfg: Config = DEFAULT, layout: str = DEFAULT_LAYOUT,
                 reward_cfg: RewardConfig | None = None, seed: int = 0, max_obstacles: int = 64):
        self.cfg = cfg
        self.sampler = sampler
        self.n = n_envs
        self.layout = get_layout(layout)
        self.rcfg = reward_cfg or RewardConfig()
        self.rng = np.random.default_rng(seed)
        self.m = max_obstacles
        b, m = n_envs, max_obstacles
        self.state = np.zeros((b, 4))
        self.goal = np.zeros((b, 2))
        self.goal_r = np.ones(b)
        self.max_steps = np.ones(b, dtype=int)
        self.arena = np.full((b, 2), 600.0)
        self.centers = np.zeros((b, m, 2))
        self.half = np.ones((b, m))
        self.kind = np.zeros((b, m), np.int8)
        self.vel = np.zeros((b, m, 2))
        self.omask = np.zeros((b, m), bool)
        self.steps = np.zeros(b, dtype=int)
        self.prev_raw = np.zeros((b, 4))
        self.names = [""] * b
        self.memory = ObsMemory(cfg, b)
        self.stag = StagnationDetector(self.rcfg.stag_window_steps, self.rcfg.stag_min_progress_m)
        self.stag.reset(b)
        self.was_stuck = np.zeros(b, bool)
        self.rel = np.zeros((b, 0, 2))
        self.mask = np.zeros((b, 0), bool)
        self.obs = np.zeros((b, self.layout.dim), np.float32)

    @property
    def obs_dim(self) -> int:
        return self.layout.dim

    # ------------------------------------------------------------------ scenarios
    def _load(self, row: int, sc: Scenario) -> None:
        k = len(sc.obstacles)
        if k > self.m:
            raise ValueError(f"scenario {sc.name} has {k} obstacles, env holds {self.m}")
        w = sc.world()
        self.centers[row] = 0.0
        self.half[row] = 1.0
        self.kind[row] = 0
        self.vel[row] = 0.0
        self.omask[row] = False
        self.centers[row, :k] = w.centers_m[0]
        self.half[row, :k] = w.half_m[0]
        self.kind[row, :k] = w.kind[0]
        self.vel[row, :k] = w.vel_m_s[0]
        self.omask[row, :k] = True
        self.arena[row] = sc.arena_max_m
        self.state[row] = (sc.start_m[0], sc.start_m[1], sc.heading_rad, 0.0)
        self.goal[row] = sc.goal_m
        self.goal_r[row] = sc.goal_radius_m
        self.max_steps[row] = sc.max_steps
        self.steps[row] = 0
        self.prev_raw[row] = 0.0
        self.names[row] = sc.name

    def world(self) -> World:
        return World(self.centers, self.half, self.kind, self.vel, self.omask, self.arena)

    def _sense(self) -> None:
        """scan → perceive for every row (the sim's first two operations)."""
        scan = scan_cm(self.state[:, None, :2], self.world(), self.cfg.sensor)
        rel, mask = perceive(scan, self.cfg.sensor)
        self.rel, self.mask = rel[:, 0], mask[:, 0]

    def _observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Push the memory (all rows, or only ``rows``) and build the observation of all rows."""
        self.memory.push(self.state[:, :2], self.goal, rows)
        return build_observation(self.layout.version, self.state, self.goal, self.rel, self.mask,
                                 self.memory.prev_gains, self.arena, self.cfg, self.memory, self.max_steps)

    def reset(self, seed: int | None = None, scenarios: list[Scenario] | None = None) -> np.ndarray:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        for r in range(self.n):
            self._load(r, scenarios[r] if scenarios is not None else self.sampler(self.rng))
        self.memory.reset(self.n)
        self.stag.reset(self.n)
        self.was_stuck[:] = False
        self._sense()
        self.obs = self._observe()
        return self.obs.copy()

    # ------------------------------------------------------------------ stepping
    def _advance(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, dict]:
        """One step of every row from raw actions (B, 4): (reward, outcome, terms)."""
        cfg = self.cfg
        action = np.clip(np.asarray(action, dtype=float).reshape(self.n, 4), -1.0, 1.0)
        gains = gains_from_action(action, cfg)
        self.memory.record_gains(gains)
        ctx = LeaderContext(self.state, self.goal, self.rel, self.mask, self.arena)
        theta = np.arctan2(gains[:, 3], gains[:, 2])
        fo = field_force(ctx, gains[:, 0], gains[:, 1], theta, cfg.apf)
        v_des = force_to_velocity(fo.force, cfg.apf, cfg.apf.v_cruise_m_s)
        cmd = setpoint_to_command(self.state, v_des, cfg.kin)
        d_prev = np.linalg.norm(self.goal - self.state[:, :2], axis=-1)
        self.state = kin_mod.step(self.state, cmd, cfg.kin, np.zeros_like(self.arena), self.arena)
        w = step_obstacles(self.world(), cfg.kin.dt_s)
        self.centers, self.vel = w.centers_m, w.vel_m_s
        self.steps += 1
        pos = self.state[:, None, :2]
        hit = collided(pos, self.world(), cfg.kin.vehicle_radius_m)[:, 0]
        oob = out_of_bounds(pos, self.world())[:, 0]
        d_now = np.linalg.norm(self.goal - self.state[:, :2], axis=-1)
        arrived = d_now <= self.goal_r
        outcome = np.full(self.n, RUNNING)
        outcome = np.where(self.steps >= self.max_steps, TIMEOUT, outcome)
        outcome = np.where(oob, OUT_OF_BOUNDS, outcome)
        outcome = np.where(arrived, SUCCESS, outcome)
        outcome = np.where(hit, COLLISION, outcome)
        stuck = self.stag.update(self.state[:, :2])
        onset = stuck & ~self.was_stuck
        self.was_stuck = stuck
        self._sense()
        _, rho = nearest_obstacle(self.rel, self.mask)
        r, terms = reward(self.rcfg, d_prev, d_now, rho, onset, action, self.prev_raw, outcome)
        self.prev_raw = action
        return r, outcome, terms

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict]:
        r, outcome, terms = self._advance(action)
        final_obs = self._observe()
        terminated = (outcome == SUCCESS) | (outcome == COLLISION) | (outcome == OUT_OF_BOUNDS)
        truncated = outcome == TIMEOUT
        done = np.flatnonzero(outcome != RUNNING)
        info = {"outcome": outcome, "terms": terms, "final_obs": final_obs.copy(), "names": list(self.names)}
        obs = final_obs
        if done.size:
            for r_ in done:
                self._load(int(r_), self.sampler(self.rng))
            self.memory.reset(self.n, done)
            self.stag.reset(self.n, done)
            self.was_stuck[done] = False
            self._sense()
            obs = self._observe(done)
        self.obs = obs
        return obs.copy(), r.astype(np.float32), terminated, truncated, info


class LeaderEnv(gym.Env):
    """One leader, one scenario per episode (gymnasium API)."""

    metadata = {"render_modes": []}

    def __init__(self, scenarios: list[Scenario] | None = None, cfg: Config = DEFAULT, layout: str = DEFAULT_LAYOUT,
                 reward_cfg: RewardConfig | None = None, max_obstacles: int = 64):
        super().__init__()
        if scenarios is None:
            from uavbridge.scenario import generate
            scenarios = generate("train", 16, 1)
        self.scenarios = list(scenarios)
        self._vec = VecLeaderEnv(list_sampler(self.scenarios), 1, cfg, layout, reward_cfg, 0, max_obstacles)
        d = self._vec.obs_dim
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(d,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        sc = (options or {}).get("scenario")
        if sc is None:
            sc = self.scenarios[int(self.np_random.integers(len(self.scenarios)))]
        obs = self._vec.reset(scenarios=[sc])
        return obs[0], {"scenario": sc.name}

    def step(self, action):
        r, outcome, terms = self._vec._advance(np.asarray(action, dtype=float)[None, :])
        obs = self._vec._observe()
        o = int(outcome[0])
        terminated = o in (SUCCESS, COLLISION, OUT_OF_BOUNDS)
        truncated = o == TIMEOUT
        info = {"outcome": o, **{k: float(v[0]) for k, v in terms.items()}}
        return obs[0], float(r[0]), bool(terminated), bool(truncated), info


__all__ = ["VecLeaderEnv", "LeaderEnv", "gains_from_action", "list_sampler", "Sampler"]
