"""PARITY: in lockstep the full stack (SITL process + UDP MAVLink + Zenoh + agents) reaches
the offline simulator's outcome (`uavbridge eval --formation`) on >= 95 % of 50 generated
validation scenarios, with mean leader-trajectory deviation < 2 m, no inter-vehicle
collision, and no follower obstacle collision where the leader succeeds.

The SITL's movers keep moving while the swarm arms and climbs (k0 world steps, read from
the flight's first control stamp), so the offline reference starts from that world.
"""

import argparse
import json
import sys
from dataclasses import replace

import numpy as np
import pytest
from tqdm import tqdm

from uavbridge.config import Config
from uavbridge.models.metrics import OUTCOME_NAMES
from uavbridge.models.world import step_obstacles
from uavbridge.runtime import cli_common, cli_fly
from uavbridge.scenario import Obstacle, Scenario, generate
from uavbridge.sim import run_episodes

N_SCENARIOS = 50


def advanced(sc: Scenario, steps: int, dt_s: float) -> Scenario:
    """The scenario with its movers where the SITL's world had them after ``steps``."""
    w = sc.world()
    for _ in range(steps):
        w = step_obstacles(w, dt_s)
    obs = tuple(Obstacle(o.shape, tuple(map(float, w.centers_m[0, k])), o.size_m, tuple(map(float, w.vel_m_s[0, k])))
                for k, o in enumerate(sc.obstacles))
    return replace(sc, obstacles=obs)


@pytest.mark.expensive
@pytest.mark.timeout(900)
def test_full_stack_matches_offline_simulator(tmp_path):
    cfg = Config()
    scs = generate("validation", N_SCENARIOS, 0)
    ns = argparse.Namespace(controller=None, policy=None, k_att=None, k_rep=None)
    name = cli_common.resolve_controller_name(ns)
    flights = []
    for sc in tqdm(scs, desc="parity flights", file=sys.stderr):
        f = tmp_path / f"{sc.name}.json"
        f.write_text(json.dumps(sc.to_json()))
        out = tmp_path / sc.name
        # the real entry point, in this process (the SITL is still its own process)
        summary = cli_fly.execute(cli_fly.parse(["--sitl", "--scenario", str(f), "--lockstep", "--controller", name,
                                                 "--log", str(out), "--no-plot", "--no-status"]))
        assert all(summary["landed"].values()) and not summary["errors"], (sc.name, summary["errors"])
        leader = json.loads((out / f"agent_{sc.consensus(cfg.consensus).leader_id}.json").read_text())
        flights.append((summary, np.array(leader["log"]["pos_m"]), leader["log"]["stamp_ms"][0]))
    k0 = [int(round(stamp / (cfg.kin.dt_s * 1000))) for _s, _p, stamp in flights]
    ref_scs = [advanced(sc, k, cfg.kin.dt_s) for sc, k in zip(scs, k0)]
    ctl = cli_common.build_controller(name, ns, cfg, scs[0])
    off = run_episodes(ref_scs, ctl, cfg, formation=True, record=True)
    same, devs, mismatches, extra_follower_hits = 0, [], [], []
    for b, (summary, lp, _stamp) in enumerate(flights):
        off_outcome = OUTCOME_NAMES[int(off.outcome[b])]
        if summary["outcome"] == off_outcome:
            same += 1
        else:
            mismatches.append((scs[b].name, summary["outcome"], off_outcome))
        op = np.vstack([[scs[b].start_m], off.leader_path[: int(off.steps[b]), b]])
        k = min(len(lp), len(op))
        devs.append(float(np.mean(np.linalg.norm(lp[:k] - op[:k], axis=1))))
        # followers that hit obstacles where the leader succeeded, beyond the offline
        # simulator's own (the generator can spawn a follower touching an obstacle)
        if summary["outcome"] == "success" and summary["follower_obstacle_collisions"] > int(off.follower_collisions[b]):
            extra_follower_hits.append(scs[b].name)
    iv = sum(f[0]["inter_vehicle_collisions"] for f in flights)
    offline_hits = [scs[b].name for b in range(len(scs)) if off.outcome[b] == 1 and off.follower_collisions[b] > 0]
    print(f"\nparity ({name}): {same}/{len(flights)} same outcome {mismatches}; mean leader deviation "
          f"{np.mean(devs):.3f} m (max {np.max(devs):.3f} m); inter-vehicle collisions {iv}; follower obstacle "
          f"collisions beyond offline {extra_follower_hits}; offline's own {offline_hits}", file=sys.stderr)
    assert same >= 0.95 * len(flights)
    assert np.mean(devs) < 2.0
    assert iv == 0
    assert not extra_follower_hits
