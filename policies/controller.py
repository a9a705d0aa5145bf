"""``load_controller``: a policy file (or the shipped policy) as a LeaderController.

Used by ``uavbridge eval --controller td3-apf [--policy FILE]``. A thin wrapper over
:func:`deploy.artifact.load_leader_controller`, so a .pt goes through exactly the checks a
.ts or .onnx does (layout version known, layout hash equal to this build's, width) and the
refusal is one line. ``controller_from_policy`` wraps an in-memory actor (training's
periodic evaluation) in the same numpy :class:`uavbridge.policy_leader.PolicyController`.
"""

from __future__ import annotations

import numpy as np
import torch

from deploy.artifact import ArtifactError, load_leader_controller, shipped_policy
from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.policy_leader import PolicyController

SHIPPED = shipped_policy()


def torch_gains_fn(actor: torch.nn.Module):
    """gains_fn of a LeaderPolicy: obs (B, D) float32 numpy -> (B, 4) physical gains."""

    def gains(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return actor.gains(torch.as_tensor(np.asarray(obs, dtype=np.float32))).numpy().astype(float)

    return gains


def controller_from_policy(actor: torch.nn.Module, layout: str, cfg: Config) -> PolicyController:
    return PolicyController(torch_gains_fn(actor), cfg, layout)


def load_controller(path: str | None, cfg: Config) -> PolicyController:
    """The shipped policy (path None) or a .pt/.ts/.onnx policy file as a td3-apf
    controller; a refusal is a one-line UserError (the CLI's error type)."""
    try:
        return load_leader_controller(path, cfg)
    except ArtifactError as exc:
        raise UserError(str(exc)) from None


__all__ = ["load_controller", "controller_from_policy", "torch_gains_fn", "SHIPPED"]
