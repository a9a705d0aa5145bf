"""Eager vs TorchScript vs ONNX on 10,000 random observations and on observations recorded
from offline-simulator flights.

The bound is the issue's 1e-5, applied to cos θ, sin θ and k_att as they are and to k_rep
on its range's scale (k_rep / (k_rep_max - k_rep_min)): k_rep ∈ [50, 300] in float32 has a
resolution of 3.05e-5 above 256, so a 1-ulp rounding difference (ONNX Runtime's GEMM, or
torch's batch-1 kernels, sum in another order) already exceeds 1e-5 absolute.
"""

from __future__ import annotations

import numpy as np
import pytest

from deploy.export import PARITY_TOL, parity
from deploy.loader import load_policy_artifact
from uavbridge.config import DEFAULT
from uavbridge.policy_leader import PolicyController
from uavbridge.scenario import generate
from uavbridge.sim import run_episodes

RANGES = {"k_att": [0.3, 1.5], "k_rep": [50.0, 300.0]}


def assert_parity(ref: np.ndarray, got: np.ndarray, what: str) -> None:
    p = parity(ref, got, RANGES)
    assert p["max_scaled"] <= PARITY_TOL, (what, p)
    for col in ("k_att", "cos_theta", "sin_theta"):
        assert p[f"max_abs_{col}"] <= PARITY_TOL, (what, p)
    assert p["max_abs_k_rep"] <= PARITY_TOL * (RANGES["k_rep"][1] - RANGES["k_rep"][0]), (what, p)


def all_gains(exported, obs: np.ndarray) -> dict[str, np.ndarray]:
    return {name: load_policy_artifact(getattr(exported, name)).gains(obs) for name in ("checkpoint", "ts", "onnx")}


def test_parity_on_10000_random_observations(exported, layout, random_obs):
    obs = random_obs(layout.dim, 10_000, seed=11)
    g = all_gains(exported, obs)
    # the observations must reach the interesting parts of the mapping
    assert np.ptp(g["checkpoint"][:, 0]) > 0.3 and np.ptp(g["checkpoint"][:, 3]) > 0.3
    assert_parity(g["checkpoint"], g["ts"], "torchscript")
    assert_parity(g["checkpoint"], g["onnx"], "onnx")
    assert_parity(g["ts"], g["onnx"], "torchscript vs onnx")


def test_parity_at_batch_one(exported, layout, random_obs):
    """What flies: one observation per call (other kernels than at large batches)."""
    obs = random_obs(layout.dim, 300, seed=12)
    pols = {n: load_policy_artifact(getattr(exported, n)) for n in ("checkpoint", "ts", "onnx")}
    rows = {n: np.concatenate([p.gains(obs[i:i + 1]) for i in range(len(obs))]) for n, p in pols.items()}
    assert_parity(rows["checkpoint"], rows["ts"], "torchscript batch 1")
    assert_parity(rows["checkpoint"], rows["onnx"], "onnx batch 1")


@pytest.fixture(scope="module")
def flight_observations(exported) -> np.ndarray:
    """Observations the leader really built (uavbridge.observation.build_observation via
    PolicyController) while the eager checkpoint flew 12 validation scenarios."""
    pol = load_policy_artifact(exported.checkpoint)
    seen: list[np.ndarray] = []

    def recording(obs: np.ndarray) -> np.ndarray:
        seen.append(obs.copy())
        return pol.gains(obs)

    run_episodes(generate("validation", 12, seed=5), PolicyController(recording, DEFAULT, pol.layout_version), DEFAULT)
    obs = np.concatenate(seen)
    return obs[np.random.default_rng(0).permutation(len(obs))[:10_000]]


def test_parity_on_recorded_flight_observations(exported, flight_observations, layout):
    obs = flight_observations
    assert obs.shape[1] == layout.dim and len(obs) >= 5_000
    assert np.all(np.isfinite(obs))
    g = all_gains(exported, obs)
    assert_parity(g["checkpoint"], g["ts"], "torchscript on flight observations")
    assert_parity(g["checkpoint"], g["onnx"], "onnx on flight observations")


def test_parity_of_the_shipped_policy(shipped_exported, layout, random_obs):
    if shipped_exported is None:
        pytest.skip("policies/shipped/leader.pt is not shipped yet")
    obs = random_obs(layout.dim, 10_000, seed=13)
    g = all_gains(shipped_exported, obs)
    assert_parity(g["checkpoint"], g["ts"], "shipped torchscript")
    assert_parity(g["checkpoint"], g["onnx"], "shipped onnx")


def test_parity_check_catches_a_real_difference(exported, layout, random_obs):
    """The bound is not vacuous: a one-step change of one weight breaks it."""
    obs = random_obs(layout.dim, 1000, seed=14)
    ref = load_policy_artifact(exported.checkpoint)
    g = ref.gains(obs)
    with __import__("torch").no_grad():
        ref.module.net[4].bias[1] += 1e-3
    bad = ref.gains(obs)
    assert parity(g, bad, RANGES)["max_scaled"] > PARITY_TOL
