"""Fixtures for the deploy tests: checkpoints built under tmp_path (never the shipped
file), one export per session, and the C++ program built once per session."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from deploy.artifact import ONNX_NAME, TS_NAME, LayoutInfo, current_layout, default_version
from deploy.export import export_policy
from policies.checkpoint import save_policy
from policies.networks import LeaderPolicy

SHIPPED = Path(__file__).resolve().parents[2] / "policies" / "shipped" / "leader.pt"
CPP_SRC = Path(__file__).resolve().parents[2] / "deploy" / "cpp"


def make_policy(dim: int, seed: int) -> LeaderPolicy:
    """A randomly initialised actor with non-trivial normalisation statistics, so the
    normalisation inside the artefacts is exercised."""
    torch.manual_seed(seed)
    pol = LeaderPolicy(dim)
    with torch.no_grad():
        pol.obs_mean.copy_(0.5 * torch.randn(dim))
        pol.obs_std.copy_(0.2 + torch.rand(dim))
        # larger last-layer weights so the tanh outputs spread over [-1, 1]
        pol.net[4].weight.mul_(8.0)
    return pol.eval()


def checkpoint_metadata(layout: LayoutInfo, **overrides: Any) -> dict[str, Any]:
    meta = {"obs_layout_version": layout.version, "obs_layout_hash": layout.hash,
            "action_ranges": {"k_att": [0.3, 1.5], "k_rep": [50.0, 300.0]}, "seed": 7, "env_steps": 1234,
            "train_wall_s": 5.5, "code_commit": "0" * 40, "command": "pytest"}
    meta.update(overrides)
    return meta


@pytest.fixture(scope="session")
def layout() -> LayoutInfo:
    return current_layout(default_version())


@pytest.fixture
def make_checkpoint(tmp_path: Path, layout: LayoutInfo) -> Callable[..., Path]:
    """make_checkpoint(name="leader", seed=0, dim=None, **metadata overrides) -> .pt path."""

    def make(name: str = "leader", seed: int = 0, dim: int | None = None, **overrides: Any) -> Path:
        pol = make_policy(layout.dim if dim is None else dim, seed)
        return save_policy(tmp_path / f"{name}.pt", pol, checkpoint_metadata(layout, **overrides))

    return make


@dataclass
class Exported:
    checkpoint: Path
    out: Path
    ts: Path
    onnx: Path
    manifest: Path
    result: Any


@pytest.fixture(scope="session")
def exported(tmp_path_factory: pytest.TempPathFactory, layout: LayoutInfo) -> Exported:
    """One random checkpoint exported once per session (read-only for tests: copy to modify)."""
    root = tmp_path_factory.mktemp("export")
    ckpt = save_policy(root / "leader.pt", make_policy(layout.dim, 3), checkpoint_metadata(layout))
    res = export_policy(ckpt, root / "out", verify_samples=1000)
    return Exported(ckpt, root / "out", root / "out" / TS_NAME, root / "out" / ONNX_NAME,
                    root / "out" / "manifest.json", res)


@pytest.fixture(scope="session")
def shipped_exported(tmp_path_factory: pytest.TempPathFactory) -> Exported | None:
    """The shipped policy exported once (None when the file is missing: the test that uses
    it fails on that)."""
    if not SHIPPED.is_file():
        return None
    root = tmp_path_factory.mktemp("shipped")
    res = export_policy(SHIPPED, root, verify_samples=1000)
    return Exported(SHIPPED, root, root / TS_NAME, root / ONNX_NAME, root / "manifest.json", res)


@pytest.fixture(scope="session")
def random_obs() -> Callable[[int, int, int], np.ndarray]:
    """random_obs(dim, n, seed) -> float32 (n, dim), wider than the normalisation."""

    def make(dim: int, n: int, seed: int) -> np.ndarray:
        return np.random.default_rng(seed).normal(0.0, 1.5, (n, dim)).astype(np.float32)

    return make


@pytest.fixture(scope="session")
def cpp_program(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """deploy/cpp built once per session against the installed wheel's libtorch (cmake and a
    C++ compiler are required: their absence fails the C++ tests, it does not skip them)."""
    cmake = shutil.which("cmake")
    cxx = shutil.which(os.environ.get("CXX", "c++")) or shutil.which("g++")
    # a set-up requirement, not an optional extra: `make test` (CI) installs both
    missing = [name for name, found in (("cmake", cmake), ("a C++ compiler (c++/g++ or $CXX)", cxx)) if found is None]
    if missing:
        pytest.fail(f"deploy/cpp needs {' and '.join(missing)} on PATH; `make test` installs cmake and g++ "
                    "(apt-get), or install them yourself", pytrace=False)
    build = tmp_path_factory.mktemp("cpp-build")
    prefix = subprocess.run([sys.executable, "-c", "import torch.utils; print(torch.utils.cmake_prefix_path)"],
                            capture_output=True, text=True, check=True).stdout.strip()
    cfg = subprocess.run([cmake, "-S", str(CPP_SRC), "-B", str(build), f"-DCMAKE_PREFIX_PATH={prefix}",
                          "-DCMAKE_BUILD_TYPE=Release", f"-DCMAKE_CXX_COMPILER={cxx}"],
                         capture_output=True, text=True, timeout=240)
    assert cfg.returncode == 0, cfg.stdout[-2000:] + cfg.stderr[-2000:]
    bld = subprocess.run([cmake, "--build", str(build), "-j", str(min(2, os.cpu_count() or 1))],
                         capture_output=True, text=True, timeout=280)
    assert bld.returncode == 0, bld.stdout[-3000:] + bld.stderr[-3000:]
    exe = build / "leader_policy"
    assert exe.is_file()
    return exe
