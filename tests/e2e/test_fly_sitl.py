"""End to end: `uavbridge fly --sitl` with the real SITL process, UDP MAVLink and Zenoh.
(Interrupted and killed flights: tests/e2e/test_logs.py.)"""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from logs_helpers import SHORT_SCENARIO
from pymavlink import mavutil


def fly(tmp_path: Path, *flags: str, timeout_s: float = 600.0) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path / "log"
    cmd = [sys.executable, "-m", "uavbridge", "fly", "--sitl", "--log", str(out), "--no-status", *flags]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    return p, summary


def first(path, msg_type: str):
    """The first message of a type in a tlog (a fresh reader per query: pymavlink's tlog
    reader does not find a second type after a first ``recv_match(type=...)``)."""
    mlog = mavutil.mavlink_connection(str(path))
    try:
        return mlog.recv_match(type=msg_type)
    finally:
        mlog.close()


def check_outputs(summary: dict, n: int = 6) -> None:
    """vehicle_<i>.tlog: agent i's link, both directions; gcs.tlog: every vehicle's GCS stream;
    agent_<i>.jsonl: one row per controlled step."""
    assert set(summary["tlogs"]) == {str(i) for i in range(1, n + 1)}
    for i, path in summary["tlogs"].items():
        assert Path(path).stat().st_size > 1000
        m = first(path, "LOCAL_POSITION_NED")
        assert m is not None and m.get_srcSystem() == int(i)
        sp = first(path, "SET_POSITION_TARGET_LOCAL_NED")
        assert sp is not None and sp.target_system == int(i)
    mlog = mavutil.mavlink_connection(summary["gcs_tlog"])
    seen = set()
    while (m := mlog.recv_match(type="HEARTBEAT")) is not None and len(seen) < n:
        seen.add(m.get_srcSystem())
    mlog.close()
    assert seen == set(range(1, n + 1))
    for i, path in summary["jsonl"].items():
        rows = [json.loads(ln) for ln in Path(path).read_text().splitlines()]
        assert sum(r["type"] == "step" for r in rows) >= summary["steps"] - 5
    for png in summary["plots"]:
        assert Path(png).stat().st_size > 10_000


@pytest.mark.parametrize("scenario", ["open", "several", "symmetric-trap"])
def test_lockstep_flight_of_builtin_scenario(tmp_path, scenario):
    p, s = fly(tmp_path, "--scenario", scenario, "--controller", "apf-escape", "--lockstep")
    assert p.returncode == 0, p.stderr[-2000:]
    assert s["outcome"] == "success" and all(s["landed"].values()) and not s["errors"]
    assert s["inter_vehicle_collisions"] == 0
    assert s["sync_timeouts"] == 0
    assert "flight: success" in p.stderr
    check_outputs(s)


def test_default_flight_flies_in_lockstep_and_arrives(tmp_path):
    """The README's main command with no flag: lockstep by default (its speed is a
    benchmark's figure, `uavbridge bench runtime`, not a wall-clock bound here), the
    td3-apf leader arrives, every vehicle lands."""
    p, s = fly(tmp_path)
    assert p.returncode == 0, p.stderr[-2000:]
    assert s["lockstep"] is True and s["outcome"] == "success" and all(s["landed"].values())


def test_one_process_per_agent_flies(tmp_path):
    p, s = fly(tmp_path, "--scenario", SHORT_SCENARIO, "--controller", "apf-escape", "--lockstep", "--processes")
    assert p.returncode == 0, p.stderr[-2000:]
    assert s["deployment"] == "processes" and s["outcome"] == "success" and all(s["landed"].values())
    check_outputs(s)


@pytest.mark.parametrize("flags, msg", [
    (["--inject-loss", "1.5"], "inject-loss"),
    (["--scenario", "no-such-scenario"], "no-such-scenario"),
    (["--speed", "-1", "-c", "apf-escape"], "speed"),  # (apf-escape: no torch import before the check)
    (["--controller", "td3-apf", "--policy", "missing.onnx"], "missing.onnx"),
])
def test_bad_flags_are_one_line(tmp_path, flags, msg):
    p, _ = fly(tmp_path, *flags)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("uavbridge: error:")]
    assert len(lines) == 1 and msg in lines[0] and "Traceback" not in p.stderr


def _fly_library(tmp_path: Path, name: str, **plan_kw) -> tuple[dict, dict[int, list]]:
    """`several` in lockstep through the library (uavbridge.flight): the summary and each
    agent's logged positions (``plan_kw``: more of plan_flight's options)."""
    from uavbridge.cli import args as A
    from uavbridge.config import Config
    from uavbridge.flight import ControllerSpec, fly as fly_plan, plan_flight
    from uavbridge.scenario import builtin

    cfg = Config()
    # the flight's default controller (plain APF with its default gains ends in a local
    # minimum of `several`: a timeout, the same one quiet and loaded)
    ctl_name = A.default_controller()
    ctl = A.make_onboard_controller(ctl_name, None, None, None, cfg)
    plan = plan_flight(builtin("several"), ctl, ControllerSpec(ctl_name), cfg=cfg, log_dir=tmp_path / name,
                       status=False, plot=False, **plan_kw)
    s = fly_plan(plan)
    pos = {i: json.loads((tmp_path / name / f"agent_{i}.json").read_text())["log"]["pos_m"] for i in range(1, 7)}
    return s, pos


@pytest.mark.timeout(1200)
@pytest.mark.xdist_group("several-flight")  # with xdist: one worker flies the shared reference flight
def test_lockstep_flight_is_bit_identical_under_cpu_load(tmp_path, several_flight):
    """The same lockstep flight, quiet (the session's reference flight of `several`) and
    with a CPU-bound process beside it: same steps, same logged positions of every vehicle
    to the bit (the agents are the clock from power-on to disarm; no wall-clock grace
    decides anything)."""
    _res, quiet, agents = several_flight
    pos_quiet = {i: agents[i]["log"]["pos_m"] for i in range(1, 7)}
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        loaded, pos_loaded = _fly_library(tmp_path, "loaded")
    finally:
        hog.kill()
        hog.wait()
    assert quiet["outcome"] == loaded["outcome"] == "success"
    assert quiet["steps"] == loaded["steps"]
    assert quiet["final_rmse_m"] == loaded["final_rmse_m"] and quiet["max_rmse_m"] == loaded["max_rmse_m"]
    for i in pos_quiet:
        assert pos_quiet[i] == pos_loaded[i], f"vehicle {i} flew differently under load"
    assert quiet["sync_timeouts"] == loaded["sync_timeouts"] == 0


@pytest.mark.timeout(1200)
def test_signed_lockstep_flight_with_a_reboot_drill_is_bit_identical_under_cpu_load(tmp_path):
    """A signed flight (every link and the ground station) with a chaos drill (vehicle 4
    rebooted from the GCS port at controlled step 60: the SITL holds the world at that step
    while the ground station acts) flies the same quiet and with a CPU-bound process beside
    it: same steps, same outcome per vehicle, same logged positions to the bit."""
    key = tmp_path / "key.txt"
    key.write_text("determinism under load\n")
    kw = {"signing_key_file": str(key), "chaos": "reboot:4@60"}
    quiet, pos_quiet = _fly_library(tmp_path, "quiet", **kw)
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        loaded, pos_loaded = _fly_library(tmp_path, "loaded", **kw)
    finally:
        hog.kill()
        hog.wait()
    for s in (quiet, loaded):
        assert s["signed"] and s["outcome"] == "success", s["outcome"]
        assert [c["done"] for c in s["chaos"]] == [True], s["chaos"]
        assert s["outcomes"]["4"] == "vehicle_rebooted"
    assert quiet["outcomes"] == loaded["outcomes"]
    assert quiet["steps"] == loaded["steps"]
    assert quiet["chaos"][0]["at_step"] == loaded["chaos"][0]["at_step"] == 60
    for i in pos_quiet:
        assert pos_quiet[i] == pos_loaded[i], f"vehicle {i} flew differently under load"
    assert quiet["sync_timeouts"] == loaded["sync_timeouts"] == 0
