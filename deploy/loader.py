"""Load a leader policy from a checkpoint (``.pt``), TorchScript (``.ts``) or ONNX
(``.onnx``) artefact behind one interface, refusing anything that must not fly::

    pol = load_policy_artifact("leader.onnx")
    gains = pol.gains(obs)          # float32 (B, D) -> float32 (B, 4) = (k_att, k_rep, cos θ, sin θ)

Refused with a one-line :class:`ArtifactError`: a missing, truncated or corrupted file
(including one whose SHA-256 disagrees with the ``manifest.json`` beside it), a file with
no uavbridge metadata, and — above all — a policy whose observation-layout version is
unknown to the running code, whose layout table hash differs from the running code's, or
whose input width differs from the layout's.

Only the ``.pt`` path imports ``policies`` (the network definition); ``.ts`` needs torch
alone and ``.onnx`` needs onnxruntime alone (plus ``onnx`` for the weight checksum).
"""

from __future__ import annotations

import hashlib
import json
import logging
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from deploy.layout import UnknownLayoutError, current_layout

log = logging.getLogger(__name__)

KINDS = {".pt": "checkpoint", ".ts": "torchscript", ".onnx": "onnx"}


class ArtifactError(ValueError):
    """A policy artefact is unreadable or must not fly here (one-line message)."""


@dataclass
class LoadedPolicy:
    """A loaded, layout-checked leader policy. ``module`` is the eager LeaderPolicy (.pt),
    the TorchScript module (.ts) or the onnxruntime session (.onnx)."""

    path: Path
    kind: str
    metadata: dict[str, Any]
    obs_dim: int
    module: Any = field(repr=False)
    _run: Callable[[np.ndarray], np.ndarray] = field(repr=False)

    @property
    def layout_version(self) -> str:
        return str(self.metadata["obs_layout_version"])

    @property
    def layout_hash(self) -> str:
        return str(self.metadata["obs_layout_hash"])

    def gains(self, obs: np.ndarray) -> np.ndarray:
        """float32 (B, D) observations -> float32 (B, 4) = (k_att, k_rep, cos θ, sin θ)."""
        x = np.require(np.asarray(obs, dtype=np.float32), requirements=["C", "W"])
        if x.ndim != 2 or x.shape[1] != self.obs_dim:
            raise ValueError(f"{self.path.name}: observations must be (B, {self.obs_dim}), got {x.shape}")
        return np.asarray(self._run(x), dtype=np.float32)


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:120]}" if text else type(exc).__name__


def onnx_weights_sha256(model: Any) -> str:
    """SHA-256 of the ONNX graph (nodes, constants and initializers, not the metadata), so a
    corrupted weight that still parses is caught even without a manifest."""
    return hashlib.sha256(model.graph.SerializeToString(deterministic=True)).hexdigest()


def check_layout(path: Path, meta: dict[str, Any], obs_dim: int) -> None:
    """Refuse a policy built for another observation layout than the running code's."""
    version = meta.get("obs_layout_version")
    digest = meta.get("obs_layout_hash")
    if not version or not digest:
        raise ArtifactError(f"{path}: carries no observation-layout version/hash; refusing to fly it")
    try:
        cur = current_layout(str(version))
    except UnknownLayoutError as exc:
        raise ArtifactError(f"{path}: {exc}; refusing to fly it") from None
    if str(digest) != cur.hash:
        raise ArtifactError(f"{path}: observation layout {version!r} hash {str(digest)[:12]} differs from this code's "
                            f"{cur.hash[:12]} (layout changed since training); refusing to fly it")
    if obs_dim != cur.dim:
        raise ArtifactError(f"{path}: takes {obs_dim}-wide observations but layout {version!r} is {cur.dim} wide; "
                            "refusing to fly it")


def _check_zip(path: Path) -> None:
    """.pt and .ts files are zip archives whose members carry CRC-32s; torch does not check
    them on load, so a flipped weight byte would load silently. Check them here."""
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except Exception as exc:  # BadZipFile, OSError, EOFError, UnicodeDecodeError, struct.error, ...
        raise ArtifactError(f"{path}: truncated or corrupted archive ({_one_line(exc)})") from None
    if bad is not None:
        raise ArtifactError(f"{path}: corrupted archive (CRC mismatch in {bad})")


def _check_manifest(path: Path) -> None:
    """If a manifest.json beside ``path`` lists it, its SHA-256 must match."""
    from deploy.export import MANIFEST_NAME, sha256_file

    mpath = path.parent / MANIFEST_NAME
    if not mpath.is_file():
        return
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
        entry = manifest["files"].get(path.name)
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        raise ArtifactError(f"{mpath}: unreadable export manifest") from None
    if entry is None:
        return
    if sha256_file(path) != entry.get("sha256"):
        raise ArtifactError(f"{path}: SHA-256 differs from {MANIFEST_NAME} (corrupted or modified file)")


def _load_checkpoint(path: Path) -> tuple[dict[str, Any], int, Any, Callable[[np.ndarray], np.ndarray]]:
    import torch

    from policies.checkpoint import PolicyFileError, load_policy

    try:
        policy, meta = load_policy(path)
    except PolicyFileError as exc:
        raise ArtifactError(str(exc)) from None

    def run(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return policy.gains(torch.from_numpy(x)).numpy()

    return meta, int(policy.obs_dim), policy, run


def _load_torchscript(path: Path) -> tuple[dict[str, Any], int, Any, Callable[[np.ndarray], np.ndarray]]:
    import torch

    from deploy.export import ARTIFACT_FORMAT, META_KEY, quiet_jit

    extra = {META_KEY: ""}
    try:
        with quiet_jit():
            module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except Exception as exc:  # torch raises RuntimeError/ValueError/... for corrupt archives
        raise ArtifactError(f"{path}: not a readable TorchScript artefact ({_one_line(exc)})") from None
    meta = _parse_meta(path, extra[META_KEY], ARTIFACT_FORMAT)

    def run(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return module(torch.from_numpy(x)).numpy()

    return meta, int(meta["obs_dim"]), module, run


def _load_onnx(path: Path, threads: int) -> tuple[dict[str, Any], int, Any, Callable[[np.ndarray], np.ndarray]]:
    from deploy.export import ARTIFACT_FORMAT, INPUT_NAME, ONNX_META_KEY

    try:
        import onnx
        import onnxruntime as ort
    except ImportError:
        raise ArtifactError(f"{path}: loading ONNX needs onnx + onnxruntime (pip install 'uavbridge[onnx]')") from None
    try:
        model = onnx.load_model(str(path))
        onnx.checker.check_model(model)
    except Exception as exc:  # protobuf DecodeError, ValidationError, ...
        raise ArtifactError(f"{path}: not a readable ONNX artefact ({_one_line(exc)})") from None
    props = {p.key: p.value for p in model.metadata_props}
    meta = _parse_meta(path, props.get(ONNX_META_KEY, ""), ARTIFACT_FORMAT)
    if meta.get("weights_sha256") != onnx_weights_sha256(model):
        raise ArtifactError(f"{path}: weight checksum mismatch (corrupted or modified file)")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        sess = ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise ArtifactError(f"{path}: ONNX Runtime cannot run it ({_one_line(exc)})") from None

    def run(x: np.ndarray) -> np.ndarray:
        return sess.run(None, {INPUT_NAME: x})[0]

    return meta, int(meta["obs_dim"]), sess, run


def _parse_meta(path: Path, text: str, fmt: str) -> dict[str, Any]:
    try:
        meta = json.loads(text) if text else None
    except ValueError:
        meta = None
    if not isinstance(meta, dict) or meta.get("format") != fmt or not isinstance(meta.get("obs_dim"), int):
        raise ArtifactError(f"{path}: carries no {fmt} metadata (not exported by `uavbridge export`?)")
    return meta


def load_policy_artifact(path: str | Path, verify_manifest: bool = True, onnx_threads: int = 1) -> LoadedPolicy:
    """Load ``path`` (.pt / .ts / .onnx), check it against the running observation layout.

    ``onnx_threads``: ONNX Runtime intra-op threads (1 = lowest batch-1 latency). TorchScript
    and checkpoints use torch's global thread setting (``torch.set_num_threads``)."""
    path = Path(path)
    kind = KINDS.get(path.suffix.lower())
    if kind is None:
        raise ArtifactError(f"{path}: unknown policy artefact type (expected {', '.join(KINDS)})")
    if not path.is_file():
        raise ArtifactError(f"{path}: no such policy file")
    if verify_manifest:
        _check_manifest(path)
    if kind != "onnx":
        _check_zip(path)
    if kind == "checkpoint":
        meta, dim, module, run = _load_checkpoint(path)
    elif kind == "torchscript":
        meta, dim, module, run = _load_torchscript(path)
    else:
        meta, dim, module, run = _load_onnx(path, onnx_threads)
    check_layout(path, meta, dim)
    log.debug("loaded %s policy %s (layout %s)", kind, path, meta.get("obs_layout_version"))
    return LoadedPolicy(path, kind, meta, dim, module, run)
