"""Agents against the in-memory fake SITL (fakes.FakeSitl): the same decisions as the offline
simulator, fault injection, stop -> land. The real SITL is in test_fly_sitl.py."""

import asyncio

import numpy as np
import pytest

from uavbridge.config import Config, SafetyConfig
from uavbridge.leader import EscapeController
from uavbridge.runtime.agents import AgentConfig
from uavbridge.runtime.cores import FollowerCore, LeaderCore, Mission
from uavbridge.runtime.faults import FaultConfig
from uavbridge.flight.in_process import run_swarm
from uavbridge.flight.metrics import flight_summary
from uavbridge.scenario import builtin
from uavbridge.sim import run_episodes, summarize


def controller(cfg):
    return EscapeController(cfg, cfg.apf.k_att_default, cfg.apf.k_rep_default)


async def fly_fake(fake_sitl, bus_config, name, cfg: Config | None = None, **ac_kw):
    cfg = cfg or Config()
    sc = builtin(name)
    sitl = fake_sitl(sc, cfg)
    m = Mission.from_scenario(sc, cfg)
    ids = tuple(range(1, m.consensus.n_uav + 1))
    acs = [AgentConfig(i, m, cfg, lockstep=True, expected_ids=ids, **ac_kw) for i in ids]

    async def open_link(i):
        return sitl.links[i - 1]

    stop = asyncio.Event()
    res = await run_swarm(m, acs, controller(cfg), open_link, bus_config, stop)
    return cfg, sc, m, sitl, res


#: the leader's filter blind to obstacles: its path is then continuous in the µm round-off
#: between the agents' and the simulator's views (MAVLink's float32), which the flight may
#: amplify but never turns into another branch; with obstacles in it (shipped) a turn
#: candidate picked instead of another flips on that round-off: see the next test
PLUMBING = Config(safety=SafetyConfig(leader_obstacles=False))


@pytest.mark.parametrize("name", ["open", "several"])
async def test_fake_flight_reproduces_offline(fake_sitl, bus_config, name):
    cfg, sc, m, sitl, res = await fly_fake(fake_sitl, bus_config, name, PLUMBING)
    off = run_episodes([sc], controller(cfg), cfg, formation=True, record=True)
    summ, _ = flight_summary(res.results, m, cfg)
    lead = res.results[m.consensus.leader_id]
    assert lead.outcome == summarize(off)["per_scenario"][sc.name]["outcome"] == "success"
    assert abs(lead.steps - int(off.steps[0])) <= 3
    lp = np.array(lead.log.pos_m)
    op = np.vstack([[sc.start_m], off.leader_path[:, 0]])
    k = min(len(lp), len(op))
    dev = np.linalg.norm(lp[:k] - op[:k], axis=1)
    # the leader keeps clear of the followers it hears (KF estimates, exact to ~µm), so
    # its path is the offline one up to that round-off, amplified by the flight
    assert np.mean(dev) < 0.2 and np.max(dev) < 1.0
    # followers: same formation error as offline (KF on exact samples, lockstep sync)
    assert summ["max_rmse_m"] == pytest.approx(float(off.max_rmse_m[0]), rel=0.05, abs=0.5)
    assert summ["inter_vehicle_collisions"] == 0
    # after the arrival the leader holds while the formation settles, as offline: the same
    # settling steps, the same swarm verdict, the same slot error and settled RMSE
    assert summ["settle_steps"] == int(off.settle_steps[0])
    assert summ["swarm_success"] == bool(off.swarm_success[0])
    assert summ["slot_error_m"] == pytest.approx(float(off.slot_error_m[0]), abs=0.05)
    assert summ["rmse_settled_m"] == pytest.approx(float(off.rmse_settled_m[0]), abs=0.05)
    assert summ["rmse_arrival_m"] == pytest.approx(float(off.rmse_arrival_m[0]), abs=0.05)
    assert all(r.landed for r in res.results.values())
    assert all(sitl.landed)


async def test_fake_flight_with_the_shipped_filter_gives_the_offline_verdict(fake_sitl, bus_config):
    """The shipped configuration (the leader's filter sees obstacles and may turn it): the same
    outcome and swarm verdict as offline, the settled RMSE within 0.5 m (issue 12's parity
    criterion; the 50-flight full stack is tests/e2e/test_parity.py)."""
    cfg, sc, m, sitl, res = await fly_fake(fake_sitl, bus_config, "several")
    off = run_episodes([sc], controller(cfg), cfg, formation=True, record=True)
    summ, _ = flight_summary(res.results, m, cfg)
    lead = res.results[m.consensus.leader_id]
    assert lead.outcome == summarize(off)["per_scenario"][sc.name]["outcome"] == "success"
    assert summ["swarm_success"] == bool(off.swarm_success[0])
    assert summ["rmse_settled_m"] == pytest.approx(float(off.rmse_settled_m[0]), abs=0.5)
    assert summ["inter_vehicle_collisions"] == 0
    assert all(r.landed for r in res.results.values())


async def test_fault_injection_counts_and_formation_holds(fake_sitl, bus_config):
    cfg, sc, m, sitl, res = await fly_fake(fake_sitl, bus_config, "open",
                                           faults=FaultConfig(loss=0.3, delay_s=0.15, seed=1))
    lead = res.results[m.consensus.leader_id]
    assert lead.outcome == "success"
    lost = sum(r.drops.get("injected_loss", 0) for r in res.results.values())
    heard = sum(len(r.log.stamp_ms) for r in res.results.values()) * 5
    assert 0.2 < lost / heard < 0.4
    summ, _ = flight_summary(res.results, m, cfg)
    assert summ["inter_vehicle_collisions"] == 0


async def test_stop_lands_everyone(fake_sitl, bus_config):
    cfg = Config()
    sc = builtin("open")
    sitl = fake_sitl(sc, cfg)
    m = Mission.from_scenario(sc, cfg)
    ids = tuple(range(1, 7))
    acs = [AgentConfig(i, m, cfg, lockstep=True, expected_ids=ids) for i in ids]

    async def open_link(i):
        return sitl.links[i - 1]

    stop = asyncio.Event()

    async def stopper():
        while not any(len(x) > 30 for x in [sitl.path]):
            await asyncio.sleep(0.01)
        stop.set()

    t = asyncio.create_task(stopper())
    res = await asyncio.wait_for(run_swarm(m, acs, controller(cfg), open_link, bus_config, stop), 60)
    t.cancel()
    assert all(r.landed for r in res.results.values())
    assert res.results[5].outcome == "stopped"
    assert all(sitl.landed)


def test_cores_are_the_shared_models():
    """Leader and follower decisions equal one offline step (one vehicle, exact inputs)."""
    from uavbridge import step as S
    from uavbridge.models import consensus as cons
    from uavbridge.models.control import command_to_setpoint
    from uavbridge.models.kinematics import velocity_ned
    from uavbridge.models.sensor import perceive, scan_cm
    from uavbridge.leader import LeaderContext

    cfg = Config()
    sc = builtin("several")
    m = Mission.from_scenario(sc, cfg)
    world = sc.world()
    rng = np.random.default_rng(3)
    state = np.zeros((6, 4))
    state[:, :2] = np.asarray(sc.start_m) + rng.normal(size=(6, 2)) * 20
    state[:, 2] = rng.uniform(0, 6.28, 6)
    state[:, 3] = rng.uniform(0, 20, 6)
    scan = scan_cm(state[None, :, :2], world, cfg.sensor)[0]
    vel_all = velocity_ned(state)
    heard = {i + 1: (state[i, :2], vel_all[i]) for i in range(6)}
    omask = ~np.eye(6, dtype=bool)[None]
    lc = LeaderCore(cfg, m, controller(cfg))
    dec = lc.decide(state[4], scan[4], heard)
    rel, mask = perceive(scan[None], cfg.sensor)
    ctl = controller(cfg)
    ctl.reset(1)
    # the leader's step as the offline simulator assembles it: every other vehicle kept clear
    # of, every follower paced on (its slot relative to the leader)
    ctx = LeaderContext(state[None, 4], np.array([sc.goal_m]), rel[:, 4], mask[:, 4], world.arena_max_m,
                        world.arena_min_m, np.array([sc.max_steps]))
    offs = np.asarray(m.consensus.offsets_ned_m)
    fol = [i for i in range(6) if i != 4]
    cmd, _fo = S.leader_command(ctl, ctx, cfg, (state[None, :, :2], vel_all[None], omask[:, 4]), m.consensus,
                                (state[None, fol, :2], (offs[fol] - offs[4])[None], np.ones((1, 5), bool)))
    np.testing.assert_allclose(dec.cmd, cmd[0])
    vel, w = command_to_setpoint(state[None, 4], cmd, cfg.kin)
    np.testing.assert_allclose(dec.vel_ned_m_s, vel[0], rtol=1e-6)  # as MAVLink carries it (float32)
    # every follower, all vehicles heard exactly: the offline simulator's batch call
    topo = cons.Topology.from_config(m.consensus)
    off = topo.offsets_m
    pos = state[None, :, :2]
    # (through the safety filter, as every follower flies)
    cmd_all = S.follower_command(state[None], pos[:, topo.nbr], vel_all[None][:, topo.nbr], off[None][:, topo.nbr],
                                 topo.weight[None], off[None], rel, mask, pos[:, None].repeat(6, axis=1),
                                 vel_all[None, None].repeat(6, axis=1), omask, m.consensus, cfg.kin, cfg.safety)
    for i in m.consensus.follower_ids:
        dec = FollowerCore(cfg, m, i).decide(state[i - 1], scan[i - 1], heard)
        np.testing.assert_allclose(dec.cmd, cmd_all[0, i - 1], atol=1e-9)
