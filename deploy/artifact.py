"""The leader-policy artefact: the ONE module that says what a policy file is, how it is
read, and whether it may fly here. :mod:`deploy.export` (writing) and :mod:`deploy.loader`
(the historical import path) both build on it and not on each other.

Formats, by suffix (:data:`KINDS`)::

    .pt    checkpoint   policies.checkpoint's torch.save dict (training's output)
    .ts    torchscript  frozen TorchScript of the gains function, metadata in _extra_files
    .onnx  onnx         ONNX of the gains function, metadata in metadata_props

Every artefact computes the leader gains::

    forward(obs: float32[B, D]) -> float32[B, 4] = (k_att, k_rep, cos θ, sin θ)

One entry for all three formats, and one for a ready leader controller::

    pol = load_policy_artifact("leader.onnx")        # or .ts, or .pt
    gains = pol.gains(obs)
    ctl = load_leader_controller(None, cfg)          # None = policies/shipped/leader.pt

Every file goes through the same checks, each refusal a one-line :class:`ArtifactError`:
the file exists and has a known suffix; its SHA-256 matches a ``manifest.json`` beside it
that lists it; a .pt/.ts archive's zip CRC-32s hold (torch does not check them); an .onnx
graph's ``weights_sha256`` holds; the metadata is there; and the layout check
(:func:`check_layout`): the layout version is known to this build, its hash equals this
build's ``uavbridge.observation.get_layout(version).hash``, and the input width equals the
layout's. A policy without a layout hash is refused in every format, .pt included.
Finally one zero observation goes through the loaded function (:func:`_probe`).

torch is imported only for .pt/.ts; .onnx needs onnx + onnxruntime (the ``onnx`` extra)
and never imports torch.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import subprocess
import warnings
import zipfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from uavbridge import observation
from uavbridge.inference import RowInvariantMLP

if TYPE_CHECKING:
    from uavbridge.config import Config
    from uavbridge.policy_leader import PolicyController

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------- formats

#: suffix -> kind
KINDS = {".pt": "checkpoint", ".ts": "torchscript", ".onnx": "onnx"}
#: the kinds `uavbridge export` writes (a .pt comes from training)
EXPORT_KINDS = ("torchscript", "onnx")
ARTIFACT_FORMAT = "uavbridge-leader-artifact/1"
MANIFEST_FORMAT = "uavbridge-export-manifest/1"
TS_NAME = "leader.ts"
ONNX_NAME = "leader.onnx"
MANIFEST_NAME = "manifest.json"
FILE_NAMES = {"torchscript": TS_NAME, "onnx": ONNX_NAME}
#: key of the metadata JSON in leader.ts's _extra_files and in leader.onnx's metadata_props
META_KEY = "metadata.json"
ONNX_META_KEY = "uavbridge"
INPUT_NAME = "obs"
OUTPUT_NAME = "gains"
SIGNATURE = ("forward(obs: float32[B, {dim}]) -> float32[B, 4] = (k_att, k_rep, cos theta, sin theta); "
             "obs in the layout {version}, normalisation and action->gain mapping inside, B dynamic")


class ArtifactError(ValueError):
    """A policy artefact is unreadable or must not fly here (one-line message naming the file)."""


class UnknownLayoutError(ArtifactError):
    """This build does not know an observation-layout version (one-line message)."""


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:120]}" if text else type(exc).__name__


@contextlib.contextmanager
def quiet_jit() -> Iterator[None]:
    """Silence exactly torch 2.13's "`torch.jit.X` is deprecated" warning, nothing else."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"`torch\.jit\.\w+` is deprecated", category=DeprecationWarning)
        yield


def shipped_policy() -> Path:
    """policies/shipped/leader.pt of the running code."""
    return Path(str(resources.files("policies") / "shipped" / "leader.pt"))


# ---------------------------------------------------------------------------- layouts

@dataclass(frozen=True)
class LayoutInfo:
    """What an artefact is checked against: version name, observation width, table hash."""

    version: str
    dim: int
    hash: str


def known_versions() -> list[str]:
    """The observation-layout versions this build knows (uavbridge.observation.LAYOUTS)."""
    return sorted(observation.LAYOUTS)


def default_version() -> str:
    """The layout version this build uses by default."""
    return str(observation.DEFAULT_LAYOUT)


def current_layout(version: str) -> LayoutInfo:
    """This build's layout ``version``; :class:`UnknownLayoutError` if it has none."""
    if version not in observation.LAYOUTS:
        raise UnknownLayoutError(f"observation layout {version!r} is unknown to this code "
                                 f"(known: {', '.join(known_versions())})")
    lay = observation.get_layout(version)
    return LayoutInfo(str(lay.version), int(lay.dim), str(lay.hash))


def current_layout_hash(version: str) -> str:
    """Hash of this build's observation table for ``version`` (raises for unknown)."""
    return current_layout(version).hash


def check_layout(path: Path, meta: dict[str, Any], obs_dim: int) -> LayoutInfo:
    """Refuse a policy built for another observation layout than this build's: the version
    must be known, the table hash equal and the input width the layout's."""
    version = meta.get("obs_layout_version")
    digest = meta.get("obs_layout_hash")
    if not version:
        raise ArtifactError(f"{path}: carries no observation-layout version (obs_layout_version); refusing to fly it")
    if not digest:
        raise ArtifactError(f"{path}: carries no observation-layout hash (obs_layout_hash) for layout {version!r}; "
                            "refusing to fly it")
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
    return cur


# ---------------------------------------------------------------------------- hashes

def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def onnx_weights_sha256(model: Any) -> str:
    """SHA-256 of the ONNX graph (nodes, constants and initializers, not the metadata), so a
    corrupted weight that still parses is caught even without a manifest."""
    return hashlib.sha256(model.graph.SerializeToString(deterministic=True)).hexdigest()


def check_zip(path: Path) -> None:
    """.pt and .ts files are zip archives whose members carry CRC-32s; torch does not check
    them on load, so a flipped weight byte would load silently. Check them here."""
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
    except Exception as exc:  # BadZipFile, OSError, EOFError, UnicodeDecodeError, struct.error, ...
        raise ArtifactError(f"{path}: truncated or corrupted archive ({_one_line(exc)})") from None
    if bad is not None:
        raise ArtifactError(f"{path}: corrupted archive (CRC mismatch in {bad})")


# ---------------------------------------------------------------------------- manifest

def manifest_entry(path: Path) -> dict[str, Any]:
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size}


def write_manifest(out_dir: Path, files: dict[str, Path], metadata: dict[str, Any],
                   parity: dict[str, Any]) -> dict[str, Any]:
    """Write manifest.json in ``out_dir`` (SHA-256 and size of each file, the common
    metadata, the parity figures of the export) and return it."""
    manifest = {"format": MANIFEST_FORMAT, "files": {name: manifest_entry(p) for name, p in files.items()},
                "metadata": metadata, "parity": parity}
    tmp = out_dir / (MANIFEST_NAME + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    tmp.replace(out_dir / MANIFEST_NAME)
    return manifest


def check_manifest(path: Path) -> None:
    """If a manifest.json beside ``path`` lists it, its SHA-256 must match."""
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


# ---------------------------------------------------------------------------- metadata

def code_commit() -> str | None:
    """The running code's git commit (None outside a checkout)."""
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent,
                             capture_output=True, text=True, timeout=5, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def artifact_metadata(policy: Any, metadata: dict[str, Any], kind: str, source: Path | None) -> dict[str, Any]:
    """What every exported artefact carries: layout (version + table hash), action ranges,
    the training run, the code commits (training and export), the documented signature.
    ``policy`` is a policies.networks.LeaderPolicy, ``metadata`` its checkpoint metadata."""
    import torch

    dim = int(policy.obs_dim)
    version = metadata.get("obs_layout_version")  # None stays None: the loader refuses it
    version = None if version is None else str(version)
    ranges = metadata.get("action_ranges") or {"k_att": policy.k_att_range.tolist(), "k_rep": policy.k_rep_range.tolist()}
    training = {k: metadata[k] for k in ("seed", "env_steps", "train_wall_s", "command", "run") if k in metadata}
    return {
        "format": ARTIFACT_FORMAT,
        "kind": kind,
        "obs_dim": dim,
        "obs_layout_version": version,
        "obs_layout_hash": metadata.get("obs_layout_hash"),
        "action_ranges": ranges,
        "gain_ranges": {"k_att": policy.k_att_range.tolist(), "k_rep": policy.k_rep_range.tolist()},
        "training": training,
        "code_commit": metadata.get("code_commit"),
        "export_code_commit": code_commit(),
        "source_policy": None if source is None else {"name": source.name, "sha256": sha256_file(source)},
        "signature": SIGNATURE.format(dim=dim, version=version),
        "input": INPUT_NAME,
        "output": OUTPUT_NAME,
        "torch_version": torch.__version__,
    }


def parse_metadata(path: Path, text: str) -> dict[str, Any]:
    """The metadata JSON embedded in a .ts/.onnx artefact (ARTIFACT_FORMAT, int obs_dim)."""
    try:
        meta = json.loads(text) if text else None
    except ValueError:
        meta = None
    if not isinstance(meta, dict) or meta.get("format") != ARTIFACT_FORMAT or not isinstance(meta.get("obs_dim"), int):
        raise ArtifactError(f"{path}: carries no {ARTIFACT_FORMAT} metadata (not exported by `uavbridge export`?)")
    return meta


# ---------------------------------------------------------------------------- loading

GainsRun = Callable[[np.ndarray], np.ndarray]


@dataclass
class LoadedPolicy:
    """A loaded, layout-checked leader policy. ``module`` is the eager LeaderPolicy (.pt),
    the TorchScript module (.ts) or the onnxruntime session (.onnx)."""

    path: Path
    kind: str
    metadata: dict[str, Any]
    obs_dim: int
    module: Any = field(repr=False)
    _run: GainsRun = field(repr=False)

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


def _read_checkpoint(path: Path) -> tuple[dict[str, Any], int, Any, GainsRun]:

    from policies.checkpoint import PolicyFileError, load_policy

    try:
        policy, meta = load_policy(path)
    except PolicyFileError as exc:
        raise ArtifactError(str(exc)) from None

    return meta, int(policy.obs_dim), policy, row_invariant(path, policy)


def row_invariant(path: Path, policy: Any) -> RowInvariantMLP:
    """The checkpoint's actor as a :class:`uavbridge.inference.RowInvariantMLP`: the same
    gains for an observation whatever the batch it is evaluated in (eval's 200 rows, the
    flying leader's one). Refused unless the actor is Linear/ReLU layers ending in tanh."""
    from torch import nn

    mods = list(policy.net)
    linears = [m for m in mods if isinstance(m, nn.Linear)]
    shape = [type(m).__name__ for m in mods]
    want = ["Linear", "ReLU"] * (len(linears) - 1) + ["Linear", "Tanh"]
    if shape != want:
        raise ArtifactError(f"{path}: actor layers {shape} are not Linear/ReLU ending in Tanh")
    layers = [(m.weight.detach().numpy(), m.bias.detach().numpy()) for m in linears]
    return RowInvariantMLP(layers, policy.obs_mean.numpy(), policy.obs_std.numpy(),
                           tuple(policy.k_att_range.tolist()), tuple(policy.k_rep_range.tolist()))


def _read_torchscript(path: Path) -> tuple[dict[str, Any], int, Any, GainsRun]:
    import torch

    extra = {META_KEY: ""}
    try:
        with quiet_jit():
            module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except Exception as exc:  # torch raises RuntimeError/ValueError/... for corrupt archives
        raise ArtifactError(f"{path}: not a readable TorchScript artefact ({_one_line(exc)})") from None
    meta = parse_metadata(path, extra[META_KEY])

    def run(x: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return module(torch.from_numpy(x)).numpy()

    return meta, int(meta["obs_dim"]), module, run


def _read_onnx(path: Path, threads: int) -> tuple[dict[str, Any], int, Any, GainsRun]:
    try:  # the optional 'onnx' extra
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
    meta = parse_metadata(path, props.get(ONNX_META_KEY, ""))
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


def _probe(path: Path, run: GainsRun, dim: int) -> None:
    """One zero observation through the loaded function: it must take (1, dim) and give
    (1, 4) finite gains (catches metadata that lies about the network's width)."""
    try:
        out = np.asarray(run(np.zeros((1, dim), np.float32)))
    except Exception as exc:
        raise ArtifactError(f"{path}: does not take a (1, {dim}) observation ({_one_line(exc)}); "
                            "refusing to fly it") from None
    if out.shape != (1, 4) or not np.all(np.isfinite(out)):
        raise ArtifactError(f"{path}: gives {out.shape} / non-finite gains for a (1, {dim}) observation; "
                            "refusing to fly it")


def load_policy_artifact(path: str | Path, verify_manifest: bool = True, onnx_threads: int = 1) -> LoadedPolicy:
    """Load ``path`` (.pt / .ts / .onnx) through every check of this module.

    ``onnx_threads``: ONNX Runtime intra-op threads (1 = lowest batch-1 latency). TorchScript
    and checkpoints use torch's global thread setting (``torch.set_num_threads``).
    ``verify_manifest=False`` skips only the manifest comparison (the exporter re-loads
    files before it has written the manifest)."""
    path = Path(path)
    kind = KINDS.get(path.suffix.lower())
    if kind is None:
        raise ArtifactError(f"{path}: unknown policy artefact type (expected {', '.join(KINDS)})")
    if not path.is_file():
        raise ArtifactError(f"{path}: no such policy file")
    if verify_manifest:
        check_manifest(path)
    if kind != "onnx":
        check_zip(path)
    if kind == "checkpoint":
        meta, dim, module, run = _read_checkpoint(path)
    elif kind == "torchscript":
        meta, dim, module, run = _read_torchscript(path)
    else:
        meta, dim, module, run = _read_onnx(path, onnx_threads)
    check_layout(path, meta, dim)
    _probe(path, run, dim)
    log.debug("loaded %s policy %s (layout %s)", kind, path, meta.get("obs_layout_version"))
    return LoadedPolicy(path, kind, meta, dim, module, run)


def load_leader_controller(path: str | Path | None, cfg: Config) -> PolicyController:
    """The td3-apf leader controller of a policy file of any format (None = the shipped
    policies/shipped/leader.pt), after every check of :func:`load_policy_artifact`.
    Raises :class:`ArtifactError` (one line naming the file)."""
    from uavbridge.policy_leader import PolicyController

    pol = load_policy_artifact(shipped_policy() if path is None else path)
    return PolicyController(pol.gains, cfg, pol.layout_version)


__all__ = [
    "KINDS", "EXPORT_KINDS", "ARTIFACT_FORMAT", "MANIFEST_FORMAT", "TS_NAME", "ONNX_NAME", "MANIFEST_NAME",
    "FILE_NAMES", "META_KEY", "ONNX_META_KEY", "INPUT_NAME", "OUTPUT_NAME", "SIGNATURE",
    "ArtifactError", "UnknownLayoutError", "LayoutInfo", "LoadedPolicy",
    "quiet_jit", "shipped_policy", "known_versions", "default_version", "current_layout", "current_layout_hash",
    "check_layout", "sha256_file", "onnx_weights_sha256", "check_zip", "manifest_entry", "write_manifest",
    "check_manifest", "code_commit", "artifact_metadata", "parse_metadata",
    "load_policy_artifact", "load_leader_controller",
]
