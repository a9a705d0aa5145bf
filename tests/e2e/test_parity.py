"""PARITY: in lockstep the full stack (SITL process + UDP MAVLink + Zenoh + agents) against
the offline simulator (`uavbridge eval --formation`, i.e. ``run_episodes(..., formation=True)``)
on the 50 generated validation scenarios: same outcome on >= 95 %, mean leader-trajectory
deviation < 2 m, no inter-vehicle collision, no follower obstacle collision where the
leader succeeds (beyond the offline simulator's own), the same swarm verdict on >= 96 % and
the settled formation RMSE within 0.5 m (the leader holds at the goal while its formation
settles, in both). One set of flights (module fixture),
one test per claim so each failure says which claim broke.

The suite flies the first :data:`SUITE_COUNT` (in shared frames the flight is bit-exact with
the offline simulator, so a step-order or protocol regression shows in every scenario, and
the whole set costs ~10 minutes of flights); the measurement over the set is
``PARITY_START`` / ``PARITY_COUNT`` (e.g. 0 / 50, what docs/faults.md quotes), and
``PARITY_AIRFRAME=multicopter`` flies them on the multicopter airframe.

The reference set is exactly what `uavbridge eval --formation --generate validation` flies:
``generate("validation", 50, 0, formation=True)`` (its keep-outs protect the formation's start
slots) through ``run_episodes(..., formation=True)`` at MAVLink precision (the default).
The SITL freezes its movers until the swarm's first controlled step (lockstep), so the
offline reference starts from the scenario's own world. Each scenario is flown offline on its
own (a batch of one, as the leader agent evaluates its policy): the learned policy's torch
forward pass is not batch-invariant (BLAS picks other kernels for other batch sizes), and the
closed loop turns those ulps into metres, so a 50-row batch is a different reference.
"""

import json
import os
import sys

import numpy as np
import pytest
from tqdm import tqdm

from uavbridge.config import Config
from uavbridge.models.metrics import OUTCOME_NAMES
from uavbridge.cli import args as A
from uavbridge.flight import ControllerSpec, fly, plan_flight
from uavbridge.scenario import generate
from uavbridge.sim import run_episodes

N_SCENARIOS = 50
SUITE_COUNT = 10
# xdist_group: one worker flies the module's flights (a module fixture is per worker)
pytestmark = [pytest.mark.expensive, pytest.mark.timeout(1800), pytest.mark.xdist_group("parity")]


@pytest.fixture(scope="module")
def parity(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("parity")
    # PARITY_AIRFRAME=multicopter: the same claims on the holonomic airframe (issue 14)
    cfg = A.config_with_airframe(Config(), os.environ.get("PARITY_AIRFRAME", "unicycle"))
    start = int(os.environ.get("PARITY_START", "0"))
    count = int(os.environ.get("PARITY_COUNT", str(SUITE_COUNT)))
    scs = generate("validation", N_SCENARIOS, 0, formation=True)[start:start + count]
    assert scs, "empty slice"
    name = A.default_controller()
    flights = []
    for sc in tqdm(scs, desc="parity flights", file=sys.stderr):
        f = tmp_path / f"{sc.name}.json"
        f.write_text(json.dumps(sc.to_json()))
        out = tmp_path / sc.name
        # the real entry point, in this process (the SITL is still its own process)
        ctl = A.make_onboard_controller(name, None, None, None, cfg)
        summary = fly(plan_flight(A.load_one_scenario(str(f)), ctl, ControllerSpec(name), cfg=cfg, lockstep=True,
                                  log_dir=out, plot=False, status=False))
        assert all(summary["landed"].values()) and not summary["errors"], (sc.name, summary["errors"])
        leader = json.loads((out / f"agent_{sc.consensus(cfg.consensus).leader_id}.json").read_text())
        flights.append((summary, np.array(leader["log"]["pos_m"])))
    rows = []
    for sc, (summary, lp) in zip(scs, flights):
        off = run_episodes([sc], A.make_onboard_controller(name, None, None, None, cfg), cfg, formation=True, record=True)
        op = np.vstack([[sc.start_m], off.leader_path[: int(off.steps[0]), 0]])
        k = min(len(lp), len(op))
        rows.append({"name": sc.name, "outcome": summary["outcome"], "offline": OUTCOME_NAMES[int(off.outcome[0])],
                     "dev_m": float(np.mean(np.linalg.norm(lp[:k] - op[:k], axis=1))),
                     "iv": summary["inter_vehicle_collisions"], "fhits": summary["follower_obstacle_collisions"],
                     "fhits_offline": int(off.follower_collisions[0]),
                     "swarm": bool(summary["swarm_success"]), "swarm_offline": bool(off.swarm_success[0]),
                     "rmse_settled": summary["rmse_settled_m"], "rmse_settled_offline": float(off.rmse_settled_m[0])})
    (tmp_path / "parity.json").write_text(json.dumps(rows, indent=1))
    devs = np.array([r["dev_m"] for r in rows])
    print(f"\nparity ({name}): {sum(r['outcome'] == r['offline'] for r in rows)}/{len(rows)} same outcome "
          f"{[(r['name'], r['outcome'], r['offline']) for r in rows if r['outcome'] != r['offline']]}; leader deviation "
          f"mean {devs.mean():.2f} m, median {np.median(devs):.2f} m, < 2 m in {int(np.sum(devs < 2))}/{len(rows)}; "
          f"inter-vehicle collisions {sum(r['iv'] for r in rows)}; follower obstacle collisions (leader succeeded) "
          f"{[(r['name'], r['fhits'], r['fhits_offline']) for r in rows if r['outcome'] == 'success' and r['fhits']]}"
          f"; swarm outcome the same in {sum(r['swarm'] == r['swarm_offline'] for r in rows)}/{len(rows)} "
          f"{[(r['name'], r['swarm'], r['swarm_offline']) for r in rows if r['swarm'] != r['swarm_offline']]}, "
          f"settled RMSE |full stack - offline| max {max(_settled_gaps(rows), default=0.0):.3f} m"
          f"; log {tmp_path}", file=sys.stderr)
    return rows


def _settled_gaps(rows):
    """|settled RMSE full stack − offline| where both flights settled a formation."""
    return [abs(r["rmse_settled"] - r["rmse_settled_offline"]) for r in rows
            if r["rmse_settled"] is not None and np.isfinite(r["rmse_settled_offline"])]


def test_same_swarm_outcome_as_offline(parity):
    """Issue 12: the swarm's verdict (leader arrived, every follower in its slot after the
    settling, no contact) of the full stack is the offline simulator's on >= 48/50."""
    same = sum(r["swarm"] == r["swarm_offline"] for r in parity)
    assert same >= 0.96 * len(parity)


def test_settled_rmse_as_offline(parity):
    gaps = _settled_gaps(parity)
    assert gaps and max(gaps) <= 0.5


def test_same_outcome_as_offline(parity):
    same = sum(r["outcome"] == r["offline"] for r in parity)
    assert same >= 0.95 * len(parity)


def test_no_inter_vehicle_collision(parity):
    assert [r["name"] for r in parity if r["iv"]] == []


def test_leader_trajectory_deviation(parity):
    assert np.mean([r["dev_m"] for r in parity]) < 2.0


def test_no_follower_obstacle_collision_where_leader_succeeds(parity):
    assert [r["name"] for r in parity if r["outcome"] == "success" and r["fhits"] > r["fhits_offline"]] == []
