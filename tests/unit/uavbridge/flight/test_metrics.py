"""The flight summary's inter-vehicle contacts (uavbridge.flight.metrics): pairs of discs
that start touching, among the vehicles up there."""

from __future__ import annotations

import math

from uavbridge.config import Config
from uavbridge.flight.metrics import flight_summary
from uavbridge.runtime.cores import Mission
from uavbridge.runtime.results import AgentResult, FlightLog
from uavbridge.scenario import builtin


def _result(i: int, role: str, outcome: str, track: list[tuple[float, float]], stamps: list[int]) -> AgentResult:
    log = FlightLog()
    for s, p in zip(stamps, track):
        log.stamp_ms.append(s)
        log.pos_m.append(p)
        log.heading_rad.append(0.0)
        log.speed_m_s.append(0.0)
        log.cmd.append((0.0, 0.0))
        log.gains.append((math.nan, math.nan, math.nan))
        log.clearance_m.append(math.inf)
        log.heard.append({})
        log.leader_age_ms.append(0)
        log.holding.append(False)
    return AgentResult(i, role, outcome, len(stamps), log, {}, {}, [], 0, True)


def _flight(outcome_of_3: str):
    """Six vehicles apart; vehicle 2 flies east over the point where vehicle 3 stopped
    logging at step 5 (its agent ended there)."""
    cfg = Config()
    mission = Mission.from_scenario(builtin("several"), cfg)
    stamps = [k * 100 for k in range(20)]
    results = {1: _result(1, "leader", "success", [(0.0, 0.0)] * 20, stamps)}
    results[2] = _result(2, "follower", "leader_done", [(100.0, 10.0 * k) for k in range(20)], stamps)
    results[3] = _result(3, "follower", outcome_of_3, [(100.0, 100.0)] * 6, stamps[:6])
    for i in (4, 5, 6):
        results[i] = _result(i, "follower", "leader_done", [(300.0 + 50 * i, 0.0)] * 20, stamps)
    return flight_summary(results, mission, cfg)[0]


def test_a_rebooted_vehicle_on_the_ground_is_no_contact():
    assert _flight("vehicle_rebooted")["inter_vehicle_collisions"] == 0


def test_a_vehicle_whose_agent_ended_in_the_air_still_counts():
    # a killed agent's or a crashed vehicle's body is still up there: flying through it is a contact
    assert _flight("vehicle_crashed")["inter_vehicle_collisions"] == 1
