"""Export round trip of each artefact: files, manifest, metadata, the documented signature."""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from deploy.artifact import (ARTIFACT_FORMAT, MANIFEST_FORMAT, ONNX_META_KEY, current_layout, known_versions,
                             load_leader_controller, load_policy_artifact, quiet_jit, sha256_file)
from deploy.export import FORMATS, PARITY_TOL, deflection_norm, export_policy, parity
from uavbridge.config import DEFAULT

DEPLOY = Path(__file__).resolve().parents[3] / "deploy"


def deploy_imports(name: str) -> set[str]:
    """The deploy.* modules deploy/<name>.py imports (at any depth of the file)."""
    tree = ast.parse((DEPLOY / f"{name}.py").read_text(encoding="utf-8"))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("deploy"):
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("deploy"))
    return found


def test_one_artefact_module_and_no_import_circle():
    """export and loader both build on deploy.artifact and not on each other; the artefact
    module imports neither."""
    assert deploy_imports("export") == {"deploy.artifact"}
    assert deploy_imports("loader") == {"deploy.artifact"}
    assert deploy_imports("artifact") == set()
    assert not (DEPLOY / "layout.py").exists()
    for mod in ("deploy.loader", "deploy.export", "deploy.artifact"):  # each imports alone, in a fresh interpreter
        subprocess.run([sys.executable, "-c", f"import {mod}"], check=True, timeout=120)


def test_the_three_formats_of_one_policy_give_the_same_gains_as_controllers(exported, layout, random_obs):
    """load_leader_controller on the .pt, the .ts and the .onnx of one policy: the same
    layout and (within the parity bound) the same gains."""
    obs = random_obs(layout.dim, 500, seed=21)
    ctls = {p.suffix: load_leader_controller(str(p), DEFAULT) for p in (exported.checkpoint, exported.ts, exported.onnx)}
    assert {c.layout.version for c in ctls.values()} == {layout.version}
    ref = np.asarray(ctls[".pt"].gains_fn(obs))
    norm = deflection_norm(load_policy_artifact(exported.checkpoint).module, obs)
    for suffix in (".ts", ".onnx"):
        got = np.asarray(ctls[suffix].gains_fn(obs))
        assert got.shape == ref.shape == (500, 4)
        p = parity(ref, got, {"k_att": [0.3, 1.5], "k_rep": [50.0, 300.0]}, norm)
        assert p["max_ratio"] <= 1.0 and p["max_scaled_well_conditioned"] <= PARITY_TOL, (suffix, p)



def test_export_writes_every_artefact_and_a_manifest_with_their_sha256(exported):
    manifest = json.loads(exported.manifest.read_text())
    assert manifest["format"] == MANIFEST_FORMAT
    assert set(manifest["files"]) == {"leader.ts", "leader.onnx"}
    for name, entry in manifest["files"].items():
        path = exported.out / name
        assert entry["sha256"] == sha256_file(path)
        assert entry["bytes"] == path.stat().st_size
    assert not list(exported.out.glob("*.tmp")) and not list(exported.out.glob("*.data"))


@pytest.mark.parametrize("name", ["ts", "onnx", "checkpoint"])
def test_round_trip_metadata_and_layout(exported, layout, name):
    path = getattr(exported, name)
    pol = load_policy_artifact(path)
    assert pol.kind == {"ts": "torchscript", "onnx": "onnx", "checkpoint": "checkpoint"}[name]
    assert pol.layout_version == layout.version
    assert pol.layout_hash == layout.hash
    assert pol.obs_dim == layout.dim
    if name != "checkpoint":
        meta = pol.metadata
        assert meta["format"] == ARTIFACT_FORMAT
        assert meta["action_ranges"] == {"k_att": [0.3, 1.5], "k_rep": [50.0, 300.0]}
        assert meta["training"] == {"seed": 7, "env_steps": 1234, "train_wall_s": 5.5, "command": "pytest"}
        assert meta["code_commit"] == "0" * 40
        assert meta["source_policy"]["sha256"] == sha256_file(exported.checkpoint)
        assert f"float32[B, {layout.dim}]" in meta["signature"]


@pytest.mark.parametrize("batch", [1, 7, 300])
def test_every_artefact_takes_any_batch_and_returns_physical_gains(exported, layout, random_obs, batch):
    obs = random_obs(layout.dim, batch, seed=batch)
    ref = load_policy_artifact(exported.checkpoint).gains(obs)
    for path in (exported.ts, exported.onnx):
        got = load_policy_artifact(path).gains(obs)
        assert got.shape == (batch, 4) and got.dtype == np.float32
        np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    assert np.all((ref[:, 0] >= 0.3 - 1e-6) & (ref[:, 0] <= 1.5 + 1e-6))
    assert np.all((ref[:, 1] >= 50.0 - 1e-4) & (ref[:, 1] <= 300.0 + 1e-4))
    np.testing.assert_allclose(np.hypot(ref[:, 2], ref[:, 3]), 1.0, atol=1e-6)


def test_torchscript_is_frozen_and_carries_metadata_as_extra_files(exported, layout):
    extra = {"metadata.json": ""}
    with quiet_jit():
        mod = torch.jit.load(str(exported.ts), _extra_files=extra)
    assert json.loads(extra["metadata.json"])["obs_layout_hash"] == layout.hash
    assert not list(mod.parameters())  # frozen: weights are constants
    with pytest.raises(Exception, match="obs must be float32"):
        mod(torch.zeros(1, layout.dim + 1))


def test_onnx_has_a_dynamic_batch_axis_and_metadata(exported, layout):
    model = onnx.load(str(exported.onnx))
    (inp,) = model.graph.input
    dims = inp.type.tensor_type.shape.dim
    assert dims[0].dim_param and not dims[0].dim_value  # symbolic batch
    assert dims[1].dim_value == layout.dim
    props = {p.key: p.value for p in model.metadata_props}
    assert json.loads(props[ONNX_META_KEY])["obs_layout_version"] == layout.version


def test_export_of_one_format_only(make_checkpoint, tmp_path):
    res = export_policy(make_checkpoint(), tmp_path / "ts-only", formats=("torchscript",), verify_samples=100)
    assert sorted(p.name for p in (tmp_path / "ts-only").iterdir()) == ["leader.ts", "manifest.json"]
    assert list(res.manifest["files"]) == ["leader.ts"]
    assert FORMATS == ("torchscript", "onnx")


def test_cli_export_and_its_one_line_errors(make_checkpoint, tmp_path, capsys):
    from uavbridge.cli import main

    ckpt = make_checkpoint()
    assert main(["export", "--policy", str(ckpt), "--out", str(tmp_path / "cli"), "--verify-samples", "200", "--json"]) == 0
    out = capsys.readouterr().out
    assert json.loads(out.strip().splitlines()[-1])["files"]["leader.onnx"]["sha256"] == sha256_file(tmp_path / "cli" / "leader.onnx")
    for argv, needle in [(["--policy", str(tmp_path / "missing.pt")], "no such policy file"),
                         (["--policy", str(tmp_path / "cli" / "leader.ts")], "needs a .pt checkpoint"),
                         (["--policy", str(ckpt), "--format", "tflite"], "unknown export format")]:
        assert main(["export", *argv, "--out", str(tmp_path / "bad")]) == 2
        err = capsys.readouterr().err
        assert needle in err and err.count("\n") == 1 and "Traceback" not in err


@pytest.mark.parametrize("version", known_versions())
def test_round_trip_for_every_layout_of_the_running_code(version, tmp_path, random_obs):
    """paper21/1 gives the issue's Tensor[B, 21] signature; every layout exports alike."""
    from policies.checkpoint import save_policy
    from policies.networks import LeaderPolicy

    lay = current_layout(version)
    torch.manual_seed(1)
    ckpt = save_policy(tmp_path / "leader.pt", LeaderPolicy(lay.dim).eval(),
                       {"obs_layout_version": lay.version, "obs_layout_hash": lay.hash})
    res = export_policy(ckpt, tmp_path / "out", verify_samples=500)
    assert res.manifest["metadata"]["signature"].startswith(f"forward(obs: float32[B, {lay.dim}]) -> float32[B, 4]")
    obs = random_obs(lay.dim, 64, seed=2)
    ref = load_policy_artifact(ckpt).gains(obs)
    for name in ("leader.ts", "leader.onnx"):
        pol = load_policy_artifact(tmp_path / "out" / name)
        assert pol.layout_version == version and pol.obs_dim == lay.dim
        np.testing.assert_allclose(pol.gains(obs), ref, rtol=1e-5, atol=1e-5)


def test_quiet_jit_hides_only_the_torchscript_deprecation(exported, tmp_path):
    import warnings

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        load_policy_artifact(exported.ts).gains(np.zeros((2, load_policy_artifact(exported.ts).obs_dim), np.float32))
        with quiet_jit():
            warnings.warn("something else", DeprecationWarning)
    messages = [str(w.message) for w in seen]
    assert not any("torch.jit" in m for m in messages), messages
    assert "something else" in messages


@pytest.mark.xdist_group("cpp")  # one worker builds deploy/cpp (session fixture), not each
def test_bench_export_smoke(exported, cpp_program, capsys):
    from uavbridge.cli import main

    assert main(["bench", "export", "--policy", str(exported.checkpoint), "--calls", "300", "--rounds", "2",
                 "--cpp-build", str(cpp_program.parent), "--json"]) == 0
    fig = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(fig["latency"]) >= {"eager", "torchscript", "torchscript (C++)", "onnx"}
    assert all(v["median_us"] > 0 for v in fig["latency"].values())
    assert fig["speedup_vs_eager"]["eager"] == 1.0 and fig["artefact_bytes"]["onnx"] > 0
