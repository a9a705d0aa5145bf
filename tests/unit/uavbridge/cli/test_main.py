"""Smoke runs of the real entry points on tiny budgets: eval --json, plot, bench models."""

from __future__ import annotations

import json
import os

from uavbridge.cli import main


def last_json(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def test_eval_json_on_the_trap_both_controllers(capsys):
    assert main(["eval", "--scenario", "symmetric-trap", "--controller", "apf,apf-escape", "--json"]) == 0
    res = last_json(capsys.readouterr().out)["controllers"]
    assert res["apf"]["timeout"] == 1.0 and res["apf"]["per_scenario"]["symmetric-trap"]["outcome"] == "timeout"
    assert res["apf-escape"]["success"] == 1.0 and res["apf-escape"]["mean_steps_success"] > 0


def test_eval_generated_set_json_keys(capsys):
    assert main(["eval", "--generate", "validation", "--count", "6", "--seed", "0", "--json", "--no-progress"]) == 0
    res = last_json(capsys.readouterr().out)
    assert res["episodes"] == 6
    assert {"success", "collision", "out_of_bounds", "timeout", "mean_steps_success", "per_scenario"} <= set(res)
    assert abs(res["success"] + res["collision"] + res["out_of_bounds"] + res["timeout"] - 1.0) < 1e-12


def test_plot_writes_a_png(tmp_path, capsys):
    out = tmp_path / "trap.png"
    assert main(["plot", "--scenario", "symmetric-trap", "--controller", "apf-escape", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "success" in capsys.readouterr().out


def test_bench_models_tiny_budget(capsys):
    before = os.sched_getaffinity(0)
    assert main(["bench", "models", "--batch", "4", "--obstacles", "5", "--steps", "5", "--single", "1",
                 "--repeat", "1", "--json"]) == 0
    out = capsys.readouterr().out
    res = last_json(out)
    assert res["batch"] == 4 and res["batch_vehicle_steps_s"] > 0 and res["single_vehicle_steps_s"] > 0
    assert res["ratio"] > 0 and "batching gain" in out
    assert os.sched_getaffinity(0) == before  # pinning is undone


def test_bench_models_bad_flag_is_one_line(capsys):
    assert main(["bench", "models", "--batch", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("uavbridge: error: ")


def test_a_link_error_is_one_line_not_a_traceback(monkeypatch, capsys):
    """A refused mode or a lost vehicle mid-command (LinkError) reaches the user as one
    line with exit 1; any other RuntimeError is still a bug and propagates."""
    from uavbridge.cli import bench
    from uavbridge.mavlink.link import LinkError

    def refused(_args):
        raise LinkError("mode offboard refused: MAV_RESULT_TEMPORARILY_REJECTED")

    monkeypatch.setattr(bench, "run", refused)
    assert main(["bench", "sitl"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["uavbridge: error: MAVLink link: mode offboard refused: MAV_RESULT_TEMPORARILY_REJECTED"]

    def bug(_args):
        raise RuntimeError("a bug")

    monkeypatch.setattr(bench, "run", bug)
    import pytest

    with pytest.raises(RuntimeError, match="a bug"):
        main(["bench", "sitl"])
