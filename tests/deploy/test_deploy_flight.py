"""The leader flies each artefact on the 200-scenario validation set; outcomes must agree.

Closed-loop flight amplifies rounding: over up to 800 steps a 1-ulp change of one gain can
move an episode across a knife edge (e.g. success at step 542 vs a timeout). The test
therefore measures which scenarios are knife edges — those whose outcome changes when the
eager policy's gains are nudged by one float32 ulp (three nudges) — and requires every
artefact to reproduce the eager outcome on every other scenario, with few knife edges.
"""

from __future__ import annotations

import numpy as np
import pytest

from deploy.loader import load_policy_artifact
from uavbridge.config import DEFAULT
from uavbridge.models.metrics import COLLISION, SUCCESS
from uavbridge.policy_leader import PolicyController
from uavbridge.scenario import generate
from uavbridge.sim import run_episodes


def fly(gains_fn, layout_version: str, scenarios) -> np.ndarray:
    return run_episodes(scenarios, PolicyController(gains_fn, DEFAULT, layout_version), DEFAULT).outcome


def nudged(fn, mode: str, seed: int = 0):
    rng = np.random.default_rng(seed)

    def g(obs: np.ndarray) -> np.ndarray:
        out = fn(obs)
        if mode == "up":
            return np.nextafter(out, np.float32(np.inf))
        if mode == "down":
            return np.nextafter(out, np.float32(-np.inf))
        return np.where(rng.random(out.shape) < 0.5, np.nextafter(out, np.float32(np.inf)),
                        np.nextafter(out, np.float32(-np.inf))).astype(np.float32)

    return g


@pytest.mark.expensive
def test_validation_outcomes_agree_for_every_artefact(exported, shipped_exported):
    art = shipped_exported or exported
    scenarios = generate("validation", 200, seed=0)
    eager = load_policy_artifact(art.checkpoint)
    ref = fly(eager.gains, eager.layout_version, scenarios)
    knife = np.zeros(len(scenarios), bool)
    for mode, seed in (("up", 0), ("down", 0), ("random", 1)):
        knife |= fly(nudged(eager.gains, mode, seed), eager.layout_version, scenarios) != ref
    assert knife.sum() <= 10, f"{knife.sum()} knife-edge scenarios: the comparison would say little"
    for path in (art.ts, art.onnx):
        pol = load_policy_artifact(path)
        got = fly(pol.gains, pol.layout_version, scenarios)
        differ = np.flatnonzero(got != ref)
        unexplained = differ[~knife[differ]]
        assert unexplained.size == 0, (f"{path.name}: outcome differs from eager on non-knife-edge scenarios "
                                       f"{unexplained.tolist()} (eager {ref[unexplained].tolist()}, got {got[unexplained].tolist()})")
        for code in (SUCCESS, COLLISION):
            assert abs(int(np.sum(got == code)) - int(np.sum(ref == code))) <= int(knife.sum())
