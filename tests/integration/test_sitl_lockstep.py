"""Lockstep: a client that answers every LOCAL_POSITION_NED with a setpoint stamped with
its time_boot_ms flies the SITL deterministically and reproduces the offline simulator
(same scan, same command, same step) up to the float32 rounding of the wire format."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from uavbridge.config import DEFAULT
from uavbridge.leader import ApfController
from uavbridge.mavlink.link import MavlinkLink, Telemetry
from uavbridge.runtime.cores import LeaderCore, Mission, state_from_telemetry
from uavbridge.scenario import builtin
from uavbridge.sim import run_episodes

pytestmark = pytest.mark.timeout(200)


def _leader_setpoint(tel: Telemetry, scan_cm: np.ndarray, core: LeaderCore) -> tuple[tuple[float, float], float]:
    """The pipeline's leader step, fed from MAVLink (a minimal agent: the agents' own core)."""
    dec = core.decide(state_from_telemetry(tel), np.asarray(scan_cm))
    return dec.vel_ned_m_s, dec.yaw_rate_rad_s


async def _fly_lockstep(sitl_factory, scenario, autopilot: str, steps: int) -> np.ndarray:
    """Controlled positions (steps, 2) recorded by the SITL, one per world step."""
    srv = await sitl_factory(1, scenario=scenario, autopilot=autopilot, clock="lockstep", speed=10.0,
                             lockstep_grace_s=2.0)
    link = await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(1)}", stale_s=5.0)
    ctl = ApfController(DEFAULT, DEFAULT.apf.k_att_default, DEFAULT.apf.k_rep_default)
    core = LeaderCore(DEFAULT, Mission.from_scenario(scenario, DEFAULT), ctl)
    path: list[np.ndarray] = []
    controlled = asyncio.Event()

    def on_step(_k: int) -> None:
        if srv.vehicles[0].under_setpoint_control(srv.now_s) or path:
            path.append(srv.state[0, :2].copy())
            if len(path) >= steps:
                controlled.set()

    srv.on_step = on_step

    async def agent() -> None:
        last = -1
        while True:
            tel = await link.next_telemetry(newer_than_ms=last, timeout_s=10)
            last = tel.time_boot_ms
            if link.latest_scan is None or -tel.down_m < 4.5:
                continue
            vel, omega = _leader_setpoint(tel, link.latest_scan.distances_cm, core)
            await link.send_velocity_setpoint(vel, omega, time_boot_ms=tel.time_boot_ms)

    try:
        await link.wait_heartbeat(5)
        await link.arm()
        await link.takeoff(5.0)
        task = asyncio.create_task(agent())
        await link.start_offboard()
        await asyncio.wait_for(controlled.wait(), 150)
        task.cancel()
        assert srv.lockstep_timeouts == 0, "a step waited past the grace: the client was not the clock"
    finally:
        await link.close()
    return np.asarray(path[:steps])


@pytest.mark.expensive
async def test_lockstep_reproduces_offline_simulator(sitl_factory):
    sc = builtin("several")  # static and moving obstacles
    steps = 150
    off = run_episodes([sc], ApfController(DEFAULT, DEFAULT.apf.k_att_default, DEFAULT.apf.k_rep_default),
                       DEFAULT, record=True)
    ref = off.leader_path[:, 0]  # (T, 2) position after each step
    assert len(ref) >= steps
    got = await _fly_lockstep(sitl_factory, sc, "px4", steps)
    err = np.linalg.norm(got - ref[:steps], axis=-1)
    print("max err", err.max(), "path len", np.linalg.norm(got[-1] - got[0]))
    assert err.max() < 0.05, f"lockstep diverged from the offline simulator: max {err.max():.4f} m"
    assert np.linalg.norm(got[-1] - got[0]) > 100  # it really flew


async def _swarm_run(sitl_factory, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Three vehicles, each answering every sample with a setpoint computed from its own
    telemetry and scan; returns the SITL's states after `steps` controlled steps and the
    stamps each agent answered."""
    sc = builtin("several")
    srv = await sitl_factory(3, scenario=sc, clock="lockstep", speed=10.0, lockstep_grace_s=5.0)
    links = [await MavlinkLink.open(f"udpin:127.0.0.1:{srv.api_port(i)}", stale_s=30.0) for i in (1, 2, 3)]
    heading = np.subtract(sc.goal_m, sc.start_m) / np.linalg.norm(np.subtract(sc.goal_m, sc.start_m))
    states: list[np.ndarray] = []
    srv.on_step = lambda k: states.append(srv.state.copy()) if any(
        v.under_setpoint_control(srv.now_s) for v in srv.vehicles) or states else None
    answered: list[list[int]] = [[], [], []]

    async def agent(i: int, link: MavlinkLink) -> None:
        last = -1
        while True:
            tel = await link.next_telemetry(newer_than_ms=last, timeout_s=20)
            last = tel.time_boot_ms
            near = int(np.min(link.latest_scan.distances_cm)) if link.latest_scan is not None else 65535
            speed = 6.0 + i + (near % 7) * 0.1 + 0.01 * tel.pos_ned_m[0]  # depends on scan and state
            vel = heading * speed  # parallel tracks: the grid-spawned vehicles never meet
            answered[i].append(last)
            await link.send_velocity_setpoint((float(vel[0]), float(vel[1])), 0.2 * (i - 1), time_boot_ms=last)

    tasks = []
    try:
        async def up(link: MavlinkLink) -> None:  # arm, then take off at once (auto-disarm runs on sim time)
            await link.wait_heartbeat(5)
            await link.arm()
            await link.takeoff(4.0)

        await asyncio.gather(*(up(link) for link in links))
        tasks = [asyncio.create_task(agent(i, link)) for i, link in enumerate(links)]
        await asyncio.gather(*(link.start_offboard() for link in links))
        t_end = asyncio.get_running_loop().time() + 60
        async with asyncio.timeout(100):
            while len(states) < steps:
                await asyncio.sleep(0.01)
            if asyncio.get_running_loop().time() > t_end:
                raise AssertionError(f"only {len(states)} steps; modes {[v.mode for v in srv.vehicles]}, "
                                     f"agents {[t.exception() if t.done() else 'running' for t in tasks]}, "
                                     f"step {srv.step_index}, timeouts {srv.lockstep_timeouts}")
        assert srv.lockstep_timeouts == 0
    finally:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        for link in links:
            await link.close()
    return np.asarray(states[:steps]), np.asarray([a[-5:] for a in answered])


@pytest.mark.expensive
async def test_lockstep_swarm_is_deterministic(sitl_factory):
    """Three legacy lockstep clients (lockstep_expect 0) entering OFFBOARD one after the
    other still begin controlled flight at one step (the swarm barrier, checked right before
    each step, waits on what is known of each vehicle, not on a wall-clock grace), and two
    runs are identical to the bit."""
    a, sa = await _swarm_run(sitl_factory, 60)
    b, sb = await _swarm_run(sitl_factory, 60)
    assert np.array_equal(a, b), f"max diff {np.abs(a - b).max()}"
    assert np.array_equal(sa - sa[:, :1], sb - sb[:, :1])  # absolute stamps depend on the free-run before
    moved = np.linalg.norm(a[-1, :, :2] - a[0, :, :2], axis=-1)
    assert moved.min() > 20  # every vehicle flew
    first_move = [int(np.argmax(np.linalg.norm(a[:, i, :2] - a[0, i, :2], axis=-1) > 0)) for i in range(3)]
    assert len(set(first_move)) == 1, f"vehicles started at steps {first_move}"


def test_scheduled_silence_is_on_the_vehicle_clock():
    """MAV_CMD_LOCKSTEP param1 2: vehicle 2's API link is silent (not waited for, nothing
    sent, nothing taken) for exactly the N steps from step K; a step already out is refused."""
    from pymavlink.dialects.v20 import common as M

    from sim_sitl.config import SitlConfig
    from sim_sitl.server import MAV_CMD_LOCKSTEP, SitlServer
    from sitl_helpers import open_scenario

    srv = SitlServer(SitlConfig(n_vehicles=2, clock="lockstep", api_port_base=1, gcs_port=None,
                                lockstep_expect=2), open_scenario())
    v2 = srv.vehicles[1]

    class _Gcs:  # what _command reads of the link the command came on
        kind = "gcs"

    for _ in range(5):
        srv.step()
    assert srv._command(_Gcs(), v2, MAV_CMD_LOCKSTEP, (2.0, 5.0, 3.0, 0, 0, 0, 0)) == M.MAV_RESULT_FAILED  # too late
    assert srv._command(_Gcs(), v2, MAV_CMD_LOCKSTEP, (2.0, 7.0, 0.0, 0, 0, 0, 0)) == M.MAV_RESULT_DENIED  # 0 steps
    assert srv._command(_Gcs(), v2, MAV_CMD_LOCKSTEP, (2.0, 7.0, 3.0, 0, 0, 0, 0)) == M.MAV_RESULT_ACCEPTED
    seen = []
    for _ in range(6):
        srv.step()
        seen.append((srv.step_index, srv.silenced(2), sorted(srv.gated())))
    assert seen == [(6, False, [1, 2]), (7, True, [1]), (8, True, [1]), (9, True, [1]), (10, False, [1, 2]),
                    (11, False, [1, 2])]
    assert srv.attachment[2] == "expected"  # kept: waited for again from step 10


async def test_a_waiting_step_is_re_sent_backing_off(sitl_factory):
    """A lockstep step nobody answers (an expected agent that has not started) is re-sent
    to its vehicle after REEMIT_S, then each re-send waits twice as long as the one before
    (up to REEMIT_MAX_S), so a slow swarm is not re-sent its every step; after a step that
    waited W for its answers the first re-send of the next waits at least 2 W. Gaps are
    checked from below only (a loaded machine makes them longer, never shorter)."""
    import time

    from sim_sitl import server as S

    assert (S.REEMIT_S, S.REEMIT_MAX_S) == (0.25, 2.0)
    srv = await sitl_factory(1, clock="lockstep", speed=10.0, lockstep_expect=1)
    srv._last_wait_s = 0.2  # the last step waited 0.2 s: the first re-send after >= 0.4 s
    sent: list[float] = []
    started: list[float] = []
    enough = asyncio.Event()
    emit, wait = srv._emit_step, srv._wait_answers

    def emit_step(resend=None):
        if resend is not None:
            sent.append(time.monotonic())
            if len(sent) >= 4:
                enough.set()
        emit(resend)

    async def wait_answers():
        started.append(time.monotonic())
        await wait()

    srv._emit_step, srv._wait_answers = emit_step, wait_answers
    await asyncio.wait_for(enough.wait(), 60)
    assert srv.step_index == 0 and len(started) == 1  # nobody answered: still step 0
    gaps = [b - a for a, b in zip([started[0], *sent], sent)]
    assert all(g >= want * 0.98 for g, want in zip(gaps, (0.4, 0.8, 1.6, 2.0))), gaps
    assert srv.stats()["lockstep_resends"] >= 4
