"""The fault supervisor on its own: pure, no I/O. Each test feeds it observations and
checks the actions it returns and the state it moves to."""

import math

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from uavbridge.runtime import supervision as S
from uavbridge.runtime.supervision import (EndFlight, Hold, LinkState, ReEngage, RecoveryState, Report, Supervisor,
                                           SupervisorConfig)

LEADER_ID = 5


def sup(uav_id: int = 1, **kw) -> Supervisor:
    return Supervisor(SupervisorConfig(uav_id, LEADER_ID, uav_id == LEADER_ID, **kw))


def reports(actions) -> list[tuple[str, str]]:
    return [(a.event, a.detail) for a in actions if isinstance(a, Report)]


def test_constants_are_pymavlinks():
    assert (S.MAV_STATE_BOOT, S.MAV_STATE_CRITICAL, S.MAV_STATE_EMERGENCY) == (
        mavlink2.MAV_STATE_BOOT, mavlink2.MAV_STATE_CRITICAL, mavlink2.MAV_STATE_EMERGENCY)
    assert S.MAV_CMD_REQUEST_MESSAGE == mavlink2.MAV_CMD_REQUEST_MESSAGE == 512
    assert S.MAVLINK_MSG_ID_HEARTBEAT == mavlink2.MAVLINK_MSG_ID_HEARTBEAT == 0


# ---------------------------------------------------------------------------- leader
def test_leader_fresh_stale_fresh_stale_lost():
    s = sup(stale_ms=1000, leader_lost_ms=3000)
    assert s.on_leader(1000, 900, False) == (100, []) and s.leader == S.LEADER_FRESH
    age, acts = s.on_leader(2100, 1000, False)
    assert age == 1100 and acts == [Report("leader_stale", "1100 ms old"), Hold()]
    assert s.leader == S.LEADER_STALE and s.leader_unusable_since_ms == 2100
    assert s.on_leader(2200, 1000, False)[1] == [Hold()]  # reported once
    assert s.on_leader(2300, 2300, False)[1] == [Report("leader_fresh", "after 200 ms")]
    assert s.leader_unusable_since_ms is None
    s.on_leader(4000, 2300, False)  # stale again from 4000 ms
    age, acts = s.on_leader(6900, 2300, False)
    assert acts == [Hold()]
    age, acts = s.on_leader(7000, 2300, False)
    assert s.leader == S.LEADER_LOST
    assert acts == [Report("leader_lost", "no usable leader state for 3000 ms"), EndFlight("leader_lost")]


def test_a_departed_leader_is_unusable_whatever_its_last_stamp():
    s = sup()
    assert s.on_presence(LEADER_ID, False, active=True) == []  # the leader verdict reports it
    age, acts = s.on_leader(1000, 1000, left_after_heard=True)
    assert age is None and acts == [Report("leader_stale", "left"), Hold()]
    s.on_presence(LEADER_ID, True, active=True)
    assert s.on_leader(1100, 1100, False) == (0, [Report("leader_fresh", "after 100 ms")])


def test_never_heard_leader_and_the_leader_itself():
    assert sup().on_leader(0, None, False)[1] == [Report("leader_stale", "never heard"), Hold()]
    assert sup(LEADER_ID).on_leader(0, None, False) == (None, [])


# ---------------------------------------------------------------------------- neighbours
def test_neighbours_lost_and_back():
    s = sup(1, stale_ms=1000)
    fresh, acts = s.on_neighbours(2000, {2: 1900, 4: 900, LEADER_ID: 500})
    assert fresh == {2} and acts == [Report("neighbour_lost", "uav 4 1100 ms old")]  # not the leader: its own verdict
    fresh, acts = s.on_neighbours(2100, {2: 2000, 4: 900, LEADER_ID: 500})
    assert acts == [] and s.stale_neighbours == {4}
    fresh, acts = s.on_neighbours(2200, {2: 2100, 4: 2200, LEADER_ID: 2200})
    assert fresh == {2, 4, LEADER_ID} and acts == [Report("neighbour_back", "uav 4")] and not s.stale_neighbours


def test_the_leader_watches_every_neighbour():
    s = sup(LEADER_ID, stale_ms=1000)
    assert s.on_neighbours(2000, {1: 500})[1] == [Report("neighbour_lost", "uav 1 1500 ms old")]


def test_departure_is_reported_once_and_only_in_flight():
    s = sup(1)
    assert s.on_presence(3, False, active=False) == [] and s.left == {3} and not s.stale_neighbours
    s.on_presence(3, True, active=False)
    assert s.left == set()
    assert s.on_presence(3, False, active=True) == [Report("neighbour_lost", "uav 3 left")]
    assert s.on_presence(3, False, active=True) == []
    assert s.on_presence(1, False, active=True) == [] and 1 not in s.left  # itself
    fresh, acts = s.on_neighbours(1000, {3: 1000})
    assert fresh == set() and acts == []  # a departed one is not used even when its state is fresh
    s.on_presence(3, True, active=True)
    assert s.on_neighbours(1100, {3: 1100}) == ({3}, [Report("neighbour_back", "uav 3")])


# ---------------------------------------------------------------------------- link
def test_a_vehicle_clock_gap_reports_and_re_engages_once():
    s = sup(link_gap_ms=1000)
    assert s.on_telemetry(0, 10.0, active=True) == []
    assert s.on_telemetry(900, 10.9, active=True) == []
    acts = s.on_telemetry(2000, 12.0, active=True)
    assert acts == [Report("link_silent", "no telemetry for 1100 ms (vehicle clock)"),
                    Report("link_back", "after 1100 ms"), ReEngage()]
    assert s.recovery is RecoveryState.RECOVERING
    assert s.on_telemetry(3500, 13.5, active=True) == [
        Report("link_silent", "no telemetry for 1500 ms (vehicle clock)"), Report("link_back", "after 1500 ms")]
    s.recovery_over()
    assert s.recovery is RecoveryState.IDLE and s.on_telemetry(5000, 15.0, active=True)[-1] == ReEngage()


def test_a_gap_before_flight_is_nothing():
    s = sup()
    s.on_telemetry(0, 0.0, active=False)
    assert s.on_telemetry(5000, 5.0, active=False) == [] and s.recovery is RecoveryState.IDLE


def test_wall_clock_silence_is_reported_as_it_happens():
    s = sup(link_silent_s=1.5)
    assert s.on_wall_clock(100.0, active=True) == []  # no telemetry yet
    s.on_telemetry(100, 100.0, active=True)
    assert s.on_wall_clock(101.5, active=True) == []
    assert s.on_wall_clock(101.6, active=False) == []
    assert s.on_wall_clock(101.6, active=True) == [Report("link_silent", "no telemetry for 1.6 s (wall clock)")]
    assert s.link is LinkState.SILENT and s.on_wall_clock(103.0, active=True) == []  # once
    # telemetry again, no vehicle-clock gap: back, and re-engage (the failsafe may have fired)
    assert s.on_telemetry(200, 103.1, active=True) == [Report("link_back", "after 100 ms"), ReEngage()]
    assert s.link is LinkState.UP


# ---------------------------------------------------------------------------- vehicle
def test_crash_and_reboot_end_the_flight_with_the_vehicles_text():
    s = sup()
    texts = [(0.0, 6, "Takeoff"), (99.0, 2, "Collision with obstacle")]
    assert s.on_vehicle(True, "offboard", mavlink2.MAV_STATE_ACTIVE, texts, 100.0) == []
    assert s.on_vehicle(True, "hold", mavlink2.MAV_STATE_CRITICAL, texts, 100.0) == [
        Report("vehicle_crashed", "armed True, mode hold: Collision with obstacle"), EndFlight("vehicle_crashed")]
    assert s.on_vehicle(False, "hold", mavlink2.MAV_STATE_BOOT, texts, 200.0) == [
        Report("vehicle_rebooted", "armed False, mode hold"), EndFlight("vehicle_rebooted")]  # old text left out


# ---------------------------------------------------------------------------- failsafe
def test_pilot_takeover_on_a_healthy_link_is_respected():
    assert sup().on_left_offboard("posctl", [], 10.0) == [EndFlight("left_offboard:posctl")]


def test_announced_failsafe_is_re_engaged_once():
    s = sup()
    texts = [(9.0, 4, "Failsafe: offboard lost")]
    assert s.on_left_offboard("hold", texts, 10.0) == [ReEngage(), Hold()]
    assert s.on_left_offboard("hold", texts, 10.1) == [Hold()]  # re-engaging meanwhile
    s.recovery_over()
    assert s.on_left_offboard("posctl", texts, 11.0) == [EndFlight("left_offboard:posctl")]  # acted on already
    assert s.on_left_offboard("hold", [(9.0, 4, "Failsafe")], 13.0) == [EndFlight("left_offboard:hold")]  # too old


def test_recovery_decisions():
    s = sup(failsafe_retries=2)
    assert s.recovery_mode("offboard", over=False) == []
    assert s.recovery_mode("hold", over=True) == []
    assert s.recovery_mode("hold", over=False) == [Report("failsafe", "hold")]
    assert s.reengage_failed(1, "hold") == []
    assert s.reengage_failed(2, "hold") == [EndFlight("failsafe:hold")]
    assert s.reengaged("hold") == [Report("failsafe_recovered", "hold")]
    assert sup(failsafe_retries=0).recovery_mode("hold", over=False) == [Report("failsafe", "hold"),
                                                                        EndFlight("failsafe:hold")]


@pytest.mark.parametrize("texts, want", [
    ([], None), ([(5.0, 4, "Failsafe")], 5.0), ([(5.0, 4, "Failsafe"), (5.5, 6, "other")], 5.0),
    ([(5.0, 4, "Failsafe"), "garbage"], 5.0), ([(1.0, 4, "Failsafe")], None)])
def test_failsafe_text_time(texts, want):
    assert S.failsafe_text_time(texts, 6.0, -math.inf) == want
    assert S.failsafe_text_time(texts, 6.0, 5.0) is None
