"""End to end: `uavbridge fly --connect` flies a swarm that something else started — here
`uavbridge sitl` on its own, exactly as a user would point the agents at a PX4 or
ArduPilot SITL swarm: no SITL is started by fly, the vehicles are found from their
MAVLink URLs (or the SITL's ports file)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from pathlib import Path

import pytest
from logs_helpers import SHORT_SCENARIO, mavlogdump
from pymavlink.dialects.v20 import common as mavlink2

from uavbridge.mavlink.ports import free_port_plan
from uavbridge.mavlink.protocol import ARDUPILOT_MODES

pytestmark = pytest.mark.timeout(900)


def start_sitl(sitl_process, tmp_path: Path, n: int, *flags: str, scenario: str = "several", autopilot: str = "px4"
               ) -> tuple[subprocess.Popen, dict, Path]:
    """The SITL (`python -m sim_sitl`, what `uavbridge sitl` runs) as its own process on free
    ports (``autopilot``'s layout), flying ``scenario``; returns (process, ports, its ports
    file) once it listens."""
    plan = free_port_plan(autopilot, n)
    proc, ports = sitl_process("-n", str(n), "--scenario", scenario, "--autopilot", autopilot, *plan.to_argv(), *flags,
                               timeout_s=600)
    return proc, ports, tmp_path / "ports0.json"


def fly_connect(tmp_path: Path, connect: str, *flags: str, timeout_s: float = 600.0, scenario: str = "several"):
    out = tmp_path / "log"
    p = subprocess.run([sys.executable, "-m", "uavbridge", "fly", "--connect", connect, "-s", scenario,
                        "--log", str(out), "--no-status", "--no-plot", *flags],
                       capture_output=True, text=True, timeout=timeout_s)
    summary = json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else {}
    return p, summary, out


def test_fly_connect_flies_a_sitl_it_did_not_start(sitl_process, tmp_path):
    """Real time, the SITL's own defaults: each vehicle its own EKF origin and boot clock (as
    a PX4/ArduPilot swarm), which the agents put into one mission frame and swarm clock.
    (The short mission: this test is about finding and flying the vehicles, not distance.)"""
    proc, ports, _ = start_sitl(sitl_process, tmp_path, 6, "--speed", "2", scenario=SHORT_SCENARIO)
    urls = ",".join(v["agent_url"] for v in sorted(ports["vehicles"], key=lambda v: v["sysid"]))
    p, summary, out = fly_connect(tmp_path, urls, "--gcs-port", str(ports["gcs_port"]), scenario=SHORT_SCENARIO)
    assert proc.poll() is None, "fly must not stop a SITL it did not start"
    # real time on a shared machine is not reproducible (the lockstep test below is): the
    # flight must be a whole one, whatever its outcome
    assert p.returncode in (0, 1), p.stderr[-3000:]
    assert summary["target"] == "connect" and summary["connect"] == urls.split(",")
    assert summary["outcome"] in ("success", "collision", "vehicle_crashed", "out_of_bounds", "timeout"), summary
    assert summary["steps"] > 100 and not summary["errors"], summary.get("errors")
    assert not (out / "sitl.log").exists(), "no SITL is started with --connect"
    assert len(summary["landed"]) == 6 and all(summary["landed"].values()), summary["landed"]
    assert set(summary["tlogs"]) == {str(i) for i in range(1, 7)}
    assert (out / "gcs.tlog").stat().st_size > 0  # the ground station heard the swarm's GCS stream


def test_fly_connect_flies_an_ardupilot_swarm_over_tcp(sitl_process, tmp_path):
    """ArduPilot SITL as a user points MAVProxy/MAVSDK at it: one `tcp:127.0.0.1:5760+10k`
    per vehicle (here moved to free ports), each vehicle its own EKF origin and boot clock
    (the SITL's defaults). That TCP port is ArduPilot's SERIAL0, which streams at its
    ground-station rates and may send positions before its clock and origin: the agents
    ask for one message per step and wait for the frame, so the short mission ends as
    over UDP (success, ~134 steps at 10 Hz; with neither, measured at a443c44: 49 steps
    stamped on the vehicles' own clocks and an 84 m final RMSE, or 5 Hz telemetry).
    The mode logic is ArduCopter's: GUIDED, arm, NAV_TAKEOFF, setpoints in GUIDED, BRAKE,
    LAND; never PX4's OFFBOARD."""
    proc, ports, _ = start_sitl(sitl_process, tmp_path, 6, "--speed", "2", scenario=SHORT_SCENARIO,
                                autopilot="ardupilot")
    vehicles = sorted(ports["vehicles"], key=lambda v: v["sysid"])
    urls = ",".join(f"tcp:127.0.0.1:{v['tcp_port']}" for v in vehicles)
    p, summary, out = fly_connect(tmp_path, urls, "--gcs-port", str(ports["gcs_port"]), scenario=SHORT_SCENARIO)
    assert proc.poll() is None, "fly must not stop a SITL it did not start"
    assert p.returncode == 0, p.stderr[-3000:]
    assert summary["target"] == "connect" and summary["connect"] == urls.split(",")
    assert summary["outcome"] == "success" and not summary["errors"], summary.get("errors")
    # 10 Hz on the vehicle clock, one mission frame: a full flight in formation. Judged by
    # the swarm verdict after the settling (every follower heard and within
    # SLOT_TOLERANCE_M of its slot, no contact), not by the worst RMSE on the way: this is
    # a real-time flight, whose transient formation error grows with how late a loaded
    # machine runs each agent (max RMSE 10 m here idle, 35.5 m under load 5-11), while a
    # wrong frame or clock (84 m final RMSE, no follower in its slot) never settles
    assert summary["steps"] > 100, summary["steps"]
    assert summary["swarm_success"] and summary["followers_not_heard"] == 0, {
        k: summary.get(k) for k in ("slot_error_m", "rmse_settled_m", "settled", "settle_steps", "max_rmse_m",
                                    "inter_vehicle_collisions", "follower_obstacle_collisions")}
    assert len(summary["landed"]) == 6 and all(summary["landed"].values()), summary["landed"]
    for i in range(1, 7):
        st = summary["link_stats"][str(i)]
        assert st["rx_datagrams"] == 0 and st["rx_packets"] > 100, st  # a TCP stream, not UDP
    cmds = [m["data"] for m in mavlogdump(out / "vehicle_1.tlog", "COMMAND_LONG")]
    order = [c["command"] for c in cmds]
    modes = {int(c["param2"]) for c in cmds if c["command"] == mavlink2.MAV_CMD_DO_SET_MODE}
    guided, brake = ARDUPILOT_MODES["guided"], ARDUPILOT_MODES["brake"]
    assert modes == {guided, brake}, modes
    first_guided = next(i for i, c in enumerate(cmds) if c["command"] == mavlink2.MAV_CMD_DO_SET_MODE
                        and int(c["param2"]) == guided)
    assert first_guided < order.index(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM) < order.index(mavlink2.MAV_CMD_NAV_TAKEOFF)
    intervals = {int(c["param1"]): c["param2"] for c in cmds if c["command"] == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL}
    assert intervals.get(mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED) == 100_000.0, intervals
    beats = {m["data"]["custom_mode"] for m in mavlogdump(out / "vehicle_1.tlog", "HEARTBEAT")
             if m["meta"]["srcSystem"] == 1}
    assert guided in beats and beats <= set(ARDUPILOT_MODES.values()), beats


def upload_waypoints(url: str, sysid: int, points_ned: list[tuple[float, float]]) -> int:
    """What a ground station does: upload NAV_WAYPOINTs (mission frame north/east about
    the default origin, the SITL's --home) to vehicle ``sysid`` with pymavlink; returns the
    MISSION_ACK result."""
    from pymavlink import mavutil

    from uavbridge.models.geodesy import DEFAULT_ORIGIN, GeoPoint, to_e7, to_geodetic
    master = mavutil.mavlink_connection(url, source_system=255, source_component=190)
    try:
        deadline = time.monotonic() + 120
        while True:
            hb = master.recv_match(type="HEARTBEAT", blocking=True, timeout=1)
            if hb is not None and hb.get_srcSystem() == sysid:
                break
            assert time.monotonic() < deadline, "no HEARTBEAT"
        items = [to_e7(to_geodetic(n, e, 0.0, GeoPoint(*DEFAULT_ORIGIN))) for n, e in points_ned]
        master.mav.mission_count_send(sysid, 1, len(items), mavlink2.MAV_MISSION_TYPE_MISSION)
        while True:
            m = master.recv_match(type=["MISSION_REQUEST_INT", "MISSION_ACK"], blocking=True, timeout=5)
            assert m is not None, "no MISSION_REQUEST_INT / MISSION_ACK"
            if m.get_srcSystem() != sysid:
                continue
            if m.get_type() == "MISSION_ACK":
                return m.type
            lat, lon, _ = items[m.seq]
            master.mav.mission_item_int_send(sysid, 1, m.seq, mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                                             mavlink2.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, math.nan, lat, lon, 10.0,
                                             mavlink2.MAV_MISSION_TYPE_MISSION)
    finally:
        master.close()


def test_fly_connect_takes_its_goal_from_the_mission_uploaded_to_the_leader(sitl_process, tmp_path):
    """A ground station uploads a mission to the leader's vehicle; `fly --connect ...
    --goal-from-mission` downloads it and flies the swarm to its last NAV_WAYPOINT instead of
    the scenario's goal. Before the upload, the same command is refused with one line."""
    from uavbridge.config import Config
    from uavbridge.scenario import resolve_one

    sc = resolve_one(SHORT_SCENARIO, "test")
    leader = sc.consensus(Config().consensus).leader_id
    proc, ports, _ = start_sitl(sitl_process, tmp_path, 6, "--speed", "2", scenario=SHORT_SCENARIO)
    vehicles = sorted(ports["vehicles"], key=lambda v: v["sysid"])
    urls = ",".join(v["agent_url"] for v in vehicles)
    p, _summary, _ = fly_connect(tmp_path, urls, "--goal-from-mission", scenario=SHORT_SCENARIO, timeout_s=600)
    assert p.returncode == 2, p.stderr[-2000:]
    assert p.stderr.strip().splitlines()[-1] == (f"uavbridge: error: --goal-from-mission: vehicle {leader} (the leader) "
                                                 "has no mission: upload one with a NAV_WAYPOINT first "
                                                 "(QGroundControl, MAVProxy `wp load`, MAVSDK mission upload)")
    goal = (260.0, 200.0)  # the scenario's is (230, 250)
    assert upload_waypoints(vehicles[leader - 1]["agent_url"], leader, [(150.0, 150.0), goal]) == \
        mavlink2.MAV_MISSION_ACCEPTED
    p, summary, out = fly_connect(tmp_path, urls, "--goal-from-mission", "--gcs-port", str(ports["gcs_port"]),
                                  scenario=SHORT_SCENARIO)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "--goal-from-mission: goal 260.0, 200.0 m" in p.stderr
    flown = json.loads((out / "scenario.json").read_text())
    assert flown["goal"] == pytest.approx(list(goal), abs=0.02)
    assert summary["outcome"] == "success" and summary["steps"] > 100
    rows = [json.loads(ln) for ln in (out / f"agent_{leader}.jsonl").read_text().splitlines()]
    last = [r for r in rows if r["type"] == "step"][-1]["pos_m"]
    assert math.dist(last, goal) <= flown["goal_radius"] + 1.0, last


@pytest.mark.xdist_group("several-flight")  # with xdist: one worker flies the shared reference flight
def test_fly_connect_lockstep_from_a_ports_file_is_the_bundled_flight(sitl_process, tmp_path, several_flight):
    """Pointed at `uavbridge sitl --lockstep --lockstep-expect 6` through its ports file, the
    same agents fly the same lockstep flight `fly --sitl` flies (same steps; the reference
    is the session's flight of `several`, conftest.several_flight)."""
    # one shared origin and clock, as fly --sitl starts its SITL: the two flights are then bit-exact
    proc, ports, ports_file = start_sitl(sitl_process, tmp_path, 6, "--lockstep", "--lockstep-expect", "6", "--speed", "20",
                                         "--shared-origin", "--no-stagger-boot")
    assert ports_file.is_file()
    p, summary, _ = fly_connect(tmp_path, str(ports_file), "--lockstep", "--gcs-port", str(ports["gcs_port"]))
    assert p.returncode == 0, p.stderr[-3000:]
    _res, ref_summary, _agents = several_flight
    assert summary["lockstep"] and summary["outcome"] == ref_summary["outcome"] == "success"
    assert summary["steps"] == ref_summary["steps"]


@pytest.mark.parametrize("flags, needle", [
    (["--connect", "udpin:127.0.0.1:1"], "1 URL(s) for a mission of 6 vehicles"),
    (["--connect", ",".join(["udpin:127.0.0.1:2"] * 6)], "the same URL twice"),
    (["--connect", ",".join(f"serial:/dev/x{i}" for i in range(6))], "bad MAVLink URL"),
    (["--connect", ",".join(f"udpin:127.0.0.1:{40000 + i}" for i in range(6)), "--chaos", "reboot:2@10"],
     "--chaos needs the bundled SITL"),
    (["--gcs-port", "14550"], "are for --connect only"),
    (["--connect", "{tmp}/missing-ports.json"], "missing-ports.json"),
    (["--goal-from-mission"], "--goal-from-mission needs --connect"),
])
def test_fly_connect_bad_flags_are_one_line(tmp_path, flags, needle):
    flags = [f.replace("{tmp}", str(tmp_path)) for f in flags]
    # apf-escape: the flag is checked after the controller is built, and td3-apf's policy costs a torch import
    p = subprocess.run([sys.executable, "-m", "uavbridge", "fly", "-s", "several", "-c", "apf-escape",
                        "--log", str(tmp_path / "l"), *flags], capture_output=True, text=True, timeout=600)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("uavbridge: error:") and needle in lines[0], p.stderr
