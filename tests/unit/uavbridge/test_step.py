"""One step pipeline: the RL environment, the offline simulator and the SITL's physics
driven by the agents' decision core observe the same sequence, on scenarios whose
max_steps is not 800 and whose arena origin is not (0, 0) (the two places where the
copies used to disagree). The full stack (uavbridge fly) is in tests/e2e."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from deploy.artifact import shipped_policy
from policies.checkpoint import load_policy
from policies.env import VecLeaderEnv, list_sampler
from sim_sitl.physics import Physics
from uavbridge import step as S
from uavbridge.config import DEFAULT
from uavbridge.models.metrics import RUNNING, SUCCESS
from uavbridge.observation import LAYOUTS
from uavbridge.policy_leader import PolicyController
from uavbridge.runtime.cores import LeaderCore, Mission
from uavbridge.scenario import Scenario, builtin, parse_scenario
from uavbridge.sim import run_episodes

ORIGIN = (-2500.0, 1300.0)


def shifted(sc: Scenario, origin: tuple[float, float], max_steps: int) -> Scenario:
    """The same scenario moved into an arena whose origin is ``origin``, through the JSON
    schema (so the file format carries the origin too)."""
    o = np.asarray(origin)
    d = sc.to_json()
    d["arena"]["origin"] = list(origin)
    d["start"] = (np.asarray(sc.start_m) + o).tolist()
    d["goal"] = (np.asarray(sc.goal_m) + o).tolist()
    d["max_steps"] = max_steps
    for ob in d["obstacles"]:
        ob["center"] = (np.asarray(ob["center"]) + o).tolist()
    return parse_scenario(d, f"{sc.name}@{origin}")


@pytest.fixture(scope="module")
def actor():
    torch.set_num_threads(1)
    pol, meta = load_policy(shipped_policy())
    pol.eval()
    return pol, meta["obs_layout_version"]


class Recorder:
    """gains_fn that records every observation it is asked about."""

    def __init__(self, pol):
        self.pol, self.obs = pol, []

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        self.obs.append(np.asarray(obs, np.float32).copy())
        with torch.no_grad():
            return self.pol.gains(torch.as_tensor(obs)).numpy().astype(float)


def fly_sim(sc: Scenario, pol, layout: str) -> tuple[np.ndarray, int, int]:
    rec = Recorder(pol)
    res = run_episodes([sc], PolicyController(rec, DEFAULT, layout), DEFAULT)
    return np.concatenate(rec.obs), int(res.outcome[0]), int(res.steps[0])


def fly_env(sc: Scenario, pol, layout: str) -> tuple[np.ndarray, int, int]:
    env = VecLeaderEnv(list_sampler([sc]), 1, DEFAULT, layout)
    obs = env.reset(scenarios=[sc])
    seq = []
    while True:
        seq.append(obs.copy())
        with torch.no_grad():
            action = pol(torch.as_tensor(obs)).numpy()
        _r, outcome, _terms = env._advance(action)
        if outcome[0] != RUNNING:
            return np.concatenate(seq), int(outcome[0]), int(env.steps[0])
        obs = env._observe()


def fly_sitl_physics(sc: Scenario, pol, layout: str) -> tuple[np.ndarray, int, int]:
    """The SITL's physics (no sockets) flown by the agents' LeaderCore from MAVLink-precision
    telemetry, judged by the agents' onboard verdict."""
    from uavbridge.runtime.cores import onboard_outcome

    rec = Recorder(pol)
    mission = Mission.from_scenario(sc, DEFAULT)
    core = LeaderCore(DEFAULT, mission, PolicyController(rec, DEFAULT, layout))
    phys = Physics(sc, 1, DEFAULT)
    for k in range(1, sc.max_steps + 1):
        view = S.telemetry_view(phys.state)[0]
        dec = core.decide(view, phys.scan[0].astype(np.int64))
        phys.step(np.array([dec.vel_ned_m_s]), np.array([dec.yaw_rate_rad_s]), np.ones(1, bool), np.ones(1, bool))
        out = onboard_outcome(S.telemetry_view(phys.state)[0], phys.scan[0], k, mission, DEFAULT)
        if out != RUNNING:
            return np.concatenate(rec.obs), out, k
    raise AssertionError("no verdict")


def _scenarios() -> list[Scenario]:
    several = builtin("several")  # static and moving obstacles
    trap = builtin("symmetric-trap")
    return [shifted(several, ORIGIN, 370), shifted(trap, ORIGIN, 600), replace(several, max_steps=500)]


@pytest.mark.parametrize("sc", _scenarios(), ids=lambda s: f"{s.name}-{s.max_steps}")
def test_env_sim_and_sitl_physics_observe_the_same_sequence(sc, actor):
    pol, layout = actor
    obs_sim, out_sim, n_sim = fly_sim(sc, pol, layout)
    obs_env, out_env, n_env = fly_env(sc, pol, layout)
    obs_sitl, out_sitl, n_sitl = fly_sitl_physics(sc, pol, layout)
    lay = LAYOUTS[layout]
    t = lay.index("time_n")
    assert obs_sim[1, t] == pytest.approx(1.0 / sc.max_steps)  # the scenario's max_steps, not 800
    assert (out_env, n_env) == (out_sim, n_sim)
    np.testing.assert_array_equal(obs_env, obs_sim)
    assert (out_sitl, n_sitl) == (out_sim, n_sim)
    np.testing.assert_array_equal(obs_sitl, obs_sim)


def test_an_arena_origin_changes_no_outcome(actor):
    """The same scenario in an arena moved to ORIGIN observes the same numbers (positions
    are relative to the arena) up to the float32 rounding of the larger coordinates, and
    reaches the goal too. The closed loop amplifies that rounding over hundreds of steps
    (306 vs 259 steps through the trap), so only the start is compared number by number."""
    pol, layout = actor
    sc = builtin("symmetric-trap")
    base = fly_sim(replace(sc, max_steps=600), pol, layout)
    moved = fly_sim(shifted(sc, ORIGIN, 600), pol, layout)
    assert moved[1] == base[1] == SUCCESS
    np.testing.assert_allclose(moved[0][:30], base[0][:30], atol=2e-3)


def test_a_scenario_outside_its_moved_arena_is_refused():
    from uavbridge.scenario import ScenarioError

    d = builtin("open").to_json()
    d["arena"]["origin"] = [1000.0, 0.0]
    with pytest.raises(ScenarioError, match="start: .* outside the arena"):
        parse_scenario(d, "moved.json")


def test_spawn_is_shared_by_the_simulator_and_the_sitl():
    sc = builtin("several")
    cc = sc.consensus(DEFAULT.consensus)
    st = S.spawn_states(sc, cc.n_uav, DEFAULT)
    np.testing.assert_array_equal(Physics(sc, cc.n_uav, DEFAULT).state, st)
    assert st[cc.leader_id - 1, :2].tolist() == list(sc.start_m)
    grid = S.spawn_states(sc, 12, DEFAULT)
    assert len({tuple(p) for p in grid[:, :2].tolist()}) == 12


def test_outcome_priority():
    from uavbridge.models.metrics import COLLISION, OUT_OF_BOUNDS, SUCCESS, TIMEOUT

    got = S.outcome(np.array([10, 10, 10, 10, 3]), np.array([10] * 5), np.array([1, 1, 1, 0, 0], bool),
                    np.array([1, 1, 0, 0, 0], bool), np.array([1, 0, 0, 0, 0], bool))
    assert got.tolist() == [COLLISION, SUCCESS, OUT_OF_BOUNDS, TIMEOUT, RUNNING]
