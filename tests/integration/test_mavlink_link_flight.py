"""The project's own link flies a SITL vehicle of each personality:
arm -> takeoff -> offboard/guided -> velocity + yaw-rate legs -> setpoints stop ->
failsafe holds -> land -> disarm."""

from __future__ import annotations

import asyncio
import math

import pytest

from uavbridge.mavlink.link import MavlinkLink
from zenoh_helpers import until

pytestmark = pytest.mark.timeout(120)


async def _fly_leg(link: MavlinkLink, srv, vel, yaw_rate: float, seconds_sim: float) -> None:
    """Stream the setpoint for ``seconds_sim`` of the vehicle's clock (not of the wall's: a
    loaded machine may run the SITL slower than ``speed``)."""
    end = srv.now_s + seconds_sim
    while srv.now_s < end:
        link.set_velocity_setpoint(vel, yaw_rate)
        await asyncio.sleep(0.02)


@pytest.mark.parametrize("autopilot,hold_mode", [("px4", "hold"), ("ardupilot", "guided")])
async def test_link_full_flight(sitl_factory, autopilot, hold_mode):
    speed = 4.0
    srv = await sitl_factory(1, autopilot=autopilot, speed=speed)
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}", stale_s=5.0)
    try:
        assert await link.wait_heartbeat(5) == 1
        assert link.autopilot == autopilot
        await link.arm()
        assert link.armed
        await link.takeoff(5.0)
        t = await link.next_telemetry()
        assert -t.down_m == pytest.approx(5.0, abs=0.35)
        await link.start_offboard()
        assert link.mode == ("offboard" if autopilot == "px4" else "guided")

        # leg 1: 8 m/s north, no turn -> speed converges (a_max 10 m/s^2 in 0.1 s steps)
        await _fly_leg(link, srv, (8.0, 0.0), 0.0, 3.0)
        t = await link.next_telemetry()
        assert t.speed_m_s == pytest.approx(8.0, abs=0.3)
        assert t.vel_ned_m_s[0] == pytest.approx(8.0, abs=0.3)
        assert abs(t.vel_ned_m_s[1]) < 0.3
        assert t.mode == link.mode

        # leg 2: turn at 0.5 rad/s for 2 s simulated: heading grows by ~1 rad
        h0 = (await link.next_telemetry()).heading_rad
        await _fly_leg(link, srv, (8.0, 0.0), 0.5, 2.0)
        h1 = (await link.next_telemetry()).heading_rad
        turned = (h1 - h0) % (2 * math.pi)
        assert 0.6 < turned < 1.4

        # setpoints stop -> the vehicle's own failsafe stops it
        link.clear_setpoint()
        v = srv.vehicles[0]
        await until(lambda: v.counters["failsafes"] >= 1 and srv.state[0, 3] < 0.5, timeout_s=60.0,
                    what="the failsafe's stop")
        t = await link.next_telemetry()
        assert t.mode == hold_mode
        assert t.speed_m_s < 0.5
        assert v.counters["failsafes"] == 1

        await link.land()
        assert not link.armed
        assert srv.vehicles[0].phase == "ground"
    finally:
        await link.close()
