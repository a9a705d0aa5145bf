"""The SITL's per-vehicle origins and clocks (sim_sitl.frames), without sockets."""

from __future__ import annotations

import pytest

from sim_sitl.config import SitlConfig, boot_offset_ms
from sim_sitl.frames import SitlFrames
from uavbridge.models.geodesy import from_e7, to_ned

SPAWN = [(100.0, 130.0), (88.0, 118.0), (88.0, 142.0)]


def frames(**kw) -> SitlFrames:
    return SitlFrames(SitlConfig(n_vehicles=3, **kw), SPAWN)


def test_shared_frames_are_the_world_and_one_clock():
    f = frames()
    assert all(o == f.home for o in f.origins)
    assert f.local_xy(1, 12.3456, -7.0) == (12.3456, -7.0) == f.world_xy(1, 12.3456, -7.0)
    assert [f.time_boot_ms(i, 500) for i in range(3)] == [500] * 3
    f.reboot(1, 500)
    assert f.time_boot_ms(1, 600) == 600  # one clock: a reboot does not restart it


def test_separate_origins_are_the_spawn_points_on_the_e7_grid():
    f = frames(separate_origins=True)
    for i, (x, y) in enumerate(SPAWN):
        assert from_e7(*f.origin_int(i)) == f.origins[i]
        assert to_ned(f.origins[i], f.home)[:2] == pytest.approx((x, y), abs=0.01)
        assert f.local_xy(i, x, y) == pytest.approx((0.0, 0.0), abs=0.01)
        # a local target and back: the inverse
        assert f.world_xy(i, *f.local_xy(i, x + 5.0, y - 3.0)) == pytest.approx((x + 5.0, y - 3.0), abs=1e-8)
        lat, lon, alt, lx, ly, lz = f.home_fields(i, (x, y))
        assert (lat, lon, alt) == f.global_int(x, y, 0.0)[:3] and (lx, ly) == f.local_xy(i, x, y) and lz == 0.0


def test_staggered_clocks_differ_per_vehicle_and_restart_at_a_reboot():
    f = frames(stagger_boot=True)
    assert [f.time_boot_ms(i, 0) for i in range(3)] == [boot_offset_ms(i) for i in (1, 2, 3)]
    assert len({f.time_boot_ms(i, 0) for i in range(3)}) == 3
    f.reboot(2, 1200)
    assert f.time_boot_ms(2, 1200) == 0 and f.time_boot_ms(2, 1300) == 100
    assert f.time_boot_ms(0, 1300) == boot_offset_ms(1) + 1300
    assert f.unix_us(1300) == (f.cfg.utc_start_unix_ms + 1300) * 1000  # the common UTC
