"""``load_controller``: a policy file (or the shipped policy) as a LeaderController.

Used by ``uavbridge eval --controller td3-apf [--policy FILE]``. The controller is the
numpy :class:`uavbridge.policy_leader.PolicyController` fed by the torch actor's
``gains`` — the same observation code the flying leader runs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.leader import LeaderController
from uavbridge.observation import LAYOUTS, get_layout
from uavbridge.policy_leader import PolicyController

from policies.checkpoint import PolicyFileError, load_policy

SHIPPED = Path(__file__).resolve().parent / "shipped" / "leader.pt"


def torch_gains_fn(actor: torch.nn.Module):
    """gains_fn of a LeaderPolicy: obs (B, D) float32 numpy -> (B, 4) physical gains."""

    def gains(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return actor.gains(torch.as_tensor(np.asarray(obs, dtype=np.float32))).numpy().astype(float)

    return gains


def controller_from_policy(actor: torch.nn.Module, layout: str, cfg: Config) -> PolicyController:
    return PolicyController(torch_gains_fn(actor), cfg, layout)


def load_controller(path: str | None, cfg: Config) -> LeaderController:
    """The shipped policy (path None) or a .pt policy file as a td3-apf controller."""
    p = SHIPPED if path is None else Path(path)
    try:
        actor, meta = load_policy(p)
    except PolicyFileError as exc:
        raise UserError(str(exc)) from None
    version = meta.get("obs_layout_version")
    if version not in LAYOUTS:
        raise UserError(f"{p}: unknown observation layout {version!r} (this build knows {', '.join(LAYOUTS)})")
    lay = get_layout(version)
    if meta.get("obs_layout_hash") not in (None, lay.hash):
        raise UserError(f"{p}: observation layout {version} hash differs from this build's table")
    if actor.obs_dim != lay.dim:
        raise UserError(f"{p}: policy takes {actor.obs_dim} inputs, layout {version} has {lay.dim}")
    return controller_from_policy(actor, version, cfg)


__all__ = ["load_controller", "controller_from_policy", "torch_gains_fn", "SHIPPED"]
