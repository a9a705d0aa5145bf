"""Load a leader policy (.pt checkpoint, .ts TorchScript or .onnx ONNX) behind one
interface, refusing anything that must not fly::

    pol = load_policy_artifact("leader.onnx")
    gains = pol.gains(obs)          # float32 (B, D) -> float32 (B, 4) = (k_att, k_rep, cos θ, sin θ)
    ctl = load_leader_controller(None, cfg)   # the shipped policy as a PolicyController

The loading code and every check (manifest SHA-256, archive CRCs, ONNX weight checksum,
metadata, the observation-layout check) live in :mod:`deploy.artifact`; this module is its
long-standing import path and holds no code of its own. It does not import
:mod:`deploy.export`.
"""

from __future__ import annotations

from deploy.artifact import (KINDS, ArtifactError, LoadedPolicy, check_layout, load_leader_controller,
                             load_policy_artifact, onnx_weights_sha256)

__all__ = ["KINDS", "ArtifactError", "LoadedPolicy", "check_layout", "load_leader_controller",
           "load_policy_artifact", "onnx_weights_sha256"]
