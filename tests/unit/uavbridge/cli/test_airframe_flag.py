"""``--airframe`` (uavbridge.cli.airframe_flag) reaches what each command flies."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from uavbridge.cli import main
from uavbridge.cli.airframe_flag import add_airframe_argument, config_with_airframe
from uavbridge.config import DEFAULT


def _steps(capsys, *extra: str) -> int:
    assert main(["eval", "--scenario", "symmetric-trap", "--controller", "apf-escape", "--json", *extra]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["per_scenario"]["symmetric-trap"]["outcome"] == "success"
    return res["per_scenario"]["symmetric-trap"]["steps"]


def test_eval_flies_the_airframe_it_is_given(capsys):
    uni = _steps(capsys)
    assert _steps(capsys, "--airframe", "unicycle") == uni  # the default
    assert _steps(capsys, "--airframe", "multicopter") != uni


def test_default_config_is_kept_and_the_other_airframe_replaces_only_kin_and_the_motion_points():
    assert config_with_airframe(DEFAULT, "unicycle") is DEFAULT
    mc = config_with_airframe(DEFAULT, "multicopter")
    assert mc.kin.airframe == "multicopter" and mc.apf == DEFAULT.apf
    assert mc.sensor == replace(DEFAULT.sensor, motion_points="local_minima")
    assert config_with_airframe(mc, "unicycle") == DEFAULT


def test_a_bad_airframe_is_one_line(capsys):
    assert main(["eval", "--scenario", "symmetric-trap", "--airframe", "boat"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--airframe" in err[0]


def test_sitl_and_fly_pass_the_airframe_on():
    from uavbridge.cli import sitl
    from uavbridge.flight.sitl import sitl_command

    p = argparse.ArgumentParser()
    sitl.add_arguments(p)
    assert sitl.config_from_args(p.parse_args([])).model.kin.airframe == "unicycle"
    assert sitl.config_from_args(p.parse_args(["--airframe", "multicopter"])).model.kin.airframe == "multicopter"
    from uavbridge.mavlink.endpoints import PortPlan

    cmd = sitl_command("s.json", PortPlan.default("px4", 2), True, 1.0, Path("ports.json"), airframe="multicopter")
    assert cmd[cmd.index("--airframe") + 1] == "multicopter"
    q = argparse.ArgumentParser()
    add_airframe_argument(q)
    assert q.parse_args([]).airframe == "unicycle"
