"""Lockstep: the world may wait long (a hold at a drill's step, an agent process starting on
a loaded machine); the vehicle's HEARTBEATs go on meanwhile, so the wall-clock link watchdog
counts them (``alive_s``) and reports only a link that brings nothing at all."""

from uavbridge.runtime.supervision import LinkState, Report, Supervisor, SupervisorConfig


def test_a_waiting_world_with_heartbeats_is_not_a_silent_link():
    s = Supervisor(SupervisorConfig(1, 5, False, link_silent_s=30.0))
    s.on_telemetry(100, 100.0, active=True)  # the last step's telemetry; then the world waits
    assert s.on_wall_clock(160.0, active=True, alive_s=159.5) == []  # a HEARTBEAT half a second ago
    assert s.link is LinkState.UP
    # nothing at all for 30 s: a hung link, reported once
    assert s.on_wall_clock(190.0, active=True, alive_s=159.5) == [
        Report("link_silent", "no telemetry for 30.5 s (wall clock)")]
    assert s.link is LinkState.SILENT


def test_without_alive_the_telemetry_alone_counts():
    s = Supervisor(SupervisorConfig(1, 5, False, link_silent_s=30.0))
    s.on_telemetry(100, 100.0, active=True)
    assert s.on_wall_clock(131.0, active=True) == [Report("link_silent", "no telemetry for 31.0 s (wall clock)")]
