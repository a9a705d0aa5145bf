"""The agents' fault behaviours on fakes (no sockets, no SITL): a follower never flies on a
stale leader state (hold, resume, give up and land), stale neighbours are not used, a crash
or a reboot is an outcome, an agent restarted over an airborne vehicle rejoins, a failsafe
during a link outage is re-engaged while a pilot's mode change on a healthy link is
respected. The decisions themselves are pure functions, tested first."""

import asyncio
import time

import pytest

from fakes import FakeLink
from matrix_helpers import STEP_MS, FakeBus, follower, hear_all, mission, sample
from uavbridge.runtime import agents as A
from uavbridge.runtime import supervision as S
from uavbridge.runtime.link_api import CommandRefused
from uavbridge.runtime.wire import Flags


# ---------------------------------------------------------------------------- pure decisions
def test_leader_state_usable_boundary():
    assert S.leader_state_usable(0, 1000) and S.leader_state_usable(1000, 1000)
    assert not S.leader_state_usable(1001, 1000)
    assert not S.leader_state_usable(None, 1000)


def test_leader_watch_state_machine():
    fresh, since = S.leader_watch(200, 5000, None, 1000, 3000)
    assert (fresh, since) == (S.LEADER_FRESH, None)
    v, since = S.leader_watch(1100, 5000, None, 1000, 3000)
    assert (v, since) == (S.LEADER_STALE, 5000)
    v, since2 = S.leader_watch(None, 7900, since, 1000, 3000)
    assert (v, since2) == (S.LEADER_STALE, 5000)
    v, _ = S.leader_watch(None, 8000, since, 1000, 3000)
    assert v == S.LEADER_LOST
    v, since3 = S.leader_watch(0, 8000, since, 1000, 3000)  # a fresh sample clears it
    assert (v, since3) == (S.LEADER_FRESH, None)


def test_vehicle_condition_and_already_flying():
    assert S.vehicle_condition(True, 4) == S.VEHICLE_OK
    assert S.vehicle_condition(True, 5) == S.vehicle_condition(True, 6) == S.VEHICLE_CRASHED
    assert S.vehicle_condition(False, 3) == S.VEHICLE_REBOOTED
    assert S.vehicle_condition(True, 1) == S.VEHICLE_REBOOTED
    assert S.vehicle_condition(False, 5) == S.VEHICLE_CRASHED  # a crash says more than the disarm
    assert S.already_flying(True, -10.0, 10.0) and not S.already_flying(True, -0.2, 10.0)
    assert not S.already_flying(False, -10.0, 10.0) and not S.already_flying(True, None, 10.0)


def test_fresh_ids_and_gap():
    assert S.fresh_ids({1: 0, 2: 900, 3: 1000}, 2000, 1000) == {3}
    assert S.telemetry_gap(1000, 2000, 1000) and not S.telemetry_gap(1000, 1900, 1000)
    assert not S.telemetry_gap(None, 2000, 1000)


# ---------------------------------------------------------------------------- stale leader
async def fly_steps(agent, link, stamps, heard=lambda k: True, skip=()):
    for k in stamps:
        if heard(k):
            hear_all(agent, k, skip=skip)
        await agent._on_telemetry(link.tel(k))
        if agent.done.is_set():
            return


async def test_follower_holds_on_stale_leader_resumes_then_gives_up():
    a, link, bus = follower(1)
    lid = a.mission.consensus.leader_id
    # 20 steps with the leader heard, then the leader's samples stop (others still heard)
    await fly_steps(a, link, range(0, 2000, STEP_MS))
    await fly_steps(a, link, range(2000, 3500, STEP_MS), skip=(lid,))
    ev = [e[1] for e in a.events]
    assert "leader_stale" in ev and not a.done.is_set()
    # every step: either a hold at zero velocity, or the leader state was fresh
    for age, hold in zip(a.log.leader_age_ms, a.log.holding):
        assert hold or (age is not None and age <= a.ac.stale_ms)
    assert a.log.holding[-1] and a.log.leader_age_ms[-1] > a.ac.stale_ms
    n_hold = sum(a.log.holding)
    assert n_hold == (3400 - 1900 - a.ac.stale_ms) // STEP_MS  # from the first step older than stale_ms
    assert link.setpoints[-1][:2] == ((0.0, 0.0), 0.0)
    # the leader is heard again: flying on, "leader_fresh"
    await fly_steps(a, link, range(3500, 3800, STEP_MS))
    assert not a.log.holding[-1] and [e[1] for e in a.events].count("leader_fresh") == 1
    assert link.setpoints[-1][:2] != ((0.0, 0.0), 0.0)
    # silent for good: hold, then after leader_lost_s give up (outcome, land follows)
    await fly_steps(a, link, range(3800, 9000, STEP_MS), skip=(lid,))
    assert a.done.is_set() and a.outcome == "leader_lost"
    lost_at = [e[0] for e in a.events if e[1] == "leader_lost"][0]
    stale_at = [e[0] for e in a.events if e[1] == "leader_stale"][-1]
    assert lost_at - stale_at == int(a.ac.leader_lost_s * 1000)
    for age, hold in zip(a.log.leader_age_ms, a.log.holding):
        assert hold or age <= a.ac.stale_ms


async def test_leader_liveliness_loss_holds_reports_and_lands():
    a, link, bus = follower(2)
    lid = a.mission.consensus.leader_id
    await fly_steps(a, link, range(0, 1000, STEP_MS))
    bus.leave(lid)  # its session died: the liveliness token is gone
    await fly_steps(a, link, range(1000, 1100, STEP_MS), skip=(lid,))
    assert a.log.holding[-1] and ["leader_stale", "left"] in [e[1:] for e in a.events]
    await fly_steps(a, link, range(1100, 6000, STEP_MS), skip=(lid,))
    assert a.outcome == "leader_lost"


async def test_stale_neighbour_is_not_used():
    a, link, bus = follower(1)
    await fly_steps(a, link, range(0, 500, STEP_MS))
    assert 4 in a.log.heard[-1]
    await fly_steps(a, link, range(500, 2000, STEP_MS), skip=(4,))
    ages = [k - 400 for k in range(500, 2000, STEP_MS)]
    used = [4 in h for h in a.log.heard[5:]]
    assert used == [age <= a.ac.stale_ms for age in ages]
    assert [e[1:] for e in a.events if e[1] == "neighbour_lost"] == [["neighbour_lost", "uav 4 1100 ms old"]]
    await fly_steps(a, link, range(2000, 2200, STEP_MS))
    assert 4 in a.log.heard[-1] and "neighbour_back" in [e[1] for e in a.events]


# ---------------------------------------------------------------------------- vehicle faults
async def test_crash_is_an_outcome_with_the_vehicles_text():
    a, link, bus = follower(3)
    await fly_steps(a, link, range(0, 500, STEP_MS))
    link.system_status = 5  # MAV_STATE_CRITICAL
    link.mode = "hold"
    link.status_texts.append((time.monotonic() - 30.0, 6, "Takeoff to 10.0 m"))  # old news
    link.status_texts.append((time.monotonic(), 2, "Collision with obstacle: stopped"))
    await fly_steps(a, link, [500])
    assert a.outcome == "vehicle_crashed" and a.done.is_set()
    assert ["vehicle_crashed", "armed True, mode hold: Collision with obstacle: stopped"] in [e[1:] for e in a.events]


async def test_reboot_ends_the_flight_and_skips_landing():
    cfg, m = mission()
    link = FakeLink()
    bus = FakeBus(set(range(1, 7)))
    a = A.Agent(A.AgentConfig(1, m, cfg, start_barrier_s=0.0), link, bus)
    task = asyncio.create_task(a.run())
    while "start_offboard" not in link.calls:
        await asyncio.sleep(0.005)
    for k in range(0, 500, STEP_MS):
        hear_all(a, k)
        link.feed(k)
    await asyncio.sleep(0.05)
    link.armed, link.mode, link.system_status, link.down_m = False, "hold", 1, 0.0  # rebooted: on the ground
    link.feed(500)
    res = await asyncio.wait_for(task, 10)
    assert res.outcome == "vehicle_rebooted" and res.error is None
    assert "land" not in link.calls and "hold" not in link.calls
    assert res.landed  # on the ground, disarmed
    assert ["vehicle_rebooted", "armed False, mode hold"] in [e[1:] for e in res.events]




async def test_takeoff_refused_after_an_auto_disarm_is_armed_again_and_retried():
    """Real time on a loaded machine: the vehicle auto-disarmed (its preflight timer runs on
    its clock, 1.25 s of wall time at --speed 8) before the take-off came, which it refuses;
    the agent arms again and takes off (a refusal twice more is raised: TAKEOFF_TRIES)."""

    class AutoDisarmed(FakeLink):
        refusals = 1

        async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None:
            await asyncio.sleep(0)  # (the agent's helper tasks start meanwhile)
            if self.refusals:
                self.refusals -= 1
                self.calls.append("takeoff")
                self.armed = False  # auto-disarmed on the ground meanwhile
                raise CommandRefused("takeoff refused: MAV_RESULT_DENIED")
            assert self.armed, "take-off sent to a disarmed vehicle"
            await super().takeoff(alt_m, timeout_s)

    cfg, m = mission()
    link = AutoDisarmed()
    a = A.Agent(A.AgentConfig(1, m, cfg, start_barrier_s=0.0), link, FakeBus(set(range(1, 7))))
    task = asyncio.create_task(a.run())
    try:
        await asyncio.wait_for(until_call(link, "start_offboard", task), 10)
        assert [c for c in link.calls if c in ("arm", "takeoff")] == ["arm", "takeoff", "arm", "takeoff"]
    finally:
        a.done.set()
        await asyncio.wait_for(task, 10)

    link = AutoDisarmed()
    link.refusals = A.TAKEOFF_TRIES
    res = await asyncio.wait_for(A.Agent(A.AgentConfig(1, m, cfg, start_barrier_s=0.0), link,
                                         FakeBus(set(range(1, 7)))).run(), 10)
    assert "refused" in (res.error or ""), res.error
    assert link.calls.count("takeoff") == A.TAKEOFF_TRIES and "start_offboard" not in link.calls


async def until_call(link, name: str, task) -> None:
    """Until ``name`` is among the fake link's calls (or the agent ended)."""
    while name not in link.calls and not task.done():
        await asyncio.sleep(0.005)


async def test_restarted_agent_rejoins_an_airborne_vehicle():
    cfg, m = mission()
    link = FakeLink(armed=True, mode="hold", down_m=-10.0)  # the failsafe held it while the agent was dead
    link.tel(12_000)
    bus = FakeBus(set(range(1, 7)))
    a = A.Agent(A.AgentConfig(3, m, cfg, lockstep=True, sync_timeout_s=0.05), link, bus)
    task = asyncio.create_task(a.run())
    while "start_offboard" not in link.calls:
        await asyncio.sleep(0.005)
    for k in range(12_000, 12_500, STEP_MS):
        link.feed(k)
        await asyncio.sleep(0.01)  # (its clock first: samples from its future are implausible)
        hear_all(a, k)
    while len(a.log.stamp_ms) < 4:  # the steps fed are flown (however slow the machine)
        await asyncio.sleep(0.005)
    assert "arm" not in link.calls and "takeoff" not in link.calls
    assert ["rejoined", ""] in [e[1:] for e in a.events]
    # joins at once (no wait for a common first step: the others fly already)
    assert a.k0_ms == 12_000 and len(a.log.stamp_ms) >= 4
    assert not any(a.log.holding[1:]) and a.log.leader_age_ms[-1] == 0
    lid = m.consensus.leader_id
    a.on_sample(sample(lid, 12_500, flags=Flags.LEADER | Flags.DONE), 0)
    link.feed(12_500)
    res = await asyncio.wait_for(task, 10)
    assert res.outcome == "leader_done" and "land" in link.calls and res.landed


async def test_failsafe_during_link_outage_is_re_engaged():
    a, link, bus = follower(2)
    await fly_steps(a, link, range(0, 1000, STEP_MS))
    # 2.5 s without telemetry; the vehicle's offboard-loss failsafe switched it to Hold, but
    # the HEARTBEAT saying so was lost: the link still says offboard until asked
    link.mode_on_request = "hold"
    await fly_steps(a, link, [3500])
    assert [e[1] for e in a.events][:2] == ["link_silent", "link_back"]
    await asyncio.wait_for(a._recovery_task, 5)
    ev = [e[1:] for e in a.events]
    assert ["failsafe", "hold"] in ev and ["failsafe_recovered", "hold"] in ev
    assert f"command_long:{S.MAV_CMD_REQUEST_MESSAGE}" in link.calls and link.calls.count("start_offboard") == 1
    await fly_steps(a, link, range(3600, 4000, STEP_MS))
    assert not a.done.is_set() and a.log.stamp_ms[-1] == 3900


async def test_link_back_without_failsafe_changes_nothing():
    a, link, bus = follower(2)
    await fly_steps(a, link, range(0, 1000, STEP_MS))
    await fly_steps(a, link, [2500])
    await asyncio.wait_for(a._recovery_task, 5)
    assert "start_offboard" not in link.calls and "failsafe" not in [e[1] for e in a.events]
    assert not a.done.is_set()


async def test_failsafe_recovery_is_bounded():
    a, link, bus = follower(2, failsafe_retries=2)
    await fly_steps(a, link, range(0, 1000, STEP_MS))
    link.mode_on_request = "hold"
    link.offboard_failures = 5
    await fly_steps(a, link, [3000])
    await asyncio.wait_for(a._recovery_task, 5)
    assert link.calls.count("start_offboard") == 2
    assert a.done.is_set() and a.outcome == "failsafe:hold"


async def test_pilot_mode_change_on_a_healthy_link_is_respected():
    a, link, bus = follower(4)
    await fly_steps(a, link, range(0, 1000, STEP_MS))
    link.mode = "posctl"  # a pilot took over; telemetry never stopped
    await fly_steps(a, link, [1000])
    assert a.outcome == "left_offboard:posctl"
    assert "start_offboard" not in link.calls and a._recovery_task is None


async def test_silent_link_is_reported_on_the_wall_clock():
    a, link, bus = follower(1, link_silent_s=0.1)
    await fly_steps(a, link, [0, 100])
    watchdog = asyncio.create_task(a._link_watchdog())
    while "link_silent" not in [e[1] for e in a.events]:  # reported (however slow the machine) ...
        await asyncio.sleep(0.005)
    await asyncio.sleep(0.5)  # ... and not again over five more periods of silence
    watchdog.cancel()
    assert [e[1] for e in a.events].count("link_silent") == 1
    await fly_steps(a, link, [200])  # telemetry again, no vehicle-clock gap: still "back"
    assert [e[1] for e in a.events][-1] in ("link_back",)
    await asyncio.wait_for(a._recovery_task, 5)


@pytest.mark.parametrize("kind", ["duplicate", "reorder"])
async def test_injected_duplicates_and_reorders_are_dropped_by_the_sequence_gate(kind):
    from matrix_helpers import faults

    a, link, bus = follower(1, faults=faults(**{kind: 0.3, "seed": 5}))
    await fly_steps(a, link, range(0, 10_000, STEP_MS))
    counted = a.faults.counts["duplicated" if kind == "duplicate" else "held_back"]
    assert counted > 10
    if kind == "duplicate":
        assert a.drops["out_of_order"] == counted  # every second copy, and only those
    else:
        assert 0 < a.drops["out_of_order"] <= counted  # a held-back sample arrives after its successor
    # a held-back leader sample leaves the previous one (100 ms old) in use: no hold, except
    # at the very first step when that sample is all there is
    assert not any(a.log.holding[1:])


async def test_stale_or_departed_vehicle_is_kept_clear_of_but_not_followed():
    """Its state is not used for the formation (eq 21), but the vehicle is still there (its
    failsafe holds it): separation keeps using its last, horizon-clamped prediction until
    it reports DONE."""
    a, link, bus = follower(1)
    calls = []
    decide = a.core.decide

    def spy(state, dist_cm, heard, others=None):
        calls.append((set(heard), set(others or {})))
        return decide(state, dist_cm, heard, others)

    a.core.decide = spy
    await fly_steps(a, link, range(0, 500, STEP_MS))
    assert calls[-1] == ({2, 3, 4, 5, 6}, {2, 3, 4, 5, 6})
    bus.leave(4)
    await fly_steps(a, link, range(500, 700, STEP_MS), skip=(4,))
    assert calls[-1] == ({2, 3, 5, 6}, {2, 3, 4, 5, 6})
    await fly_steps(a, link, range(700, 2000, STEP_MS), skip=(2,))  # 2 stale (its link is down)
    assert calls[-1] == ({3, 5, 6}, {2, 3, 4, 5, 6})
    a.on_sample(sample(2, 2000, flags=Flags.DONE), 0)  # 2 is landing: no longer in the way
    await fly_steps(a, link, range(2000, 3200, STEP_MS), skip=(2,))
    assert calls[-1] == ({3, 5, 6}, {3, 4, 5, 6})


async def test_faulty_flight_is_the_same_whatever_the_take_off_took():
    """Faults are drawn relative to the first controlled step, also for the samples heard
    before it (buffered until it is known): two flights whose controlled part starts at
    different vehicle times lose, delay and duplicate the same samples."""
    from matrix_helpers import faults

    runs = []
    for k0 in (5_000, 9_300):
        a, link, bus = follower(2, faults=faults(loss=0.3, delay_s=0.15, duplicate=0.2, seed=3))
        for k in range(k0 - 800, k0, STEP_MS):  # hover: heard before the first controlled step
            hear_all(a, k)
        assert not a.latest_heard and len(a._pre_k0) == 8 * 5
        await fly_steps(a, link, range(k0, k0 + 6_000, STEP_MS))
        assert a.k0_ms == k0
        runs.append((dict(a.faults.counts), dict(a.drops), a.log.leader_age_ms, a.log.cmd, a.log.holding))
    assert runs[0] == runs[1]
    assert runs[0][0]["lost"] > 0 and runs[0][0]["duplicated"] > 0


async def test_failsafe_announced_on_a_healthy_link_is_re_engaged_once():
    """No telemetry gap, but the vehicle's STATUSTEXT says its setpoint-loss failsafe fired
    (the agent's setpoints were late, e.g. a stalled computer): re-engage, not a pilot."""
    a, link, bus = follower(6)
    await fly_steps(a, link, range(0, 1000, STEP_MS))
    link.mode = "hold"
    link.status_texts.append((time.monotonic(), 4, "Failsafe: offboard lost, holding"))
    await fly_steps(a, link, [1000])
    await asyncio.wait_for(a._recovery_task, 5)
    assert ["failsafe", "hold"] in [e[1:] for e in a.events] and link.mode == "offboard"
    await fly_steps(a, link, range(1100, 1500, STEP_MS))
    assert not a.done.is_set()
    link.mode = "posctl"  # a pilot, later: the old failsafe text does not count again
    await fly_steps(a, link, [1500])
    assert a.outcome == "left_offboard:posctl" and link.calls.count("start_offboard") == 1


async def test_forged_far_future_sample_moves_nothing():
    """A sample stamped far in the receiver's future (a forged one on the leader's key) is
    dropped before it can end the flight (leader DONE), mark a vehicle ready or satisfy
    the lockstep sync; the leader's genuine samples still get through afterwards."""
    agent, link, _bus = follower(1)
    lead = agent.mission.consensus.leader_id
    await fly_steps(agent, link, [1000])
    before = (dict(agent.heard_stamp), set(agent.ready_ids))
    forged = sample(lead, 1000 + A.MAX_FUTURE_MS + 100, seq=10**6,
                    flags=Flags.LEADER | Flags.DONE | Flags.READY | Flags.FAILED)
    agent.on_sample(forged, 0)
    assert agent.drops["implausible"] == 1
    assert agent.leader_done is None and not agent.done.is_set()
    assert (dict(agent.heard_stamp), set(agent.ready_ids)) == before
    await fly_steps(agent, link, [1100, 1200])
    assert agent.latest_heard[lead].stamp_ms == 1200 and not agent.done.is_set()


async def test_a_failing_helper_ends_the_flight_not_the_agent():
    """The helpers are TaskGroup children: one that raises (here the telemetry stream)
    ends the flight with the error in the result, run() never raises, and no helper
    outlives run()."""

    class BrokenStream(FakeLink):
        async def telemetry_stream(self):
            await asyncio.sleep(0.05)
            raise ConnectionError("stream gone")
            yield  # an async generator

    cfg, m = mission()
    link = BrokenStream()
    a = A.Agent(A.AgentConfig(1, m, cfg, start_barrier_s=0.0), link, FakeBus(set(range(1, 7))))
    stop = asyncio.Event()
    res = await asyncio.wait_for(a.run(stop), 10)
    assert res.outcome == "error" and res.error == "telemetry: ConnectionError: stream gone"
    assert "land" in link.calls and res.landed
    assert all(t.done() for t in a._tasks) and len(a._tasks) == 3


# ---------------------------------------------------------------------------- frames and clocks
async def test_own_origin_and_clock_are_put_on_the_mission_frame_and_swarm_clock():
    """A vehicle with its own EKF origin and boot clock (issue 14): the agent publishes and
    judges ages on the swarm clock and in the mission frame, answers on its vehicle's clock,
    and a reboot (time_boot_ms restarting) neither stalls it nor makes an age negative."""
    from uavbridge.models.geodesy import GeoPoint, rounded, to_geodetic, to_ned
    from uavbridge.runtime.frames import DEFAULT_EPOCH_UNIX_MS as EPOCH

    a, link, bus = follower(1)
    a.pub = bus.declare_vehicle(1)
    origin = a.ac.origin
    own = rounded(to_geodetic(80.0, 110.0, 0.0, GeoPoint(origin.lat_deg, origin.lon_deg, origin.alt_m)))
    link.gps_origin = own
    boot0 = 7321  # the vehicle had been on this long at swarm time 0

    def tel(swarm_ms: int, boot_ms: int):
        link.system_time = ((EPOCH + swarm_ms) * 1000, boot_ms)
        local = to_ned(to_geodetic(95.0, 120.0, 0.0, origin), own)[:2]  # at (95, 120) of the mission frame
        return link.tel(boot_ms, pos_ned_m=local)

    for k in range(12):
        hear_all(a, k * STEP_MS)
        await a._on_telemetry(tel(k * STEP_MS, boot0 + k * STEP_MS))
    pub = a.pub.sent
    assert [s.stamp_ms for s in pub] == [k * STEP_MS for k in range(12)]
    assert pub[-1].pos_ned_m == pytest.approx((95.0, 120.0), abs=1e-6)
    assert [sp[2] for sp in link.setpoints[-3:]] == [boot0 + k * STEP_MS for k in (9, 10, 11)]
    assert not any(a.log.holding) and set(a.log.leader_age_ms) == {0}  # the leader is fresh, not 7 s old
    # reboot: time_boot_ms restarts at 0, its SYSTEM_TIME with it; the swarm clock goes on
    for k in range(12, 20):
        hear_all(a, k * STEP_MS)
        await a._on_telemetry(tel(k * STEP_MS, (k - 12) * STEP_MS))
    assert [s.stamp_ms for s in a.pub.sent[12:]] == [k * STEP_MS for k in range(12, 20)]
    assert a.clock.restarts == 1 and a.clock.relearned == 1
    assert min(x for x in a.log.leader_age_ms if x is not None) >= 0 and not any(a.log.holding)


# ---------------------------------------------------------------------------- frame and streams
async def test_real_time_agent_uses_no_telemetry_before_the_vehicle_frame_and_asks_for_step_rates():
    """A stream that starts before the vehicle's clock and origin are known (ArduPilot's TCP
    port): nothing is published or stamped from it while the link says frame_pending (a
    stamp on the vehicle's own clock would lock the neighbours' sequence gates on a future
    stamp); once known, the telemetry is used. Before arming, the agent asks for its step
    streams at one message per step (100 ms)."""
    cfg, m = mission()
    link = FakeLink()
    link.frame_pending = True
    bus = FakeBus(set(range(1, 7)))
    a = A.Agent(A.AgentConfig(1, m, cfg, start_barrier_s=0.0), link, bus)
    task = asyncio.create_task(a.run())
    while "arm" not in link.calls:
        await asyncio.sleep(0.005)
    intervals = [c for c in link.calls[:link.calls.index("arm")]
                 if c == f"command_long:{A.mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL}"]
    assert len(intervals) == len(A.STEP_STREAMS) == 4
    for k in range(0, 300, STEP_MS):
        link.feed(k)
    await asyncio.sleep(0.05)
    pub = bus.publishers[0]
    assert pub.sent == [] and a.now_ms == 0  # nothing published, the clock not fed
    link.frame_pending = False
    link.feed(300)
    while not pub.sent:
        await asyncio.sleep(0.005)
    assert [s.stamp_ms for s in pub.sent] == [300]
    a.stop("test")
    await asyncio.wait_for(task, 10)


async def test_lockstep_sync_is_woken_by_the_last_sample_it_waits_for():
    """A lockstep sync waits for every known vehicle's sample of its step; it is woken (and
    recomputes what it waits for) when the last one is heard or the swarm changes (a
    vehicle leaves), not on every sample: N·(N-1) deliveries a step in one process."""
    cfg, m = mission()
    bus = FakeBus(set(range(1, 7)))
    a = A.Agent(A.AgentConfig(3, m, cfg, lockstep=True, sync_timeout_s=30.0), FakeLink(), bus)
    hear_all(a, 0)  # every other vehicle known (heard once)
    recomputes = []
    ids_of = a._sync_ids
    a._sync_ids = lambda stamp: recomputes.append(stamp) or ids_of(stamp)
    task = asyncio.create_task(a._sync(100))
    await asyncio.sleep(0)
    assert recomputes == [100] and not task.done()
    a.on_sample(sample(1, 0, seq=2), 0)  # an older step's sample: not what it waits for
    for i in (1, 2, 4, 5):
        a.on_sample(sample(i, 100), 0)
        await asyncio.sleep(0)
    assert not task.done() and recomputes == [100]
    a.on_sample(sample(6, 100), 0)  # the last one
    await asyncio.wait_for(task, 5.0)
    assert recomputes == [100, 100] and a.sync_timeouts == 0
    # a vehicle that leaves is not waited for: its leave wakes the sync
    task = asyncio.create_task(a._sync(200))
    for i in (1, 2, 4, 5):
        a.on_sample(sample(i, 200), 0)
    await asyncio.sleep(0)
    assert not task.done()
    bus.present.discard(6)
    a.on_presence(6, False)
    await asyncio.wait_for(task, 5.0)
    assert a.sync_timeouts == 0 and 6 not in a.heard_stamp  # (forgotten: it left)
