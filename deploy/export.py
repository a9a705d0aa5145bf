"""Export the leader policy for the flight computer — ALL export code lives here, so a
``torch.export``/ExecuTorch path can be added next to the two below.

Every artefact computes the same documented function (the *leader gains*)::

    forward(obs: float32[B, D]) -> float32[B, 4] = (k_att, k_rep, cos θ, sin θ)

with the observation normalisation and the action → physical-gain mapping inside
(:meth:`policies.networks.LeaderPolicy.gains`; D = the layout's width, 21 for the paper's
s_t). B is dynamic. Artefacts written by :func:`export_policy` into one folder:

- ``leader.ts``   TorchScript (``torch.jit.script`` of :class:`LeaderGains`, frozen,
  ``torch.jit.optimize_for_inference``); metadata as ``_extra_files["metadata.json"]``.
- ``leader.onnx`` ONNX (``torch.onnx.export(dynamo=True)``: the torch.export-based
  exporter; torch 2.13's legacy TorchScript-based one still runs but is deprecated and
  traces the input-shape check as a constant); weights inside the file, dynamic batch
  axis ``batch``; the same metadata JSON in the model's ``metadata_props["uavbridge"]``.
- ``manifest.json`` SHA-256 and size of each file, plus the metadata and parity figures.

This module only writes. What an artefact is (file names, metadata keys, manifest, hashes)
and every check a load makes live in :mod:`deploy.artifact`, which this module re-loads
each written file through; it does not import :mod:`deploy.loader`.

PyTorch 2.13 marks TorchScript deprecated and warns on every ``torch.jit`` call; the
warning is silenced only around the calls made here on purpose (:func:`quiet_jit`).
"""

from __future__ import annotations

import json
import logging
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

# the artefact format, hashes, manifest, metadata and the loader's checks live in
# deploy.artifact; names re-exported here are the ones callers imported from deploy.export
from deploy.artifact import (ARTIFACT_FORMAT, EXPORT_KINDS, FILE_NAMES, INPUT_NAME, MANIFEST_FORMAT, MANIFEST_NAME,
                             META_KEY, ONNX_META_KEY, ONNX_NAME, OUTPUT_NAME, SIGNATURE, TS_NAME, ArtifactError,
                             artifact_metadata, code_commit, load_policy_artifact, manifest_entry,
                             onnx_weights_sha256, quiet_jit, sha256_file, write_manifest)

log = logging.getLogger(__name__)

FORMATS = EXPORT_KINDS
#: the parity bound of the issue, on the range-normalised gains (see :func:`parity`)
PARITY_TOL = 1e-5
#: float32 ulps of 1 that the deflection direction may differ by, over |(1 + ã3, ã4)|
CONDITION_ULPS = 4


class LeaderGains(nn.Module):
    """The exported function: physical gains of a :class:`policies.networks.LeaderPolicy`."""

    def __init__(self, policy: nn.Module, obs_dim: int):
        super().__init__()
        self.policy = policy
        self.obs_dim = obs_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """obs float32 (B, D) -> (B, 4) = (k_att, k_rep, cos θ, sin θ)."""
        if obs.dim() != 2 or obs.size(1) != self.obs_dim:
            raise ValueError("leader gains: obs must be float32 [B, D] with D = the layout width")
        return self.policy.gains(obs)


def export_torchscript(policy: nn.Module, meta: dict[str, Any], path: str | Path) -> Path:
    """Script, freeze and optimise :class:`LeaderGains`; embed ``meta`` as _extra_files."""
    path = Path(path)
    module = LeaderGains(policy, int(policy.obs_dim)).eval()
    with quiet_jit(), torch.no_grad():
        scripted = torch.jit.script(module)
        frozen = torch.jit.optimize_for_inference(torch.jit.freeze(scripted))
        tmp = path.with_name(path.name + ".tmp")
        torch.jit.save(frozen, str(tmp), _extra_files={META_KEY: json.dumps(meta, sort_keys=True)})
    tmp.replace(path)
    return path


def export_onnx(policy: nn.Module, meta: dict[str, Any], path: str | Path) -> Path:
    """ONNX of :class:`LeaderGains` with a dynamic batch axis, weights inside the file."""
    try:
        import onnx
        import onnxscript  # noqa: F401  (torch.onnx's dynamo exporter needs it)
    except ImportError:
        raise RuntimeError("ONNX export needs the 'onnx' extra (onnx, onnxscript): pip install 'uavbridge[onnx]'") from None

    path = Path(path)
    module = LeaderGains(policy, int(policy.obs_dim)).eval()
    example = (torch.zeros(2, int(policy.obs_dim)),)
    noisy = [logging.getLogger(n) for n in ("torch.onnx", "onnxscript", "onnx_ir")]
    levels = [lg.level for lg in noisy]
    try:
        for lg in noisy:  # per-pass INFO lines and "torchvision is not installed" on every export
            lg.setLevel(logging.ERROR)
        with warnings.catch_warnings(), torch.no_grad():
            # torch 2.13's exporter trips pytree's own FutureWarning about LeafSpec
            warnings.filterwarnings("ignore", message=r".*LeafSpec.*", category=FutureWarning)
            program = torch.onnx.export(module, example, None, input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                                        dynamic_shapes={"obs": {0: torch.export.Dim("batch")}},
                                        dynamo=True, external_data=False, verbose=False, optimize=True)
    finally:
        for lg, lv in zip(noisy, levels):
            lg.setLevel(lv)
    proto = program.model_proto
    meta = dict(meta, weights_sha256=onnx_weights_sha256(proto))
    entry = proto.metadata_props.add()
    entry.key, entry.value = ONNX_META_KEY, json.dumps(meta, sort_keys=True)
    proto.doc_string = meta["signature"]
    onnx.checker.check_model(proto)
    tmp = path.with_name(path.name + ".tmp")
    onnx.save_model(proto, str(tmp))
    tmp.replace(path)
    return path


def random_observations(policy: nn.Module, n: int, seed: int) -> np.ndarray:
    """float32 (n, D) around the policy's own normalisation: mean + 3·std·N(0, 1)."""
    rng = np.random.default_rng(seed)
    mean = policy.obs_mean.detach().cpu().numpy()
    std = policy.obs_std.detach().cpu().numpy()
    return (mean + 3.0 * std * rng.standard_normal((n, mean.shape[0]))).astype(np.float32)


def range_scale(gain_ranges: dict[str, list[float]]) -> np.ndarray:
    """(4,) divisors that put every gain column on the action's scale: k_att and k_rep by
    their range span, cos θ and sin θ by 1."""
    return np.array([gain_ranges["k_att"][1] - gain_ranges["k_att"][0],
                     gain_ranges["k_rep"][1] - gain_ranges["k_rep"][0], 1.0, 1.0])


def deflection_norm(policy: nn.Module, obs: np.ndarray) -> np.ndarray:
    """(B,) |(1 + ã3, ã4)| of the eager policy's actions: how well float32 can resolve the
    deflection direction (cos θ, sin θ) = (1 + ã3, ã4) / |(1 + ã3, ã4)| at each observation."""
    with torch.no_grad():
        a = policy(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))).clamp(-1.0, 1.0).double().numpy()
    return np.hypot(1.0 + a[:, 2], a[:, 3])


def parity(reference: np.ndarray, other: np.ndarray, gain_ranges: dict[str, list[float]],
           deflection: np.ndarray | None = None) -> dict[str, float]:
    """Compare two (B, 4) gain arrays against the issue's 1e-5 bound.

    ``max_abs_*``: per column, physical units. ``max_scaled``: k_att and k_rep divided by
    their range span (k_rep ∈ [50, 300] in float32 has a resolution of 3.05e-5 above 256, so
    1e-5 *absolute* is below float32's own rounding there; 1e-5 of the range is 1e-5 of the
    action), cos θ and sin θ as they are. ``max_ratio``: ``max_scaled`` over the per-entry
    bound ``PARITY_TOL + CONDITION_ULPS·eps32 / |(1 + ã3, ã4)|`` for cos θ and sin θ (just
    PARITY_TOL for the gains): where the action saturates at ã3 → -1 the direction comes from
    the cancellation 1 + ã3 and even the eager float32 result is only that accurate (pass
    ``deflection`` = :func:`deflection_norm`; without it every row is taken as well
    conditioned). ``ill_conditioned``: rows whose bound exceeds 1.1·PARITY_TOL;
    ``max_scaled_well_conditioned``: ``max_scaled`` over the others. Pass: max_ratio <= 1.
    """
    d = np.abs(np.asarray(reference, np.float64) - np.asarray(other, np.float64))
    cols = ("k_att", "k_rep", "cos_theta", "sin_theta")
    out = {f"max_abs_{c}": float(d[:, i].max(initial=0.0)) for i, c in enumerate(cols)}
    scaled = d / range_scale(gain_ranges)
    out["max_scaled"] = float(scaled.max(initial=0.0))
    n = np.ones(d.shape[0]) if deflection is None else np.maximum(np.asarray(deflection, np.float64), 1e-12)
    extra = CONDITION_ULPS * float(np.finfo(np.float32).eps) / n
    bound = np.full(d.shape, PARITY_TOL)
    bound[:, 2:] += extra[:, None]
    out["max_ratio"] = float((scaled / bound).max(initial=0.0))
    well = PARITY_TOL + extra <= 1.1 * PARITY_TOL
    out["ill_conditioned"] = int(np.sum(~well))
    out["max_scaled_well_conditioned"] = float(scaled[well].max(initial=0.0))
    return out


@dataclass
class ExportResult:
    out_dir: Path
    files: dict[str, Path]
    manifest: dict[str, Any]
    parity: dict[str, dict[str, float]] = field(default_factory=dict)


def export_policy(policy_path: str | Path, out_dir: str | Path, formats: tuple[str, ...] = FORMATS,
                  verify_samples: int = 10_000, seed: int = 0) -> ExportResult:
    """Export a checkpoint (checked against the running layout first) into ``out_dir``.

    Each artefact is re-loaded through :func:`deploy.artifact.load_policy_artifact` (every
    check a flight load makes) and compared with the eager policy on ``verify_samples``
    random observations; a difference above the bound of :func:`parity` fails the export.
    Raises ``ArtifactError``.
    """
    unknown = [f for f in formats if f not in FORMATS]
    if unknown or not formats:
        raise ArtifactError(f"unknown export format(s) {unknown or formats} (one of {', '.join(FORMATS)})")
    policy_path = Path(policy_path)
    source = load_policy_artifact(policy_path)  # refuses a foreign layout before anything is written
    if source.kind != "checkpoint":
        raise ArtifactError(f"{policy_path}: export needs a .pt checkpoint, not a {source.kind} artefact")
    policy = source.module
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    writers = {"torchscript": export_torchscript, "onnx": export_onnx}
    files: dict[str, Path] = {}
    for fmt in formats:
        meta = artifact_metadata(policy, source.metadata, fmt, policy_path)
        name = FILE_NAMES[fmt]
        try:
            files[name] = writers[fmt](policy, meta, out_dir / name)
        except RuntimeError as exc:
            raise ArtifactError(f"{fmt} export failed: {str(exc).splitlines()[0][:200]}") from None
        log.info("wrote %s", out_dir / name)
    report: dict[str, dict[str, float]] = {}
    if verify_samples > 0:
        obs = random_observations(policy, verify_samples, seed)
        with torch.no_grad():  # the exported module's own eager forward pass is the reference
            ref = policy.gains(torch.from_numpy(obs)).numpy()
        norm = deflection_norm(policy, obs)
        for name, p in files.items():
            got = load_policy_artifact(p, verify_manifest=False).gains(obs)
            report[name] = parity(ref, got, meta["gain_ranges"], norm)
            if not report[name]["max_ratio"] <= 1.0:
                raise ArtifactError(f"{name}: parity check failed vs the eager policy (max diff "
                                    f"{report[name]['max_ratio']:.3g}x the bound of {PARITY_TOL:g})")
    common = {k: v for k, v in artifact_metadata(policy, source.metadata, "", policy_path).items() if k != "kind"}
    manifest = write_manifest(out_dir, files, common, {"samples": verify_samples, "seed": seed,
                                                       "tolerance_range_normalised": PARITY_TOL, **report})
    files[MANIFEST_NAME] = out_dir / MANIFEST_NAME
    return ExportResult(out_dir, files, manifest, report)


__all__ = ["ARTIFACT_FORMAT", "MANIFEST_FORMAT", "TS_NAME", "ONNX_NAME", "MANIFEST_NAME", "META_KEY", "ONNX_META_KEY",
           "INPUT_NAME", "OUTPUT_NAME", "FORMATS", "SIGNATURE", "PARITY_TOL", "CONDITION_ULPS", "ArtifactError",
           "LeaderGains", "quiet_jit", "code_commit", "sha256_file", "manifest_entry", "artifact_metadata",
           "onnx_weights_sha256", "export_torchscript", "export_onnx", "random_observations", "range_scale",
           "deflection_norm", "parity", "ExportResult", "export_policy"]
