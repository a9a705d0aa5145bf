"""The shipped policy loads through the artefact checks, matches this build's observation
table, flies the same in every format, and reaches the goal of `symmetric-trap`, where
plain APF deadlocks."""

import json

import numpy as np
import torch

from uavbridge.leader import ApfController
from uavbridge.models.metrics import SUCCESS, TIMEOUT
from uavbridge.observation import get_layout
from uavbridge.scenario import builtin
from uavbridge.sim import run_episodes

from deploy.artifact import load_leader_controller, load_policy_artifact, shipped_policy
from policies.controller import SHIPPED, load_controller


def test_shipped_metadata_matches_build():
    meta = json.loads(SHIPPED.with_suffix(".json").read_text())
    lay = get_layout(meta["obs_layout_version"])
    assert meta["obs_layout_hash"] == lay.hash and meta["obs_dim"] == lay.dim
    for key in ("action_ranges", "seed", "env_steps", "train_wall_s", "code_commit", "command"):
        assert key in meta
    assert meta["train_wall_s"] <= 3600


def test_shipped_checkpoint_itself_carries_the_layout_hash():
    """The .pt (not only its .json sidecar) carries this build's layout hash, so it passes
    the same check every artefact does."""
    assert SHIPPED == shipped_policy()
    blob = torch.load(SHIPPED, map_location="cpu", weights_only=True)
    lay = get_layout(blob["metadata"]["obs_layout_version"])
    assert blob["metadata"]["obs_layout_hash"] == lay.hash and blob["obs_dim"] == lay.dim
    pol = load_policy_artifact(SHIPPED)
    assert (pol.kind, pol.layout_hash, pol.obs_dim) == ("checkpoint", lay.hash, lay.dim)


def test_shipped_policy_escapes_symmetric_trap(cfg):
    sc = builtin("symmetric-trap")
    apf = run_episodes([sc], ApfController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default), cfg)
    assert apf.outcome[0] == TIMEOUT
    res = run_episodes([sc], load_controller(None, cfg), cfg, record=True)
    assert res.outcome[0] == SUCCESS
    gains = res.trace.arrays()["gains"][:, 0]
    # the policy really modulates the field (not a constant)
    assert np.ptp(gains[:, 2]) > 0.05 or np.ptp(gains[:, 1]) > 5.0


def test_shipped_policy_in_every_format_escapes_symmetric_trap(cfg, tmp_path):
    """The .pt, .ts and .onnx of the shipped policy, each through load_leader_controller,
    fly symmetric-trap to the goal and give the same gains on the observations the .pt
    flight built."""
    from deploy.export import export_policy

    res = export_policy(SHIPPED, tmp_path, verify_samples=0)
    paths = [SHIPPED, res.files["leader.ts"], res.files["leader.onnx"]]
    ctls = [load_leader_controller(str(p), cfg) for p in paths]
    seen: list[np.ndarray] = []
    eager = ctls[0].gains_fn

    def recording(obs):
        seen.append(np.array(obs, copy=True))
        return eager(obs)

    ctls[0].gains_fn = recording
    sc = builtin("symmetric-trap")
    for p, ctl in zip(paths, ctls):
        assert run_episodes([sc], ctl, cfg).outcome[0] == SUCCESS, p.name
    obs = np.concatenate(seen)
    ref = eager(obs)
    scale = np.array([1.2, 250.0, 1.0, 1.0])
    for p, ctl in zip(paths[1:], ctls[1:]):
        diff = np.abs(np.asarray(ctl.gains_fn(obs), float) - ref) / scale
        assert diff.max() <= 1e-5, (p.name, diff.max(axis=0))  # the parity bound, range-normalised
