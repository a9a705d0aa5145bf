"""The fault matrix's judge on synthetic flights (fast): every expectation of issue 7 can
fail — an undefined end state, a vehicle left in the air, an inter-vehicle collision (from
the summary or as reported by a vehicle), a follower step flown on a stale leader state, a
missing rejoin / leader-lost / failsafe re-engage / reboot / crash report."""

import pytest

from uavbridge.errors import UserError
from uavbridge.tools import fault_matrix as fm

ROWS = {r.name: r for r in fm.ROWS}


def agent(outcome, ages=(0, 0, 0), holding=(False, False, False), events=()):
    return {"outcome": outcome, "log": {"leader_age_ms": list(ages), "holding": list(holding)}, "events": list(events)}


def flight(outcomes=None, landed=None, iv=0, events=None, errors=None, **agents_kw):
    outcomes = outcomes or {i: ("success" if i == 5 else "leader_done") for i in range(1, 7)}
    agents = {i: agents_kw.get(f"a{i}") or agent(o) for i, o in outcomes.items()}
    summary = {"outcomes": {str(i): agents[i]["outcome"] for i in agents},
               "landed": {str(i): True for i in agents} if landed is None else landed,
               "inter_vehicle_collisions": iv, "events": events or {str(i): [] for i in agents},
               "errors": errors or {}, "max_rmse_m": 10.0, "min_clearance_m": 5.0, "stopped": False}
    return summary, agents


def verdict(row, summary, agents):
    return fm.judge(ROWS[row], summary, agents, 5, 6)


def failed(res):
    return [c for c, ok, _ in res.checks if not ok]


def test_a_clean_baseline_passes():
    res = verdict("none", *flight())
    assert res.passed and res.outcome == "arrived"


def test_undefined_outcome_error_or_hang_fails():
    s, a = flight(outcomes={1: "running", 2: "leader_done", 3: "leader_done", 4: "leader_done", 5: "success",
                            6: "leader_done"})
    assert failed(verdict("loss10", s, a)) == ["defined end state"]
    s, a = flight(errors={"2": "control: ValueError: boom"})
    assert failed(verdict("loss10", s, a)) == ["defined end state"]
    s, a = flight()
    s["stopped"] = True
    assert "defined end state" in failed(verdict("loss10", s, a))


def test_vehicle_left_airborne_fails():
    s, a = flight(landed={str(i): i != 3 for i in range(1, 7)})
    assert failed(verdict("delay100", s, a)) == ["every vehicle on the ground"]
    s["gcs_landing"] = {"3": "landed"}  # the ground station landed it
    assert verdict("delay100", s, a).passed


def test_collisions_fail_up_to_30_percent_and_are_reported_at_50():
    s, a = flight(iv=1)
    assert failed(verdict("loss30", s, a)) == ["no inter-vehicle collision"]
    assert verdict("loss50", s, a).passed and verdict("loss50", s, a).collisions == 1
    ev = {str(i): [] for i in range(1, 7)}
    ev["6"] = [[13300, "vehicle_crashed", "armed True, mode hold: Collision with vehicle 2: stopped"]]
    s, a = flight(events=ev)  # the flight summary missed it, the vehicle did not
    assert failed(verdict("delay300", s, a)) == ["no inter-vehicle collision"]


def test_a_step_flown_on_a_stale_leader_fails():
    s, a = flight(a2=agent("leader_done", ages=(0, 1100, 1200), holding=(False, True, False)))
    res = verdict("loss50", s, a)
    assert failed(res) == ["no follower flew on a stale leader state"] and res.stale_steps == 1 and res.holds == 1
    s, a = flight(a2=agent("leader_done", ages=(0, None), holding=(False, False)))
    assert failed(verdict("loss50", s, a)) == ["no follower flew on a stale leader state"]


def test_row_specific_expectations_fail_when_missing():
    s, a = flight()
    assert failed(verdict("follower_kill", s, a)) == ["killed follower rejoined"]
    s["events"]["3"] = [[1, "rejoined", ""]]
    assert verdict("follower_kill", s, a).passed
    s, a = flight()
    assert failed(verdict("leader_kill", s, a)) == ["followers detected it, held, landed"]
    lost = {i: ("no_result" if i == 5 else "leader_lost") for i in range(1, 7)}
    ev = {str(i): ([[1, "leader_stale", "left"], [2, "leader_lost", ""]] if i != 5 else []) for i in range(1, 7)}
    s, a = flight(outcomes=lost, events=ev, errors={"5": "agent process left no result (killed by SIGKILL)"})
    res = verdict("leader_kill", s, a)
    assert res.passed and res.outcome.startswith("holding")
    s, a = flight()
    s["events"]["2"] = [[1, "link_silent", ""], [2, "link_back", ""], [2, "failsafe", "hold"]]
    assert failed(verdict("silence", s, a)) == ["silenced link back, failsafe re-engaged"]
    s["events"]["2"].append([3, "failsafe_recovered", "hold"])
    assert verdict("silence", s, a).passed
    s, a = flight()
    assert failed(verdict("reboot", s, a)) == ["reboot reported"]
    assert failed(verdict("collision", s, a)) == ["collision reported"]


def test_rows_flag_and_table():
    assert [r.name for r in fm.parse_rows("reboot,none")] == ["none", "reboot"]
    with pytest.raises(UserError, match="bogus"):
        fm.parse_rows("none,bogus")
    res = verdict("none", *flight())
    md = fm.table([res]).splitlines()
    assert md[0].startswith("| row | fault | outcome") and md[2].startswith("| none | no fault (baseline) | arrived |")
    assert md[2].rstrip(" |").endswith("pass")
    assert "1,2,3,4,6: leader_done, on ground; 5: success, on ground" in md[2]


def test_the_swarm_must_keep_flying_up_to_30_percent():
    """A row whose flight ended early in a defined but failed state (every vehicle left
    offboard) fails where the issue expects the swarm to keep flying."""
    s, a = flight(outcomes={i: "left_offboard:hold" for i in range(1, 7)})
    assert failed(verdict("delay300", s, a)) == ["arrived"]
    assert verdict("loss50", s, a).passed and verdict("loss50", s, a).outcome == "left_offboard:hold"
