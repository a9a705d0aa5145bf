"""Fault matrix, drill rows (`uavbridge fly --chaos`, all in lockstep, the link silence
too: 20 steps of the vehicle clock): a follower agent killed and restarted, the leader agent killed, one vehicle's
MAVLink link silenced for 2 s, a vehicle rebooted, a vehicle collision. Each: a defined end
state, everyone on the ground, no inter-vehicle collision, no follower step on a stale
leader state, and the row's own story in the agents' events."""

import json
from pathlib import Path

import pytest

from logs_helpers import sitl_stats
from matrix_helpers import assert_row_basics, fly_row

pytestmark = [pytest.mark.expensive, pytest.mark.timeout(600)]


def names(summary, uav):
    return [e[1] for e in summary["events"][str(uav)]]


def test_follower_killed_and_restarted_rejoins(tmp_path):
    res, summary, agents = fly_row("follower_kill", tmp_path)
    assert_row_basics(res, summary, agents)
    kill, restart = summary["chaos"]
    assert kill["done"] and restart["done"] and restart["at_step"] >= 110, summary["chaos"]
    # restarted with the same arguments: one log, both runs, two processes
    starts = [json.loads(ln) for ln in (Path(res.log_dir) / "agent_3.jsonl").read_text().splitlines()
              if '"type":"start"' in ln]
    assert len(starts) == 2 and starts[0]["pid"] != starts[1]["pid"]
    assert "restarted" in summary["errors"]["3"]
    assert "rejoined" in names(summary, 3) and summary["outcomes"]["3"] == "leader_done"
    for i in (1, 2, 4, 5, 6):  # the others saw it go and come back, and flew on
        ev = [e[1:] for e in summary["events"][str(i)]]
        assert ["neighbour_lost", "uav 3 left"] in ev and ["neighbour_back", "uav 3"] in ev
    assert summary["outcome"] == "success"


def test_leader_killed_followers_hold_report_and_land(tmp_path):
    res, summary, agents = fly_row("leader_kill", tmp_path)
    assert_row_basics(res, summary, agents)
    for i in (1, 2, 3, 4, 6):
        ev = summary["events"][str(i)]
        stale = [e for e in ev if e[1] == "leader_stale"]
        lost = [e for e in ev if e[1] == "leader_lost"]
        assert stale and stale[0][2] == "left" and lost  # liveliness: detected at once
        assert lost[0][0] - stale[0][0] == 3000  # held for leader_lost_s, then gave up
        assert summary["outcomes"][str(i)] == "leader_lost" and summary["landed"][str(i)]
        assert sum(agents[i]["log"]["holding"]) == 30  # 3 s of zero-velocity hold
    assert res.outcome.startswith("holding")


def test_link_silenced_failsafe_holds_agent_re_engages(tmp_path):
    res, summary, agents = fly_row("silence", tmp_path)
    assert_row_basics(res, summary, agents)
    ev = names(summary, 2)
    order = [e for e in ev if e in ("link_silent", "link_back", "failsafe", "failsafe_recovered")]
    assert order == ["link_silent", "link_back", "failsafe", "failsafe_recovered"]
    # lockstep: the SITL silenced vehicle 2's API link for 20 steps of the vehicle clock
    assert sitl_stats(Path(res.log_dir))["silenced_tx"] > 0
    silent = [e for e in summary["events"]["2"] if e[1] == "link_silent"]
    assert len(silent) == 1 and "2100 ms (vehicle clock)" in silent[0][2], silent
    assert summary["outcomes"]["2"] == "leader_done" and summary["outcome"] == "success"


def test_vehicle_reboot_is_an_outcome(tmp_path):
    res, summary, agents = fly_row("reboot", tmp_path)
    assert_row_basics(res, summary, agents)
    (c,) = summary["chaos"]
    assert c["done"] and "ACCEPTED" in c["detail"], c  # forced from the GCS port
    st = sitl_stats(Path(res.log_dir))
    # the world did not wait for the rebooted vehicle's agent once it had gone (no watchdog)
    assert st["reboots"] == 1 and st["lockstep_timeouts"] == 0, st
    assert not summary["gcs_landing"].get("4", "").startswith("not")
    assert summary["outcomes"]["4"] == "vehicle_rebooted" and not summary["errors"]
    assert "vehicle_rebooted" in names(summary, 4)
    assert summary["outcome"] == "success"


def test_vehicle_collision_is_reported(tmp_path):
    res, summary, agents = fly_row("collision", tmp_path)
    assert_row_basics(res, summary, agents)
    crashed = [i for i, o in summary["outcomes"].items() if o == "vehicle_crashed"]
    assert crashed and not summary["errors"]
    for i in crashed:
        assert any(e[1] == "vehicle_crashed" and "Collision with" in e[2] for e in summary["events"][i])
