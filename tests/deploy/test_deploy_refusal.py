"""A policy for another observation layout never loads; broken files give one-line errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from deploy.export import artifact_metadata, export_onnx, export_torchscript
from deploy.layout import UnknownLayoutError, current_layout, current_layout_hash, known_versions
from deploy.loader import ArtifactError, load_policy_artifact
from policies.checkpoint import load_policy


def one_line_error(path: Path, match: str) -> str:
    with pytest.raises(ArtifactError, match=match) as info:
        load_policy_artifact(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path.name) in msg
    return msg


def build(kind: str, ckpt: Path, out: Path, **meta_overrides) -> Path:
    """An artefact of ``kind`` from ``ckpt`` whose metadata is overridden (bypasses the
    exporter's own layout check, as an old or foreign exporter would)."""
    policy, meta = load_policy(ckpt)
    meta.update(meta_overrides)
    if kind == "checkpoint":
        return ckpt
    full = artifact_metadata(policy, meta, kind, ckpt)
    if kind == "torchscript":
        return export_torchscript(policy, full, out / "leader.ts")
    return export_onnx(policy, full, out / "leader.onnx")


KINDS = ["checkpoint", "torchscript", "onnx"]


def test_layout_helper_knows_the_running_layouts(layout):
    assert layout.version in known_versions()
    assert current_layout_hash(layout.version) == layout.hash and len(layout.hash) == 64
    with pytest.raises(UnknownLayoutError, match="unknown to this code"):
        current_layout_hash("no-such-layout/9")


@pytest.mark.parametrize("kind", KINDS)
def test_refuses_a_different_layout_hash(kind, make_checkpoint, tmp_path):
    ckpt = make_checkpoint(obs_layout_hash="f" * 64)
    msg = one_line_error(build(kind, ckpt, tmp_path), "hash .* differs")
    assert "refusing to fly" in msg


@pytest.mark.parametrize("kind", KINDS)
def test_refuses_an_unknown_layout_version(kind, make_checkpoint, tmp_path):
    ckpt = make_checkpoint(obs_layout_version="paper99/7")
    one_line_error(build(kind, ckpt, tmp_path), "'paper99/7' is unknown to this code")


@pytest.mark.parametrize("kind", KINDS)
def test_refuses_a_network_of_another_width(kind, make_checkpoint, layout, tmp_path):
    ckpt = make_checkpoint(dim=layout.dim + 3)
    one_line_error(build(kind, ckpt, tmp_path), f"takes {layout.dim + 3}-wide")


@pytest.mark.parametrize("kind", KINDS)
def test_refuses_a_policy_without_layout_metadata(kind, make_checkpoint, tmp_path):
    ckpt = make_checkpoint(obs_layout_version=None, obs_layout_hash=None)
    one_line_error(build(kind, ckpt, tmp_path), "no observation-layout version")


def test_refuses_another_layout_of_the_running_code(make_checkpoint, layout, tmp_path):
    """A real layout of this code, but not the one the weights were trained for."""
    others = [v for v in known_versions() if v != layout.version]
    assert others, f"the running code has a single observation layout ({known_versions()}): this test needs two"
    other = current_layout(others[0])
    ckpt = make_checkpoint(obs_layout_version=other.version, obs_layout_hash=other.hash)
    one_line_error(ckpt, "wide|differs")


def test_exporter_refuses_a_foreign_checkpoint(make_checkpoint, tmp_path):
    from deploy.export import export_policy

    with pytest.raises(ArtifactError, match="hash .* differs"):
        export_policy(make_checkpoint(obs_layout_hash="0" * 64), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def _flip(data: bytes, frac: float) -> bytes:
    b = bytearray(data)
    b[int(len(b) * frac)] ^= 0x5A
    return bytes(b)


@pytest.mark.parametrize("name", ["checkpoint", "ts", "onnx"])
@pytest.mark.parametrize("damage", ["truncated", "flipped-early", "flipped-middle", "flipped-late", "empty", "garbage"])
def test_corrupted_or_truncated_files_give_one_line_errors(exported, tmp_path, name, damage):
    src = getattr(exported, name)
    data = src.read_bytes()
    bad = {"truncated": data[: len(data) // 2], "flipped-early": _flip(data, 0.2), "flipped-middle": _flip(data, 0.5),
           "flipped-late": _flip(data, 0.85), "empty": b"", "garbage": b"not a policy\n" * 50}[damage]
    dst = tmp_path / src.name
    dst.write_bytes(bad)
    one_line_error(dst, "corrupt|truncated|not a readable|checksum|no such")


def test_manifest_mismatch_is_refused(exported, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(exported.out, out)
    (out / "leader.onnx").write_bytes(exported.onnx.read_bytes() + b"\0")
    one_line_error(out / "leader.onnx", "SHA-256 differs from manifest.json")
    load_policy_artifact(out / "leader.ts")  # the untouched sibling still loads


def test_unknown_suffix_and_missing_file(tmp_path):
    (tmp_path / "leader.tflite").write_bytes(b"x")
    one_line_error(tmp_path / "leader.tflite", "unknown policy artefact type")
    one_line_error(tmp_path / "nope.ts", "no such policy file")
