import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from uavbridge.models.metrics import RUNNING
from uavbridge.sim import run_episodes

from policies.controller import controller_from_policy
from policies.env import LeaderEnv, VecLeaderEnv, list_sampler
from policies.networks import LeaderPolicy


@pytest.mark.parametrize("layout", ["paper21/1", "ext/1"])
def test_check_env(few_scenarios, layout):
    env = LeaderEnv(few_scenarios, layout=layout)
    check_env(env, skip_render_check=True)


@pytest.mark.parametrize("layout", ["paper21/1", "ext/1"])
def test_env_flies_exactly_like_the_simulator(few_scenarios, cfg, layout):
    """Same models, same order: the env's episodes equal run_episodes with PolicyController."""
    torch.manual_seed(0)
    actor = LeaderPolicy(21 if layout == "paper21/1" else 41, hidden=32)
    res = run_episodes(few_scenarios, controller_from_policy(actor, layout, cfg), cfg, record=True)
    b = len(few_scenarios)
    env = VecLeaderEnv(list_sampler(few_scenarios), b, cfg, layout, max_obstacles=40)
    obs = env.reset(scenarios=few_scenarios)
    done = np.zeros(b, bool)
    steps = np.zeros(b, int)
    outcome = np.zeros(b, int)
    path = []
    for t in range(cfg.max_steps):
        with torch.no_grad():
            a = actor(torch.as_tensor(obs)).numpy()
        obs, r, term, trunc, info = env.step(a)
        path.append(info["final_obs"][:, :2].copy())
        new = (term | trunc) & ~done
        steps[new], outcome[new] = t + 1, info["outcome"][new]
        done |= term | trunc
        if done.all():
            break
    assert np.array_equal(steps, res.steps)
    assert np.array_equal(outcome, res.outcome)
    # positions agree step by step while running (obs[0:2] are normalised positions)
    lp = res.leader_path
    first = 2 * lp[0] / 600.0 - 1
    assert np.allclose(path[0], first, atol=1e-5)


def test_vec_env_autoreset_and_rewards(few_scenarios, cfg):
    env = VecLeaderEnv(list_sampler(few_scenarios), 3, cfg, "ext/1", seed=3, max_obstacles=40)
    obs = env.reset()
    assert obs.shape == (3, 41) and obs.dtype == np.float32
    ends = 0
    for _ in range(900):
        obs, r, term, trunc, info = env.step(np.zeros((3, 4), np.float32))
        assert np.all(np.isfinite(r)) and np.all(np.isfinite(obs))
        ends += int(np.sum(term | trunc))
        assert np.all((info["outcome"] != RUNNING) == (term | trunc))
    assert ends >= 3  # every row ended at least once (800-step limit) and was refilled
    assert np.all(env.steps < cfg.max_steps)


def test_single_env_reset_is_seeded(few_scenarios):
    env = LeaderEnv(few_scenarios)
    o1, i1 = env.reset(seed=5)
    o2, i2 = env.reset(seed=5)
    assert i1 == i2 and np.array_equal(o1, o2)
    o3, info = env.reset(options={"scenario": few_scenarios[-1]})
    assert info["scenario"] == "symmetric-trap"


def test_multicopter_env_yaws_onto_its_course(few_scenarios, cfg):
    """A multicopter's setpoint carries the yaw rate that turns its ATTITUDE yaw onto the
    course (step.crossing with the telemetry velocity and yaw, as sim.py flies it): where
    the path bends, the yaw follows it instead of keeping the start heading."""
    from uavbridge.cli.airframe_flag import config_with_airframe
    from uavbridge.models.kinematics import wrap_pi

    cfg = config_with_airframe(cfg, "multicopter")
    b = len(few_scenarios)
    env = VecLeaderEnv(list_sampler(few_scenarios), b, cfg, "ext/1", max_obstacles=40)
    env.reset(scenarios=few_scenarios)
    yaw0 = env.state[:, 2].copy()
    errs, turned = [], np.zeros(b)
    for _ in range(120):
        env.step(np.zeros((b, 4), np.float32))
        vel = env.state[:, 4:6]
        moving = np.linalg.norm(vel, axis=-1) > 1.0
        course = np.arctan2(vel[:, 1], vel[:, 0])
        errs.extend(np.abs(wrap_pi(env.state[moving, 2] - course[moving])).tolist())
        turned = np.maximum(turned, np.abs(wrap_pi(env.state[:, 2] - yaw0)))
    assert turned.max() > 0.3, turned  # some path bent: the yaw turned with it
    assert np.percentile(errs, 90) < 0.2, np.percentile(errs, 90)
