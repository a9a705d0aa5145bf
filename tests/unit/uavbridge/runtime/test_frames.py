"""An agent's mission frame and swarm clock (uavbridge.runtime.frames)."""

from __future__ import annotations

import pytest

from fakes import Tel
from uavbridge.models.geodesy import GeoPoint, rounded, to_geodetic, to_ned
from uavbridge.runtime.frames import DEFAULT_EPOCH_UNIX_MS, MissionFrame, VehicleClock

ZURICH = GeoPoint(47.397742, 8.545594, 488.0)
EPOCH = DEFAULT_EPOCH_UNIX_MS


def pair(utc_ms_since_epoch: int, boot_ms: int) -> tuple[int, int]:
    """A SYSTEM_TIME (time_unix_usec, time_boot_ms)."""
    return ((EPOCH + utc_ms_since_epoch) * 1000, boot_ms)


# ------------------------------------------------------------------ clock
def test_without_system_time_the_vehicle_clock_is_the_swarm_clock():
    c = VehicleClock()
    assert [c.swarm_ms(b, None) for b in (0, 100, 200)] == [0, 100, 200]


def test_a_staggered_vehicle_maps_onto_the_common_utc():
    a, b = VehicleClock(), VehicleClock()
    # vehicle a booted 5733 ms before the swarm epoch's step 0, vehicle b 7466 ms
    assert a.swarm_ms(5733 + 300, pair(300, 5733 + 300)) == 300
    assert b.swarm_ms(7466 + 300, pair(300, 7466 + 300)) == 300
    assert a.swarm_ms(5733 + 400, pair(300, 5733 + 300)) == 400  # the held pair maps later samples


def test_jitter_within_tolerance_does_not_move_the_offset():
    c = VehicleClock(tolerance_ms=50)
    assert c.swarm_ms(1000, pair(0, 1000)) == 0
    assert c.swarm_ms(1100, pair(130, 1100)) == 100  # a pair 30 ms off: GPS jitter, ignored
    assert c.offset_ms == -1000 and c.relearned == 0


def test_a_reboot_relearns_the_offset_from_the_next_system_time():
    c = VehicleClock()
    for k in range(5):
        assert c.swarm_ms(9000 + 100 * k, pair(100 * k, 9000 + 100 * k)) == 100 * k
    # reboot at swarm 500: time_boot_ms restarts at 0, the first telemetry after it comes
    # with its own fresh SYSTEM_TIME
    assert c.swarm_ms(0, pair(500, 0)) == 500
    assert c.swarm_ms(100, pair(600, 100)) == 600
    assert c.restarts == 1 and c.relearned == 1


def test_a_reboot_before_a_fresh_system_time_holds_the_swarm_time():
    c = VehicleClock()
    assert c.swarm_ms(9400, pair(400, 9400)) == 400
    old = pair(400, 9400)  # still the pre-reboot pair: its time_boot_ms is ahead of the telemetry
    ages = []
    for boot, p in ((0, old), (100, old), (200, pair(700, 200)), (300, pair(700, 200))):
        ages.append(c.swarm_ms(boot, p))
    # held (never backwards: no negative age), then counted on, then re-learned on UTC
    assert ages == [400, 500, 700, 800]
    assert all(b >= a for a, b in zip(ages, ages[1:]))


def test_a_reordered_sample_never_moves_the_swarm_clock_back():
    c = VehicleClock()
    c.swarm_ms(1000, None)
    assert c.swarm_ms(1000, None) == 1000


# ------------------------------------------------------------------ frame
def test_a_vehicle_on_the_mission_origin_is_passed_through_untouched():
    f = MissionFrame(ZURICH)
    tel = Tel(100, (12.3456789, -0.000123))
    assert f.to_mission(tel, rounded(ZURICH)) is tel


def test_unknown_origin_is_taken_as_the_mission_origin_with_one_warning(caplog):
    f = MissionFrame(ZURICH)
    tel = Tel(100, (1.0, 2.0))
    assert f.to_mission(tel, None) is tel and f.to_mission(tel, None) is tel
    assert sum("GPS_GLOBAL_ORIGIN" in r.message for r in caplog.records) == 1


def test_a_separate_origin_is_converted_to_the_mission_frame():
    f = MissionFrame(ZURICH)
    own = rounded(to_geodetic(30.0, 60.0, 0.0, ZURICH))
    local = to_ned(to_geodetic(35.0, 58.0, 0.0, ZURICH), own)[:2]
    out = f.to_mission(Tel(700, local, down_m=-10.0, vel_ned_m_s=(1.0, 2.0), heading_rad=0.5, speed_m_s=2.2), own)
    assert out.pos_ned_m == pytest.approx((35.0, 58.0), abs=1e-8)  # float64 through degrees
    assert (out.time_boot_ms, out.down_m, out.vel_ned_m_s, out.heading_rad, out.speed_m_s, out.armed, out.mode) == \
        (700, -10.0, (1.0, 2.0), 0.5, 2.2, True, "offboard")


def test_home_position_gives_the_origin_when_gps_global_origin_is_missing():
    own = rounded(to_geodetic(30.0, 60.0, 0.0, ZURICH))
    home_pt = to_geodetic(1.0, -2.0, 0.0, own)  # homed 1 m N, 2 m W of its origin
    got = MissionFrame.vehicle_origin(None, (home_pt, (1.0, -2.0, 0.0)))
    assert to_ned(got, own) == pytest.approx((0.0, 0.0, 0.0), abs=0.02)
    assert MissionFrame.vehicle_origin(own, (home_pt, (1.0, -2.0, 0.0))) is own
    assert MissionFrame.vehicle_origin(None, None) is None
