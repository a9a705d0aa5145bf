"""SITL faults the fault matrix drives: a vehicle reboot (MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
and ``SitlServer.restart_vehicle``) and the lockstep straggler rule (a dead agent costs one
grace period, not one per step)."""

from __future__ import annotations

import asyncio
import time

import pytest
from pymavlink.dialects.v20 import common as M

from uavbridge.mavlink.link import LinkError, MavlinkLink

pytestmark = pytest.mark.timeout(120)
REBOOT = M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN
FORCE = float(M.REBOOT_SHUTDOWN_CONDITIONS_FORCE)


async def _wait(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


@pytest.mark.parametrize("autopilot,refusal", [("px4", M.MAV_RESULT_DENIED), ("ardupilot", M.MAV_RESULT_FAILED)])
async def test_reboot_refused_while_armed_unless_forced(sitl_factory, autopilot, refusal):
    srv = await sitl_factory(1, speed=4.0, autopilot=autopilot)
    v = srv.vehicles[0]
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}")
    try:
        await link.wait_heartbeat(5)
        await link.arm()
        await link.takeoff(3.0)
        await link.start_offboard()
        link.set_velocity_setpoint((1.0, 0.5), 0.1)
        await asyncio.sleep(0.3)
        api = srv.links[0][0]
        api.set_rate("ATTITUDE", 0.0, 0.1)  # what a client's SET_MESSAGE_INTERVAL did
        assert await link.command_long(REBOOT, (1.0,)) == refusal
        assert v.armed and v.airborne and v.counters["reboots"] == 0
        assert await link.command_long(REBOOT, (1.0, 0, 0, 0, 0, 1.0)) == refusal  # not the magic
        assert await link.command_long(REBOOT, (3.0, 0, 0, 0, 0, FORCE)) == M.MAV_RESULT_UNSUPPORTED  # bootloader
        xy = tuple(srv.state[0, :2])
        t0 = time.monotonic()
        assert await link.command_long(REBOOT, (1.0, 0, 0, 0, 0, FORCE)) == M.MAV_RESULT_ACCEPTED
        assert v.counters["reboots"] == 1 and not v.armed and not v.airborne and v.down_m == 0.0
        assert tuple(srv.state[0, :2]) == pytest.approx(xy, abs=0.5)  # on the ground where it was
        assert v.setpoint is None and not v.failsafe and not v.crashed
        assert v.mode == ("hold" if autopilot == "px4" else "stabilize")
        assert api.every_steps["ATTITUDE"] == 1  # streams back to the configured rates
        await _wait(lambda: link.system_status == M.MAV_STATE_BOOT and not link.armed, 2.0, "BOOT heartbeat")
        await _wait(lambda: any(t == "Rebooting" for m, _, t in link.status_texts if m >= t0), 2.0, "Rebooting text")
        with pytest.raises(LinkError):  # arming refused while booting
            await link.arm(timeout_s=1.0)
        await _wait(lambda: link.system_status == M.MAV_STATE_STANDBY, 3.0, "STANDBY after boot")
        assert srv.state[0, 3] == 0.0
        await link.arm()  # flies again after the boot
    finally:
        await link.close()


async def test_restart_vehicle_clears_a_crash(sitl_factory):
    srv = await sitl_factory(2, speed=4.0)
    v = srv.vehicles[1]
    v.arm(True, False, srv.now_s)
    v.takeoff(3.0, srv.now_s)
    await _wait(lambda: v.phase == "air", 5.0, "airborne")
    srv._crash(1, "obstacle")
    assert v.system_status() == M.MAV_STATE_CRITICAL
    srv.restart_vehicle(2)
    assert not v.crashed and v.system_status() == M.MAV_STATE_BOOT and srv.vehicles[0].counters["reboots"] == 0
    assert srv.stats()["reboots"] == 1
    with pytest.raises(ValueError):
        srv.restart_vehicle(3)
    with pytest.raises(ValueError):
        srv.restart_vehicle(0)


async def _agent(link: MavlinkLink, vel: tuple[float, float]) -> None:
    """A minimal lockstep agent: answer every telemetry sample with a stamped setpoint."""
    last = -1
    while True:
        tel = await link.next_telemetry(newer_than_ms=last, timeout_s=30)
        last = tel.time_boot_ms
        await link.send_velocity_setpoint(vel, 0.0, time_boot_ms=tel.time_boot_ms)


async def test_lockstep_straggler_costs_one_grace_period(sitl_factory):
    grace = 0.6
    srv = await sitl_factory(2, clock="lockstep", speed=10.0, lockstep_grace_s=grace)
    links = [await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(i)}", stale_s=30.0) for i in (1, 2)]
    tasks: list[asyncio.Task] = []
    try:
        for link in links:
            await link.wait_heartbeat(5)
            await link.arm()
            await link.takeoff(3.0)
        tasks = [asyncio.create_task(_agent(link, (0.5, 0.0))) for link in links]
        await asyncio.gather(*(link.start_offboard() for link in links))
        await _wait(lambda: all(v.under_setpoint_control(srv.now_s) for v in srv.vehicles), 10, "both controlled")
        k0 = srv.step_index
        await _wait(lambda: srv.step_index >= k0 + 20, 20, "20 lockstep steps")
        assert srv.lockstep_timeouts == 0
        # agent 2 hangs; its link keeps re-sending the last setpoint (old stamp)
        tasks[1].cancel()
        k1 = srv.step_index
        t1 = time.monotonic()
        await _wait(lambda: srv.step_index >= k1 + 40, 15, "40 steps after the stall")
        elapsed = time.monotonic() - t1
        assert srv.lockstep_timeouts == 1 and srv.stats()["lockstep_stragglers"] == 1
        assert elapsed < grace + 6.0, f"{elapsed:.1f} s for 40 steps: waited more than once"
        # the re-sends stop (the agent's process is gone): offboard-loss failsafe, Hold
        links[1].clear_setpoint()
        await _wait(lambda: srv.vehicles[1].mode == "hold", 10, "vehicle 2 holds")
        # the agent comes back: it is waited for again, and no step times out
        tasks[1] = asyncio.create_task(_agent(links[1], (0.5, 0.0)))
        await _wait(lambda: 2 not in srv._straggling, 5, "straggler back")
        await links[1].start_offboard()
        await _wait(lambda: 2 in srv.gated(), 5, "vehicle 2 gated again")
        k2 = srv.step_index
        await _wait(lambda: srv.step_index >= k2 + 20, 20, "20 steps after the return")
        assert srv.lockstep_timeouts == 1 and srv.stats()["lockstep_stragglers"] == 1
        assert srv.vehicles[1].under_setpoint_control(srv.now_s)
    finally:
        for t in tasks:
            t.cancel()
        for link in links:
            await link.close()


def test_reboot_of_a_gated_vehicle_does_not_stall_lockstep():
    from sim_sitl.config import SitlConfig
    from sim_sitl.server import SitlServer
    from sim_sitl.vehicle import Setpoint
    from sitl_helpers import open_scenario

    srv = SitlServer(SitlConfig(n_vehicles=2, clock="lockstep", api_port_base=1, gcs_port=None), open_scenario())
    for v in srv.vehicles:
        v.arm(True, False, 0.0)
        v.takeoff(3.0, 0.0)
    for _ in range(12):
        srv.step()
    for v in srv.vehicles:
        v.on_setpoint(Setpoint((1.0, 0.0), False, 0.0, None, srv.time_boot_ms), srv.now_s, srv.time_boot_ms)
        assert v.set_mode_by_name("offboard", srv.now_s) == M.MAV_RESULT_ACCEPTED
    srv.step()
    for v in srv.vehicles:  # both agents answer: attached
        srv.attachment[v.sysid] = "attached"
    assert set(srv.gated()) == {1, 2} and srv._missing() == [1, 2]
    srv._answered[1] = srv.time_boot_ms  # vehicle 1's answer for this step
    assert srv._missing() == [2]  # still waiting for vehicle 2
    srv.restart_vehicle(2)
    assert not srv._missing() and 2 not in srv.gated()  # a rebooted vehicle is not waited for
    srv.step()
    assert srv.vehicles[1].system_status() == M.MAV_STATE_BOOT
    for _ in range(10):
        srv.step()
    assert srv.vehicles[1].system_status() == M.MAV_STATE_STANDBY  # 1 s of sim time later


def test_answers_after_a_reboot_do_not_attach_the_vehicle_again():
    """The agent of a rebooted vehicle may still answer the step of the reboot before it
    sees the reboot and leaves (`fly --chaos reboot:...`): that answer must not attach the
    vehicle again, or the world waits the whole watchdog (30 s) for an agent that has gone.
    Armed again, it attaches on its next answer, as after a disarm."""
    from mav_helpers import frame, offline_sitl
    from uavbridge.mavlink import protocol as P

    off = offline_sitl(2, clock="lockstep", state="offboard")
    srv = off.srv

    def answer(sysid: int) -> None:
        off.feed(frame(M.MAVLink_set_position_target_local_ned_message(
            srv.vehicle_ms(sysid), sysid, 1, M.MAV_FRAME_LOCAL_NED, P.TYPEMASK_VELOCITY_YAW_RATE,
            0, 0, 0, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0.0)), sysid)

    for sysid in (1, 2):
        answer(sysid)
    assert srv.attachment == {1: "attached", 2: "attached"}
    off.steps(1)
    srv.restart_vehicle(2)
    answer(2)  # the agent's answer to this step, sent before it saw the reboot
    assert srv.attachment[2] == "blocked" and srv.gated() == [1]
    answer(1)
    assert not srv._missing()  # the step is complete without vehicle 2
    off.steps(12)  # booted
    assert srv.vehicles[1].arm(True, False, srv.now_s) == M.MAV_RESULT_ACCEPTED
    off.steps(1)
    srv._update_attachment()  # (the physics loop's, after each step)
    assert srv.attachment[2] == "free"
    answer(2)
    assert srv.attachment[2] == "attached" and 2 in srv.gated()
