"""Eager vs TorchScript vs ONNX on 10,000 random observations and on observations recorded
from offline-simulator flights.

The bound is the issue's 1e-5 (deploy.export.parity), applied to cos θ, sin θ and k_att as
they are and to k_rep on its range's scale (k_rep / (k_rep_max - k_rep_min)): k_rep ∈
[50, 300] in float32 has a resolution of 3.05e-5 above 256, so a 1-ulp rounding difference
(ONNX Runtime's GEMM, or torch's batch-1 kernels, sum in another order) already exceeds
1e-5 absolute. Where the action saturates at ã3 -> -1, (cos θ, sin θ) come from the
cancellation 1 + ã3 and the bound widens by 4 ulp / |(1 + ã3, ã4)|: even eager float32 is
no more accurate there. Every well-conditioned row is held to 1e-5 exactly.
"""

from __future__ import annotations

import numpy as np
import pytest

from deploy.export import PARITY_TOL, deflection_norm, export_policy, parity
from deploy.artifact import load_policy_artifact
from uavbridge.config import DEFAULT
from uavbridge.policy_leader import PolicyController
from uavbridge.scenario import generate
from uavbridge.sim import run_episodes

RANGES = {"k_att": [0.3, 1.5], "k_rep": [50.0, 300.0]}


def assert_parity(ref: np.ndarray, got: np.ndarray, what: str, norm: np.ndarray) -> dict:
    p = parity(ref, got, RANGES, norm)
    assert p["max_ratio"] <= 1.0, (what, p)
    assert p["max_scaled_well_conditioned"] <= PARITY_TOL, (what, p)
    assert p["max_abs_k_att"] <= PARITY_TOL, (what, p)
    assert p["max_abs_k_rep"] <= PARITY_TOL * (RANGES["k_rep"][1] - RANGES["k_rep"][0]), (what, p)
    return p


def eager(module, obs: np.ndarray) -> np.ndarray:
    """The checkpoint's torch module, its own float32 forward pass (what was exported)."""
    import torch

    with torch.no_grad():
        return module.gains(torch.from_numpy(np.ascontiguousarray(obs, np.float32))).numpy()


def all_gains(exported, obs: np.ndarray) -> dict[str, np.ndarray]:
    """checkpoint: torch's eager forward; pt: the row-invariant float64 actor a .pt flies
    with (uavbridge.inference); ts, onnx: the artefacts."""
    pt = load_policy_artifact(exported.checkpoint)
    out = {"checkpoint": eager(pt.module, obs), "pt": pt.gains(obs)}
    out.update({name: load_policy_artifact(getattr(exported, name)).gains(obs) for name in ("ts", "onnx")})
    return out


def assert_flight_actor(g: dict[str, np.ndarray], what: str, norm: np.ndarray) -> None:
    """The row-invariant actor (float64 sums, rounded once) against torch's float32 forward:
    the difference is torch's own float32 rounding of 256-term sums, not an export error,
    so it gets its own bound: 3x the artefacts' (measured: 1.7e-5 of the range on the
    shipped policy, 1.2x the artefact bound near the deflection corner)."""
    p = parity(g["checkpoint"], g["pt"], RANGES, norm)
    assert p["max_scaled_well_conditioned"] <= 3 * PARITY_TOL, (what, p)
    assert p["max_ratio"] <= 3.0, (what, p)


def norms(exported, obs: np.ndarray) -> np.ndarray:
    return deflection_norm(load_policy_artifact(exported.checkpoint).module, obs)


def test_parity_on_10000_random_observations(exported, layout, random_obs):
    obs = random_obs(layout.dim, 10_000, seed=11)
    g = all_gains(exported, obs)
    # the observations must reach the interesting parts of the mapping
    assert np.ptp(g["checkpoint"][:, 0]) > 0.3 and np.ptp(g["checkpoint"][:, 3]) > 0.3
    n = norms(exported, obs)
    assert_parity(g["checkpoint"], g["ts"], "torchscript", n)
    assert_parity(g["checkpoint"], g["onnx"], "onnx", n)
    assert_parity(g["ts"], g["onnx"], "torchscript vs onnx", n)
    assert_flight_actor(g, "row-invariant actor", n)


def test_parity_at_batch_one(exported, layout, random_obs):
    """What flies: one observation per call (other kernels than at large batches)."""
    obs = random_obs(layout.dim, 300, seed=12)
    pols = {n: load_policy_artifact(getattr(exported, n)) for n in ("checkpoint", "ts", "onnx")}
    rows = {n: np.concatenate([p.gains(obs[i:i + 1]) for i in range(len(obs))]) for n, p in pols.items()}
    n = norms(exported, obs)
    assert_parity(rows["checkpoint"], rows["ts"], "torchscript batch 1", n)
    assert_parity(rows["checkpoint"], rows["onnx"], "onnx batch 1", n)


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
    n = norms(exported, obs)
    assert_parity(g["checkpoint"], g["ts"], "torchscript on flight observations", n)
    assert_parity(g["checkpoint"], g["onnx"], "onnx on flight observations", n)
    assert_flight_actor(g, "row-invariant actor on flight observations", n)


def test_parity_of_the_shipped_policy(shipped_exported, layout, random_obs):
    assert shipped_exported is not None, "policies/shipped/leader.pt is missing: the build ships it"
    obs = random_obs(layout.dim, 10_000, seed=13)
    g = all_gains(shipped_exported, obs)
    n = norms(shipped_exported, obs)
    assert_parity(g["checkpoint"], g["ts"], "shipped torchscript", n)
    assert_parity(g["checkpoint"], g["onnx"], "shipped onnx", n)
    assert_flight_actor(g, "shipped row-invariant actor", n)


def test_parity_near_the_deflection_corner(make_checkpoint, tmp_path, layout, random_obs):
    """A policy that saturates ã3 at -1 (θ near ±90°, as trained policies do) puts
    (cos θ, sin θ) where float32 resolves them worst; the export's check and this one hold."""
    import torch

    from policies.checkpoint import load_policy, save_policy

    pol, meta = load_policy(make_checkpoint())
    with torch.no_grad():
        pol.net[4].weight[2].mul_(0.05)
        pol.net[4].bias[2] = -6.5  # tanh -> -0.999995: 1 + ã3 ~ 5e-6 by cancellation
        pol.net[4].weight[3].mul_(0.01)
    ckpt = save_policy(tmp_path / "corner.pt", pol, meta)
    res = export_policy(ckpt, tmp_path / "out", verify_samples=2000)
    obs = random_obs(layout.dim, 2000, seed=15)
    n = deflection_norm(pol, obs)
    assert np.mean(n < 0.05) > 0.1  # the corner is really exercised
    ref = eager(pol, obs)
    for name in ("leader.ts", "leader.onnx"):
        p = assert_parity(ref, load_policy_artifact(tmp_path / "out" / name).gains(obs), name, n)
        assert p["ill_conditioned"] > 0 and res.parity[name]["max_ratio"] <= 1.0


def test_parity_check_catches_a_real_difference(exported, layout, random_obs):
    """The bound is not vacuous: a one-step change of one weight breaks it."""
    obs = random_obs(layout.dim, 1000, seed=14)
    ref = load_policy_artifact(exported.checkpoint)
    g = eager(ref.module, obs)
    with __import__("torch").no_grad():
        ref.module.net[4].bias[1] += 1e-3
    bad = eager(ref.module, obs)
    assert parity(g, bad, RANGES, deflection_norm(ref.module, obs))["max_ratio"] > 1.0
