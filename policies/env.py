"""TD3-APF training environment: one leader flying a scenario (gymnasium API).

:class:`VecLeaderEnv` steps B leaders as one numpy batch; :class:`LeaderEnv` is the
``gymnasium.Env`` of one of them and calls the very same :meth:`VecLeaderEnv._advance`.
The order of operations is the offline simulator's (uavbridge.sim.run_episodes):
every step is uavbridge.step's pipeline (scan → perceive → observation → gains → field →
[a_c, ω_c] → MAVLink float32 setpoint → inner loop → kinematics → movers → contacts →
outcome), and the observation and its memory are a
:class:`uavbridge.policy_leader.PolicyController`'s, fed the scenario's max_steps, arena
bounds and the MAVLink telemetry view (float32), exactly as the flying leader. The
action→gains map is policies.networks.action_to_gains (the one that travels with the weights).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable

import gymnasium as gym
import numpy as np
import torch

from uavbridge import step as S
from uavbridge.config import DEFAULT, Config
from uavbridge.leader import LeaderContext
from uavbridge.models.stagnation import StagnationDetector
from uavbridge.models.airframe import airframe_of
from uavbridge.models.metrics import COLLISION, OUT_OF_BOUNDS, RUNNING, SUCCESS, TIMEOUT
from uavbridge.models.sensor import nearest_obstacle, scan_cm
from uavbridge.models.world import World, out_of_bounds
from uavbridge.observation import DEFAULT_LAYOUT, get_layout
from uavbridge.policy_leader import PolicyController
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


class _GivenGains:
    """A LeaderController whose gains this step come from the agent's action: the env's
    leader flies the pipeline's leader_command like every other leader."""

    name = "td3-apf"

    def __init__(self, leader: PolicyController, gains: np.ndarray):
        self.leader, self.gains = leader, gains

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None:
        self.leader.reset(batch, rows)

    def keep(self, rows: np.ndarray) -> None:
        self.leader.keep(rows)

    def act(self, ctx: LeaderContext):
        return self.leader.apply(ctx, self.gains)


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
        self.state = np.zeros((b, airframe_of(cfg.kin).width))  # the unicycle's 4 for training
        self.goal = np.zeros((b, 2))
        self.goal_r = np.ones(b)
        self.max_steps = np.ones(b, dtype=int)
        self.arena = np.full((b, 2), 600.0)
        self.arena_lo = np.zeros((b, 2))
        self.centers = np.zeros((b, m, 2))
        self.half = np.ones((b, m))
        self.kind = np.zeros((b, m), np.int8)
        self.vel = np.zeros((b, m, 2))
        self.omask = np.zeros((b, m), bool)
        self.steps = np.zeros(b, dtype=int)
        self.prev_raw = np.zeros((b, 4))
        self.names = [""] * b
        #: the observation and its memory: the flying leader's own controller, gains given
        self.leader = PolicyController(None, cfg, self.layout.version)
        self.leader.reset(b)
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
        self.arena_lo[row] = sc.arena_min_m
        self.state[row] = airframe_of(self.cfg.kin).spawn(np.array([sc.start_m[0], sc.start_m[1], sc.heading_rad, 0.0]))
        self.goal[row] = sc.goal_m
        self.goal_r[row] = sc.goal_radius_m
        self.max_steps[row] = sc.max_steps
        self.steps[row] = 0
        self.prev_raw[row] = 0.0
        self.names[row] = sc.name

    def world(self) -> World:
        return World(self.centers, self.half, self.kind, self.vel, self.omask, self.arena, self.arena_lo)

    @property
    def memory(self):
        """The observation memory (the leader controller's)."""
        return self.leader.memory

    def _sense(self) -> None:
        """scan → perceive for every row (the pipeline's first two operations): the runs'
        nearest points, what the policy reads (the environment keeps no obstacle-motion
        memory, so a multicopter's local minima, SensorConfig.motion_points, serve nothing)."""
        scan = scan_cm(self.state[:, None, :2], self.world(), self.cfg.sensor)
        rel, mask = S.perception(scan, replace(self.cfg.sensor, motion_points="runs"))
        self.rel, self.mask = rel[:, 0], mask[:, 0]

    def _context(self) -> LeaderContext:
        """What the onboard computer knows: the MAVLink view of its vehicle, the mission."""
        return LeaderContext(S.telemetry_view(self.state, kin=self.cfg.kin), self.goal, self.rel, self.mask, self.arena, self.arena_lo,
                             self.max_steps)

    def _observe(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Push the memory (all rows, or only ``rows``) and build the observation of all rows."""
        return self.leader.observe(self._context(), rows)

    def reset(self, seed: int | None = None, scenarios: list[Scenario] | None = None) -> np.ndarray:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        for r in range(self.n):
            self._load(r, scenarios[r] if scenarios is not None else self.sampler(self.rng))
        self.leader.reset(self.n)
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
        ctx = self._context()
        cmd, _fo = S.leader_command(_GivenGains(self.leader, gains_from_action(action, cfg)), ctx, cfg)
        # as sim.py: a multicopter's setpoint also reads its telemetry velocity and yaw
        sp_vel, sp_rate = S.crossing(ctx.state, cmd, cfg.kin, True, *S.crossing_telemetry(self.state, cfg.kin))
        d_prev = np.linalg.norm(self.goal - self.state[:, :2], axis=-1)
        st, w = S.advance(self.state[:, None], S.inner_loop(self.state, sp_vel, sp_rate, cfg.kin)[:, None],
                          self.world(), cfg.kin)
        self.state = st[:, 0]
        self.centers, self.vel = w.centers_m, w.vel_m_s
        self.steps += 1
        pos = self.state[:, None, :2]
        hit = S.obstacle_contacts(pos, self.world(), cfg.kin)[0][:, 0]
        oob = out_of_bounds(pos, self.world())[:, 0]
        d_now = np.linalg.norm(self.goal - self.state[:, :2], axis=-1)
        outcome = S.outcome(self.steps, self.max_steps, oob, d_now <= self.goal_r, hit)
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
            self.leader.reset(self.n, done)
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
