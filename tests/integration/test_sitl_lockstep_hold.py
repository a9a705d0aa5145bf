"""Lockstep holds (MAV_CMD_LOCKSTEP param1 3/4): the SITL holds the world at a step of the
vehicle clock, before that step's telemetry, for the flight's ground station (what the
``--chaos`` kill / restart / reboot drills act inside), and goes on when it is ended."""

from __future__ import annotations

import asyncio
import contextlib

import pytest
from pymavlink.dialects.v20 import common as M

from uavbridge.flight.ground_station import GroundStation
from uavbridge.mavlink.link import MavlinkLink
from uavbridge.runtime.tlog import TlogRecorder

from client_helpers import until

pytestmark = pytest.mark.timeout(120)


async def _answer_every_step(link: MavlinkLink, seen: list[int]) -> None:
    """A power-on lockstep agent: one zero setpoint stamped with each step's time_boot_ms."""
    last = -1
    while True:
        tel = await link.next_telemetry(newer_than_ms=last, timeout_s=60)
        last = tel.time_boot_ms
        seen.append(last)
        await link.send_velocity_setpoint((0.0, 0.0), 0.0, time_boot_ms=last)


async def _until(pred, what: str) -> None:
    await until(pred, 60.0, what, poll_s=0.01)


@contextlib.asynccontextmanager
async def _agent_and_gcs(sitl_factory, tmp_path):
    """A one-vehicle power-on lockstep SITL, an agent answering every step (the steps it saw
    in ``seen``) and the flight's ground station, once the vehicle's GCS heartbeat is heard:
    yields (srv, link, seen, gcs)."""
    srv = await sitl_factory(1, clock="lockstep", speed=10.0, lockstep_expect=1)
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}")
    link.stream_enabled = False
    seen: list[int] = []
    async with TlogRecorder(tmp_path, srv.plan.gcs_port) as rec:
        gcs = GroundStation(rec, None, tmp_path / "no-ports.json")
        agent = asyncio.create_task(_answer_every_step(link, seen))
        try:
            await _until(lambda: 1 in rec.armed, "the vehicle's GCS heartbeat")
            yield srv, link, seen, gcs
        finally:
            agent.cancel()
            await link.close()


async def test_hold_stops_the_world_before_the_steps_telemetry_and_resume_goes_on(sitl_factory, tmp_path):
    async with _agent_and_gcs(sitl_factory, tmp_path) as (srv, link, seen, gcs):
        k = srv.step_index + 20
        async with asyncio.timeout(60):
            assert await gcs.lockstep_hold(1, k) == "MAV_RESULT_ACCEPTED"
        # the final ACK came when the world was at step K, before K's telemetry: the
        # agent answered K-1 and has not seen K
        assert srv.held_at == k and srv.step_index == k
        assert seen[-1] == (k - 1) * 100 and srv.stats()["lockstep_holds"] == 1
        # held: the agent's re-sent answers and other commands do not move it
        await link.send_velocity_setpoint((0.0, 0.0), 0.0, time_boot_ms=seen[-1])
        assert await gcs.lockstep_detach(1) == "MAV_RESULT_ACCEPTED"  # commands are served meanwhile
        assert await gcs.lockstep_expect(1) == "MAV_RESULT_ACCEPTED"
        assert srv.step_index == k and seen[-1] == (k - 1) * 100
        assert await gcs.lockstep_resume(1, k) == "MAV_RESULT_ACCEPTED"
        await _until(lambda: srv.step_index >= k + 5, "the world goes on after the hold")
        assert srv.held_at is None
        ks = [ms // 100 for ms in seen]
        assert ks == list(range(ks[0], ks[0] + len(ks))), "every step answered once, none skipped"
        # a step already reached is refused; a bad step is malformed
        assert await gcs.lockstep_hold(1, srv.step_index) == "MAV_RESULT_FAILED"
        res = await gcs.command(1, M.MAV_CMD_USER_1, (3.0, -1.0))
        assert res == M.MAV_RESULT_DENIED


async def test_a_cancelled_hold_is_never_kept(sitl_factory, tmp_path):
    """A hold ended before its step is reached (a flight that stops first) does not hold."""
    async with _agent_and_gcs(sitl_factory, tmp_path) as (srv, _link, _seen, gcs):
        k = srv.step_index + 30
        hold = asyncio.create_task(gcs.lockstep_hold(1, k))
        await _until(lambda: k in srv.holds, "the hold scheduled")
        hold.cancel()
        assert await gcs.lockstep_resume(1, k) == "MAV_RESULT_ACCEPTED"
        assert k not in srv.holds
        await _until(lambda: srv.step_index >= k + 5, "the world passes step K")
        assert srv.stats()["lockstep_holds"] == 0


async def test_a_hold_of_a_free_running_world_fails(sitl_factory, tmp_path):
    """Nobody expected or attached (before the first agent, after the last landing): the
    world runs free and a hold at a step of it is answered FAILED, never kept."""
    srv = await sitl_factory(1, clock="lockstep", speed=20.0, lockstep_expect=0)
    async with TlogRecorder(tmp_path, srv.plan.gcs_port) as rec:
        gcs = GroundStation(rec, None, tmp_path / "no-ports.json")
        await _until(lambda: 1 in rec.armed, "the vehicle's GCS heartbeat")
        k = srv.step_index + 5
        async with asyncio.timeout(60):
            assert await gcs.lockstep_hold(1, k) == "MAV_RESULT_FAILED"
        assert srv.step_index >= k and srv.held_at is None
