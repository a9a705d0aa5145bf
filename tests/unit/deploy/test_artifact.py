"""A policy for another observation layout never loads, in any format and through any
entry; broken files give one-line errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from deploy.artifact import (ArtifactError, UnknownLayoutError, artifact_metadata, current_layout, current_layout_hash,
                             known_versions, load_leader_controller, load_policy_artifact)
from deploy.export import export_onnx, export_torchscript
from policies.checkpoint import load_policy
from policies.controller import load_controller
from uavbridge.config import DEFAULT
from uavbridge.errors import UserError


def one_line_error(path: Path, match: str) -> str:
    """``path`` is refused with the same one line naming it by every entry that loads a
    policy: load_policy_artifact, load_leader_controller and eval's load_controller."""
    with pytest.raises(ArtifactError, match=match) as info:
        load_policy_artifact(path)
    msg = str(info.value)
    assert "\n" not in msg and str(path.name) in msg
    with pytest.raises(ArtifactError) as ctl:
        load_leader_controller(str(path), DEFAULT)
    with pytest.raises(UserError) as cli:
        load_controller(str(path), DEFAULT)
    assert str(ctl.value) == str(cli.value) == msg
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


@pytest.mark.parametrize("kind", KINDS)
def test_refuses_a_policy_without_a_layout_hash(kind, make_checkpoint, layout, tmp_path):
    """A known layout version alone is not enough: without the table hash nobody can tell
    whether the table changed since training. (eval's .pt path used to accept this.)"""
    ckpt = make_checkpoint(obs_layout_hash=None)
    msg = one_line_error(build(kind, ckpt, tmp_path), "no observation-layout hash")
    assert repr(layout.version) in msg and "refusing to fly" in msg


def test_eval_refuses_a_checkpoint_without_a_layout_hash(make_checkpoint, capsys):
    from uavbridge.cli import main

    ckpt = make_checkpoint(obs_layout_hash=None)
    assert main(["eval", "-s", "open", "-c", "td3-apf", "--policy", str(ckpt), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "no observation-layout hash" in err and ckpt.name in err
    assert err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize("kind", ["torchscript", "onnx"])
def test_refuses_an_artefact_whose_metadata_lies_about_its_width(kind, make_checkpoint, layout, tmp_path):
    """Metadata claiming the layout's width on a wider network: the probe through the
    loaded function catches it."""
    policy, meta = load_policy(make_checkpoint(dim=layout.dim + 3))
    full = dict(artifact_metadata(policy, meta, kind, None), obs_dim=layout.dim)
    writer = export_torchscript if kind == "torchscript" else export_onnx
    path = writer(policy, full, tmp_path / ("leader.ts" if kind == "torchscript" else "leader.onnx"))
    one_line_error(path, f"does not take a \\(1, {layout.dim}\\) observation")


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
