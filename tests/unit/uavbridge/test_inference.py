"""Batch-invariant evaluation: the same observation gives the same gains, and the same
scenario the same outcome, whether it is flown in a batch or alone."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from deploy.artifact import load_leader_controller, load_policy_artifact, shipped_policy
from policies.checkpoint import load_policy
from uavbridge.config import DEFAULT
from uavbridge.scenario import generate
from uavbridge.sim import run_episodes


@pytest.fixture(scope="module")
def shipped():
    return load_policy_artifact(shipped_policy())


def test_rows_are_the_same_in_any_batch_and_at_any_alignment(shipped):
    rng = np.random.default_rng(7)
    obs = rng.uniform(-1, 1, size=(257, shipped.obs_dim)).astype(np.float32)
    whole = shipped.gains(obs)
    for b in (1, 2, 3, 16, 100, 256):
        np.testing.assert_array_equal(shipped.gains(obs[:b]), whole[:b])
    for i in range(0, 257, 17):
        for off in range(4):  # the row at another address (alignment) than in the batch
            buf = np.empty(shipped.obs_dim + off, np.float32)
            buf[off:] = obs[i]
            np.testing.assert_array_equal(shipped.gains(buf[off:][None]), whole[i:i + 1])


def test_the_row_invariant_actor_is_the_trained_actor(shipped):
    """Not a different policy: torch's own forward pass agrees to float32 rounding."""
    pol, _meta = load_policy(shipped_policy())
    obs = np.random.default_rng(3).uniform(-1, 1, size=(64, shipped.obs_dim)).astype(np.float32)
    with torch.no_grad():
        ref = pol.gains(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(shipped.gains(obs), ref, rtol=1e-5, atol=1e-4)


#: validation scenarios flown in one batch and each alone; the suite's count compares whole
#: leader paths to the bit, which a batch-dependent forward pass breaks in any scenario
#: (INFERENCE_BATCH_COUNT=50 is the former outcome-and-steps measurement's size)
BATCH_COUNT = int(os.environ.get("INFERENCE_BATCH_COUNT", "10"))


@pytest.mark.expensive
def test_scenarios_fly_the_same_in_a_batch_and_alone():
    scs = generate("validation", 50, 0)[:BATCH_COUNT]
    batch = run_episodes(scs, load_leader_controller(None, DEFAULT), DEFAULT, record=True)
    for i, sc in enumerate(scs):
        alone = run_episodes([sc], load_leader_controller(None, DEFAULT), DEFAULT, record=True)
        assert (int(alone.outcome[0]), int(alone.steps[0])) == (int(batch.outcome[i]), int(batch.steps[i])), sc.name
        k = int(alone.steps[0])
        assert np.array_equal(alone.leader_path[:k, 0], batch.leader_path[:k, i]), sc.name
