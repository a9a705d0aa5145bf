"""The leader flies each artefact on the 200-scenario validation set; outcomes must agree.

Closed-loop flight amplifies rounding: over up to 800 steps a 1-ulp change of one gain can
move an episode across a knife edge (e.g. success at step 542 vs a timeout). The test
therefore measures which scenarios are knife edges — those whose outcome changes when the
eager policy's gains are nudged by float32 ulps (one ulp up, down, at random; and twice at
random by up to 16 ulps; twice by uniform noise of the parity bound's size: 1e-5 of each
gain's range, 3e-5 on the direction) — and requires every
artefact to reproduce the eager outcome on every other scenario, with few knife edges.

All variants fly in ONE batched offline-simulator run (the validation set repeated once per
variant; rows are independent), which costs far less than one run per variant.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deploy.artifact import load_policy_artifact
from uavbridge.config import DEFAULT
from uavbridge.models.metrics import COLLISION, SUCCESS
from uavbridge.policy_leader import PolicyController
from uavbridge.scenario import generate
from uavbridge.sim import run_episodes


def nudged(fn, mode: str, seed: int = 0, ulps: int = 1):
    """``fn``'s gains moved by float32 ulps: all up, all down (one ulp), or each at random by
    up to ``ulps`` ulps either way (the size of an artefact's measured parity difference)."""
    rng = np.random.default_rng(seed)

    def g(obs: np.ndarray) -> np.ndarray:
        out = fn(obs)
        if mode == "bound":  # uniform noise of the size the parity bound allows
            tol = np.array([1e-5 * 1.2, 1e-5 * 250.0, 3e-5, 3e-5], np.float32)
            return (out + rng.uniform(-1.0, 1.0, out.shape).astype(np.float32) * tol).astype(np.float32)
        if mode == "random" and ulps > 1:
            k = rng.integers(-ulps, ulps + 1, size=out.shape)
            return (out + k * np.spacing(out)).astype(np.float32)
        up, down = np.nextafter(out, np.float32(np.inf)), np.nextafter(out, np.float32(-np.inf))
        if mode == "up":
            return up
        if mode == "down":
            return down
        return np.where(rng.random(out.shape) < 0.5, up, down).astype(np.float32)

    return g


def fly_variants(fns: list, layout_version: str, scenarios) -> np.ndarray:
    """(len(fns), len(scenarios)) outcome codes, every variant in one batched run."""
    n = len(scenarios)
    ctl = PolicyController(None, DEFAULT, layout_version)

    def blockwise(obs: np.ndarray) -> np.ndarray:
        # run_episodes steps only the rows still flying (ctl.row_ids); a forward pass's last bits
        # may depend on the batch's size and a row's place in it (BLAS, ONNX Runtime), so each
        # variant still gets its whole block of n rows, at their places, those that ended as zeros
        whole = np.zeros((len(fns) * n, obs.shape[1]), obs.dtype)
        whole[ctl.row_ids] = obs
        return np.concatenate([f(whole[i * n:(i + 1) * n]) for i, f in enumerate(fns)])[ctl.row_ids]

    ctl.gains_fn = blockwise
    res = run_episodes(scenarios * len(fns), ctl, DEFAULT)
    return res.outcome.reshape(len(fns), n)


@pytest.mark.expensive
@pytest.mark.timeout(1800)  # ~50 s quiet; it took 295 s of a loaded CI run at 04c0a4a
def test_validation_outcomes_agree_for_every_artefact(exported, shipped_exported):
    art = shipped_exported or exported
    scenarios = generate("validation", 200, seed=0)
    pt = load_policy_artifact(art.checkpoint)
    arts = {p.name: load_policy_artifact(p).gains for p in (art.ts, art.onnx)}
    arts[art.checkpoint.name] = pt.gains  # the row-invariant numpy actor a .pt flies with

    def eager(obs: np.ndarray) -> np.ndarray:  # the exported torch module's own forward pass
        with torch.no_grad():
            return pt.module.gains(torch.from_numpy(np.ascontiguousarray(obs, np.float32))).numpy()

    fns = [eager, nudged(eager, "up"), nudged(eager, "down"), nudged(eager, "random", 1),
           nudged(eager, "random", 2, ulps=16), nudged(eager, "bound", 3), nudged(eager, "bound", 4)]
    out = fly_variants(fns + list(arts.values()), pt.layout_version, scenarios)
    ref = out[0]
    knife = np.any(out[1:len(fns)] != ref, axis=0)
    assert knife.sum() <= 20, f"{knife.sum()} knife-edge scenarios: the comparison would say little"
    for name, got in zip(arts, out[len(fns):]):
        differ = np.flatnonzero(got != ref)
        unexplained = differ[~knife[differ]]
        assert unexplained.size == 0, (f"{name}: outcome differs from eager on non-knife-edge scenarios "
                                       f"{unexplained.tolist()} (eager {ref[unexplained].tolist()}, got {got[unexplained].tolist()})")
        for code in (SUCCESS, COLLISION):
            assert abs(int(np.sum(got == code)) - int(np.sum(ref == code))) <= int(knife.sum())
