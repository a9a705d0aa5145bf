"""deploy/cpp: the C++ program builds against the wheel's libtorch, flies leader.ts on CSV
observations and agrees with Python."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from deploy.export import PARITY_TOL, deflection_norm, parity
from deploy.loader import load_policy_artifact

# with xdist, one worker builds deploy/cpp (a session fixture) and runs every test that needs it
pytestmark = pytest.mark.xdist_group("cpp")

RANGES = {"k_att": [0.3, 1.5], "k_rep": [50.0, 300.0]}


def to_csv(obs: np.ndarray) -> str:
    return "\n".join(",".join(f"{v:.9g}" for v in row) for row in obs) + "\n"


def run(exe, *args, stdin: str = "", timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(exe), *map(str, args)], input=stdin, capture_output=True, text=True, timeout=timeout)


def test_cpp_output_matches_python(cpp_program, exported, layout, random_obs):
    obs = random_obs(layout.dim, 500, seed=21)
    obs[:5] = 0.0  # and a few degenerate rows
    text = "# a comment line\n\n" + to_csv(obs)
    res = run(cpp_program, exported.ts, stdin=text)
    assert res.returncode == 0, res.stderr
    got = np.array([[float(v) for v in line.split(",")] for line in res.stdout.strip().splitlines()], np.float32)
    assert got.shape == (500, 4)
    ts = load_policy_artifact(exported.ts)
    rows = np.concatenate([ts.gains(obs[i:i + 1]) for i in range(len(obs))])
    # same libtorch, but thread count and executor warm-up pick kernels: equal to rounding only
    eager_pol = load_policy_artifact(exported.checkpoint)
    n = deflection_norm(eager_pol.module, obs)
    assert parity(rows, got, RANGES, n)["max_ratio"] <= 1.0
    p = parity(eager_pol.gains(obs), got, RANGES, n)
    assert p["max_ratio"] <= 1.0 and p["max_scaled_well_conditioned"] <= PARITY_TOL


def test_cpp_refuses_bad_input_with_one_line(cpp_program, exported, layout, tmp_path):
    short = ",".join(["0.5"] * (layout.dim - 1)) + "\n"
    res = run(cpp_program, exported.ts, stdin=short)
    assert res.returncode == 2 and res.stderr.count("\n") == 1
    assert f"stdin line 1: expected {layout.dim}" in res.stderr
    res = run(cpp_program, exported.ts, stdin=",".join(["x"] * layout.dim) + "\n")
    assert res.returncode == 2
    trunc = tmp_path / "leader.ts"
    trunc.write_bytes(exported.ts.read_bytes()[:2000])
    res = run(cpp_program, trunc)
    assert res.returncode == 3 and "not a readable TorchScript artefact" in res.stderr and res.stderr.count("\n") == 1
    res = run(cpp_program)
    assert res.returncode == 2 and "usage" in res.stderr


def test_cpp_metadata_and_bench_modes(cpp_program, exported, layout):
    res = run(cpp_program, exported.ts, "--metadata")
    assert res.returncode == 0
    meta = json.loads(res.stdout)
    assert meta["obs_layout_hash"] == layout.hash and meta["obs_dim"] == layout.dim
    res = run(cpp_program, exported.ts, "--bench", 300)
    assert res.returncode == 0, res.stderr
    fig = json.loads(res.stdout)
    assert fig["n"] == 300 and fig["threads"] == 1
    assert 0 < fig["median_us"] <= fig["p99_us"] and fig["load_ms"] > 0


def test_cpp_refuses_another_layout_hash(cpp_program, exported, layout, random_obs):
    row = to_csv(random_obs(layout.dim, 1, seed=22))
    ok = run(cpp_program, exported.ts, "--layout-hash", layout.hash, stdin=row)
    assert ok.returncode == 0 and len(ok.stdout.strip().split(",")) == 4
    bad = run(cpp_program, exported.ts, "--layout-hash", "0" * 64, stdin=row)
    assert bad.returncode == 3 and bad.stdout == ""
    assert "refusing to fly it" in bad.stderr and bad.stderr.count("\n") == 1
