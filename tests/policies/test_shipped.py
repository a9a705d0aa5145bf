"""The shipped policy loads, matches this build's observation table, and reaches the
goal of `symmetric-trap`, where plain APF deadlocks."""

import json

import numpy as np

from uavbridge.leader import ApfController
from uavbridge.models.metrics import SUCCESS, TIMEOUT
from uavbridge.observation import get_layout
from uavbridge.scenario import builtin
from uavbridge.sim import run_episodes

from policies.controller import SHIPPED, load_controller


def test_shipped_metadata_matches_build():
    meta = json.loads(SHIPPED.with_suffix(".json").read_text())
    lay = get_layout(meta["obs_layout_version"])
    assert meta["obs_layout_hash"] == lay.hash and meta["obs_dim"] == lay.dim
    for key in ("action_ranges", "seed", "env_steps", "train_wall_s", "code_commit", "command"):
        assert key in meta
    assert meta["train_wall_s"] <= 3600


def test_shipped_policy_escapes_symmetric_trap(cfg):
    sc = builtin("symmetric-trap")
    apf = run_episodes([sc], ApfController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default), cfg)
    assert apf.outcome[0] == TIMEOUT
    res = run_episodes([sc], load_controller(None, cfg), cfg, record=True)
    assert res.outcome[0] == SUCCESS
    gains = res.trace.arrays()["gains"][:, 0]
    # the policy really modulates the field (not a constant)
    assert np.ptp(gains[:, 2]) > 0.05 or np.ptp(gains[:, 1]) > 5.0
