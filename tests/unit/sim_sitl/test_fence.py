"""The arena as geofence (sim_sitl.fence): breach detection and FENCE_STATUS fields."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl.fence import FenceState, in_breach

LO, HI = (0.0, 0.0), (100.0, 50.0)


def test_in_breach_at_or_beyond_the_arena_edge():
    assert not in_breach(50.0, 25.0, LO, HI)
    assert not in_breach(0.001, 49.999, LO, HI)
    for x, y in [(0.0, 25.0), (100.0, 25.0), (50.0, 0.0), (50.0, 50.0), (120.0, 25.0), (50.0, -3.0)]:
        assert in_breach(x, y, LO, HI), (x, y)


def test_breach_counted_once_per_entry_and_cleared_inside():
    f = FenceState()
    assert f.status_fields()["breach_status"] == 0 and f.status_fields()["breach_type"] == mavlink2.FENCE_BREACH_NONE
    assert f.update(True, 1200) and not f.update(True, 1300)
    s = f.status_fields()
    assert (s["breach_status"], s["breach_count"], s["breach_time"], s["breach_type"]) == \
        (1, 1, 1200, mavlink2.FENCE_BREACH_BOUNDARY)
    assert s["breach_mitigation"] == mavlink2.FENCE_MITIGATE_VEL_LIMIT
    assert not f.update(False, 1400)
    assert f.status_fields()["breach_status"] == 0 and f.count == 1
    assert f.update(True, 1500) and f.count == 2 and f.time_ms == 1500
