"""--goal-from-mission's pure part: the last NAV_WAYPOINT of a downloaded mission, in the
mission frame through the one geodesy, and each refusal as one line."""

from types import SimpleNamespace

import pytest
from pymavlink.dialects.v20 import common as M

from uavbridge.flight.mission_goal import MissionGoalError, goal_of_items, mavutil_url, scenario_with_goal
from uavbridge.models.geodesy import DEFAULT_ORIGIN, GeoPoint, to_e7, to_geodetic
from uavbridge.scenario import builtin

ORIGIN = GeoPoint(*DEFAULT_ORIGIN)


def item(seq, north, east, command=M.MAV_CMD_NAV_WAYPOINT, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
    lat, lon, _ = to_e7(to_geodetic(north, east, 0.0, ORIGIN))
    return SimpleNamespace(seq=seq, command=command, frame=frame, x=lat, y=lon, z=10.0)


def test_the_last_nav_waypoint_is_the_goal_in_the_mission_frame():
    items = [item(0, 0.0, 0.0, command=M.MAV_CMD_NAV_TAKEOFF), item(1, 100.0, 50.0), item(2, 260.0, 200.0),
             item(3, 0.0, 0.0, command=M.MAV_CMD_DO_CHANGE_SPEED, frame=M.MAV_FRAME_MISSION)]
    n, e = goal_of_items(items, ORIGIN, 5)
    # degE7 is ~1.1 cm: the round trip through the wire format is within it
    assert n == pytest.approx(260.0, abs=0.02) and e == pytest.approx(200.0, abs=0.02)
    # about another mission origin, the same point moves by the origins' offset
    other = to_geodetic(100.0, -40.0, 0.0, ORIGIN)
    n2, e2 = goal_of_items(items, other, 5)
    assert n2 == pytest.approx(160.0, abs=0.05) and e2 == pytest.approx(240.0, abs=0.05)


@pytest.mark.parametrize("items, needle", [
    ([], "vehicle 5 (the leader) has no mission"),
    ([item(0, 1.0, 1.0, command=M.MAV_CMD_NAV_LAND)], "1 item(s) and no NAV_WAYPOINT"),
    ([item(0, 1.0, 1.0, frame=M.MAV_FRAME_LOCAL_NED)], "item 0) is in frame 1, not a global"),
    ([SimpleNamespace(seq=0, command=M.MAV_CMD_NAV_WAYPOINT, frame=M.MAV_FRAME_GLOBAL_INT, x=950_000_000, y=0, z=0)],
     "latitude/longitude out of range"),
])
def test_no_goal_is_one_line(items, needle):
    with pytest.raises(MissionGoalError) as exc:
        goal_of_items(items, ORIGIN, 5)
    msg = str(exc.value)
    assert needle in msg and "\n" not in msg and msg.startswith("--goal-from-mission: ")


def test_the_goal_is_checked_as_a_scenario_goal():
    sc = builtin("several")
    moved = scenario_with_goal(sc, (500.0, 300.0), 1)
    assert moved.goal_m == (500.0, 300.0) and moved.start_m == sc.start_m and moved.obstacles == sc.obstacles
    assert moved.formation == sc.formation
    with pytest.raises(MissionGoalError, match="goal: .* is outside the arena"):
        scenario_with_goal(sc, (-50.0, 10.0), 1)
    with pytest.raises(MissionGoalError, match=r"goal: \[300.0, 310.0\] is inside obstacles\[1\]"):
        scenario_with_goal(sc, (300.0, 310.0), 1)


def test_mavutil_url_keeps_our_directions():
    assert mavutil_url("udpin:127.0.0.1:14540") == "udpin:127.0.0.1:14540"
    assert mavutil_url("udp:127.0.0.1:14580") == "udpout:127.0.0.1:14580"  # ours sends; mavutil's udp: listens
    assert mavutil_url("tcpout://127.0.0.1:5760") == "tcp:127.0.0.1:5760"
