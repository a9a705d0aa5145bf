"""Smoke runs of the real entry points on tiny budgets (uavbridge.cli.main)."""

import csv
import json

import numpy as np
import pytest

from uavbridge.cli import main

from policies.checkpoint import load_policy


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("train")
    rc = main(["train", "--out", str(out), "--steps", "480", "--warmup", "160", "--envs", "8", "--hidden", "32",
               "--batch-size", "32", "--eval-every", "240", "--selection-count", "8", "--no-progress",
               "--ship", str(out / "shipped" / "leader.pt")])
    assert rc == 0
    return out


@pytest.mark.xdist_group("train")  # with xdist: one worker trains the module fixture, not each
def test_train_smoke_writes_csv_checkpoints_and_policy(trained):
    with (trained / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        assert r["outcome"] in ("success", "collision", "out_of_bounds", "timeout")
    assert (trained / "ckpt.pt").is_file() and (trained / "best.pt").is_file()
    actor, meta = load_policy(trained / "shipped" / "leader.pt")
    for key in ("obs_layout_version", "obs_layout_hash", "action_ranges", "seed", "env_steps", "train_wall_s",
                "code_commit", "command"):
        assert key in meta
    assert meta["obs_layout_version"] == "ext/1" and actor.obs_dim == 41
    side = json.loads((trained / "shipped" / "leader.json").read_text())
    assert side["obs_layout_hash"] == meta["obs_layout_hash"]


@pytest.mark.xdist_group("train")  # with xdist: one worker trains the module fixture, not each
def test_train_resume_continues(trained, tmp_path):
    import shutil
    out = tmp_path / "r"
    shutil.copytree(trained, out)
    before = len((out / "episodes.csv").read_text().splitlines())
    rc = main(["train", "--out", str(out), "--steps", "720", "--warmup", "160", "--envs", "8", "--hidden", "32",
               "--batch-size", "32", "--eval-every", "100000", "--selection-count", "4", "--no-progress", "--resume"])
    assert rc == 0
    import torch
    blob = torch.load(out / "ckpt.pt", weights_only=False)
    assert blob["env_steps"] >= 720
    assert len((out / "episodes.csv").read_text().splitlines()) >= before


@pytest.mark.xdist_group("train")  # with xdist: one worker trains the module fixture, not each
def test_eval_td3_apf_on_every_kind_of_set(trained, capsys, tmp_path):
    pol = str(trained / "shipped" / "leader.pt")
    sc_file = tmp_path / "s.json"
    from uavbridge.scenario import builtin
    sc_file.write_text(json.dumps(builtin("open").to_json()))
    for spec in (["-s", "symmetric-trap"], ["-s", str(sc_file)], ["-s", str(tmp_path)],
                 ["--generate", "dynamic", "--count", "3"]):
        assert main(["eval", *spec, "-c", "td3-apf,apf", "--policy", pol, "--no-progress", "--json"]) == 0
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert set(out["controllers"]) == {"td3-apf", "apf"}
    png = tmp_path / "f.png"
    assert main(["eval", "-s", "symmetric-trap", "-c", "td3-apf", "--policy", pol, "--plot", str(png), "--no-progress"]) == 0
    assert png.is_file() and png.stat().st_size > 1000


def test_eval_bad_policy_file_is_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a policy")
    assert main(["eval", "-s", "open", "-c", "td3-apf", "--policy", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("uavbridge: error:")
    assert main(["eval", "-s", "open", "-c", "td3-apf", "--policy", str(tmp_path / "missing.pt")]) == 2


def test_train_bad_flags(capsys):
    assert main(["train", "--layout", "nope"]) == 2
    assert main(["train", "--envs", "0"]) == 2


@pytest.mark.xdist_group("train")  # with xdist: one worker trains the module fixture, not each
def test_plot_training(trained, tmp_path, capsys):
    csv_path = tmp_path / "ep.csv"
    rng = np.random.default_rng(0)
    with csv_path.open("w") as f:
        f.write("episode,env_steps,return,length,outcome,success,scenario,wall_s\n")
        for i in range(120):
            s = int(rng.random() < i / 120)
            f.write(f"{i + 1},{i * 100},{rng.normal(10 * s, 1):.2f},100,{'success' if s else 'timeout'},{s},x,0\n")
    assert main(["plot-training", str(csv_path), "--out", str(tmp_path / "fig.png")]) == 0
    for suffix in ("reward", "success", "cumulative"):
        assert (tmp_path / f"fig-{suffix}.png").stat().st_size > 1000
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["plot-training", str(bad)]) == 2


def test_bench_train_prints_figures(capsys):
    assert main(["bench", "train", "--seconds", "0.2", "--envs", "4", "--hidden", "16"]) == 0
    out = capsys.readouterr().out
    assert "env-steps/s" in out and "gradient-steps/s" in out
