"""The flight monitor's real-time lag watch (uavbridge.flight.monitor): one warning with the
measured lag when the swarm's clock falls behind wall time x speed, none when it keeps up
or in lockstep."""

from __future__ import annotations

import io
import logging

from uavbridge.config import Config
from uavbridge.flight.monitor import StatusMonitor
from uavbridge.runtime.cores import Mission
from uavbridge.runtime.wire import StateSample
from uavbridge.scenario import builtin


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def fly(monitor: StatusMonitor, clock: FakeClock, vehicle_s_per_wall_s: float, wall_s: float) -> None:
    """Leader samples every 0.1 s of wall time whose stamps advance at the given rate."""
    leader = monitor.mission.consensus.leader_id
    stamp = 0.0
    for k in range(int(wall_s / 0.1)):
        monitor.on_sample(StateSample(leader, k, int(stamp), 0, (0.0, 0.0), (0.0, 0.0), 0.0, 0.0), 0)
        clock.t += 0.1
        stamp += 100.0 * vehicle_s_per_wall_s


def make(speed, clock):
    cfg = Config()
    return StatusMonitor(Mission.from_scenario(builtin("several"), cfg), cfg, stream=io.StringIO(), enabled=False,
                         realtime_speed=speed, clock=clock)


def test_a_swarm_that_falls_behind_is_warned_once_with_its_lag(caplog):
    clock = FakeClock()
    m = make(4.0, clock)
    with caplog.at_level(logging.WARNING, logger="uavbridge.flight.monitor"):
        fly(m, clock, 2.5, 20.0)  # asked x4, the machine gives x2.5
    warnings = [r for r in caplog.records if "cannot keep up" in r.getMessage()]
    assert len(warnings) == 1
    rep = m.lag_report()
    assert rep["warned"] and abs(rep["speed_achieved"] - 2.5) < 0.05
    assert abs(rep["lag_s"] - 1.5 * 19.9) < 0.5 and rep["max_lag_s"] >= rep["lag_s"] - 1e-9
    assert "x2.5" in warnings[0].getMessage() or "x2.50" in warnings[0].getMessage()


def test_a_swarm_that_keeps_up_is_not_warned(caplog):
    clock = FakeClock()
    m = make(4.0, clock)
    with caplog.at_level(logging.WARNING, logger="uavbridge.flight.monitor"):
        fly(m, clock, 3.9, 30.0)  # 2.5 % slow: jitter, not a lag
    assert not [r for r in caplog.records if "cannot keep up" in r.getMessage()]
    assert m.lag_report()["warned"] is False


def test_lockstep_has_no_schedule():
    clock = FakeClock()
    m = make(None, clock)
    fly(m, clock, 0.5, 20.0)
    assert m.lag_report() is None and not m.lag_warned


def test_a_restarted_leader_clock_does_not_read_as_a_lag(caplog):
    clock = FakeClock()
    m = make(1.0, clock)
    with caplog.at_level(logging.WARNING, logger="uavbridge.flight.monitor"):
        fly(m, clock, 1.0, 10.0)
        fly(m, clock, 1.0, 10.0)  # stamps start again at 0 (a reboot): a new reference
    assert not m.lag_warned and abs(m.lag_report()["lag_s"]) < 0.2
