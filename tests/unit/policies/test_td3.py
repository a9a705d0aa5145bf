import copy

import numpy as np
import pytest
import torch

from policies.checkpoint import load_policy, save_policy
from policies.td3 import TD3, ReplayBuffer, TD3Config, soft_update


def _bandit(rng, n):
    """One-step task: obs in [-1, 1]^3, best action a* = (o0, -o1, 0.5, o2 / 2); r = -|a - a*|^2."""
    o = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    target = np.stack([o[:, 0], -o[:, 1], np.full(n, 0.5), o[:, 2] / 2], 1)
    return o, target


def test_td3_learns_a_tiny_problem():
    torch.manual_seed(0)
    cfg = TD3Config(hidden=64, batch_size=128, warmup_steps=0, gamma=0.5, actor_lr=3e-3, critic_lr=3e-3, replay_size=20_000)
    agent = TD3(3, cfg, seed=0)
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(cfg.replay_size, 3)
    o_eval, t_eval = _bandit(rng, 256)
    err0 = np.mean(np.sum((agent.act(o_eval) - t_eval) ** 2, 1))
    for it in range(60):
        o, t = _bandit(rng, 64)
        a = np.clip(agent.act(o, 0.3) if it > 5 else rng.uniform(-1, 1, (64, 4)), -1, 1).astype(np.float32)
        r = -np.sum((a - t) ** 2, 1).astype(np.float32)
        buf.add(o, a, r, o, np.ones(64, np.float32))
        for _ in range(40):
            agent.update(buf.sample(agent.rng, cfg.batch_size))
    err = np.mean(np.sum((agent.act(o_eval) - t_eval) ** 2, 1))
    assert err < 0.1 < err0, (err0, err)


def test_soft_update():
    a, b = torch.nn.Linear(2, 2), torch.nn.Linear(2, 2)
    wa, wb = a.weight.detach().clone(), b.weight.detach().clone()
    soft_update(a, b, 0.25)
    assert torch.allclose(a.weight, 0.75 * wa + 0.25 * wb)


def test_policy_file_round_trip_gives_identical_actions(tmp_path):
    agent = TD3(41, TD3Config(hidden=32), seed=3)
    obs = np.random.default_rng(1).standard_normal((16, 41)).astype(np.float32)
    save_policy(tmp_path / "p.pt", agent.actor, {"obs_layout_version": "ext/1"})
    actor, meta = load_policy(tmp_path / "p.pt")
    with torch.no_grad():
        assert torch.equal(actor.gains(torch.as_tensor(obs)), agent.actor.gains(torch.as_tensor(obs)))
    assert meta["obs_layout_version"] == "ext/1"


def test_training_state_round_trip_resumes_identically():
    cfg = TD3Config(hidden=32, batch_size=16, replay_size=1000)
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(1000, 5)
    buf.add(rng.standard_normal((200, 5)).astype(np.float32), rng.uniform(-1, 1, (200, 4)).astype(np.float32),
            rng.standard_normal(200).astype(np.float32), rng.standard_normal((200, 5)).astype(np.float32),
            np.zeros(200, np.float32))
    a1 = TD3(5, cfg, seed=1)
    for _ in range(3):
        a1.update(buf.sample(a1.rng, 16))
    state = copy.deepcopy(a1.state_dict())  # state_dict holds live tensors (torch.save copies them)
    a2 = TD3(5, cfg, seed=99)
    a2.load_state_dict(state)
    b2 = ReplayBuffer(1000, 5)
    b2.load_state_dict(buf.state_dict())
    # the smoothing noise comes from torch's global generator: run one agent, then the other
    l1 = [a1.update(buf.sample(a1.rng, 16)) for _ in range(3)]
    a2.load_state_dict(state)  # restores the generators too
    l2 = [a2.update(b2.sample(a2.rng, 16)) for _ in range(3)]
    assert l1 == l2
    obs = rng.standard_normal((4, 5)).astype(np.float32)
    assert np.array_equal(a1.act(obs), a2.act(obs))


def test_config_validation():
    with pytest.raises(ValueError):
        TD3Config(gamma=1.5)
