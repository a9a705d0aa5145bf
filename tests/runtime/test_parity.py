"""PARITY: in lockstep the full stack (SITL process + UDP MAVLink + Zenoh + agents) reaches
the offline simulator's outcome (`uavbridge eval --formation`) on >= 95 % of 50 generated
validation scenarios, with mean leader-trajectory deviation < 2 m, no inter-vehicle
collision, and no follower obstacle collision where the leader succeeds.

The SITL's movers keep moving while the swarm arms and climbs (k0 world steps, read from
the flight's first control stamp), so the offline reference starts from that world.
"""

import argparse
import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from tqdm import tqdm

from uavbridge.config import Config
from uavbridge.models.metrics import OUTCOME_NAMES
from uavbridge.models.world import step_obstacles
from uavbridge.runtime import cli_common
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
        p = subprocess.run([sys.executable, "-m", "uavbridge", "fly", "--sitl", "--scenario", str(f), "--lockstep",
                            "--controller", name, "--log", str(out), "--no-plot", "--no-status"],
                           capture_output=True, text=True, timeout=120)
        summary = json.loads((out / "summary.json").read_text())
        assert all(summary["landed"].values()) and not summary["errors"], (sc.name, p.stderr[-1500:])
        leader = json.loads((out / f"agent_{sc.consensus(cfg.consensus).leader_id}.json").read_text())
        flights.append((summary, np.array(leader["log"]["pos_m"]), leader["log"]["stamp_ms"][0]))
    k0 = [int(round(stamp / (cfg.kin.dt_s * 1000))) for _s, _p, stamp in flights]
    ref_scs = [advanced(sc, k, cfg.kin.dt_s) for sc, k in zip(scs, k0)]
    ctl = cli_common.build_controller(name, ns, cfg, scs[0])
    off = run_episodes(ref_scs, ctl, cfg, formation=True, record=True)
    same, devs = 0, []
    for b, (summary, lp, _stamp) in enumerate(flights):
        off_outcome = OUTCOME_NAMES[int(off.outcome[b])]
        same += summary["outcome"] == off_outcome
        op = np.vstack([[scs[b].start_m], off.leader_path[: int(off.steps[b]), b]])
        k = min(len(lp), len(op))
        devs.append(float(np.mean(np.linalg.norm(lp[:k] - op[:k], axis=1))))
        assert summary["inter_vehicle_collisions"] == 0, scs[b].name
        if summary["outcome"] == "success":
            assert summary["follower_obstacle_collisions"] == 0, scs[b].name
    print(f"parity: {same}/{len(flights)} same outcome, mean leader deviation {np.mean(devs):.3f} m "
          f"(max {np.max(devs):.3f} m)", file=sys.stderr)
    assert same >= 0.95 * len(flights)
    assert np.mean(devs) < 2.0
