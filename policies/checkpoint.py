"""The policy file format shared by training, evaluation, the agents and the exporter.

A policy is ``<name>.pt`` (torch.save of a plain dict, loadable with weights_only=True)
plus a sidecar ``<name>.json`` holding the same metadata for humans and tools::

    {"format": "uavbridge-td3-policy/1", "obs_dim": int, "hidden": int,
     "actor": state_dict, "metadata": {...}}

metadata keys: obs_layout_version, obs_layout_hash, action_ranges, seed, env_steps,
train_wall_s, code_commit, command (and anything else training adds).

:func:`load_policy` only reads the file; it does not check the observation layout. Anything
that will fly or export a policy loads it through :func:`deploy.artifact.load_policy_artifact`
(or ``load_leader_controller``), which refuses a checkpoint without ``obs_layout_hash``, with
another layout's hash, an unknown layout version or another input width.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from policies.networks import LeaderPolicy

FORMAT = "uavbridge-td3-policy/1"


class PolicyFileError(ValueError):
    """A policy file is missing, corrupt or of another format (one-line message)."""


def save_policy(path: str | Path, policy: LeaderPolicy, metadata: dict[str, Any]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    hidden = policy.net[0].out_features
    blob = {"format": FORMAT, "obs_dim": policy.obs_dim, "hidden": hidden,
            "actor": {k: v.detach().cpu() for k, v in policy.state_dict().items()}, "metadata": metadata}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    path.with_suffix(".json").write_text(json.dumps({"format": FORMAT, "obs_dim": policy.obs_dim, "hidden": hidden,
                                                     **metadata}, indent=2, sort_keys=True) + "\n")
    return path


def load_policy(path: str | Path) -> tuple[LeaderPolicy, dict[str, Any]]:
    path = Path(path)
    if not path.is_file():
        raise PolicyFileError(f"{path}: no such policy file")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise PolicyFileError(f"{path}: not a readable policy file ({type(exc).__name__})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise PolicyFileError(f"{path}: not a {FORMAT} file")
    try:
        policy = LeaderPolicy(int(blob["obs_dim"]), hidden=int(blob["hidden"]))
        policy.load_state_dict(blob["actor"])
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        raise PolicyFileError(f"{path}: policy weights do not fit the network ({str(exc).splitlines()[0][:80]})") from None
    policy.eval()
    return policy, dict(blob.get("metadata", {}))
