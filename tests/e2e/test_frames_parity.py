"""PARITY with realistic frames: the 50 validation scenarios of tests/e2e/test_parity.py flown
with ``--realistic-frames`` (every vehicle its own EKF origin and boot clock) keep the
offline simulator's outcome. The suite flies the first :data:`SUITE_COUNT` (the shared-frame
parity test already flies all 50, and the suite must stay short); the measurement over the
set is ``FRAMES_PARITY_START`` / ``FRAMES_PARITY_COUNT`` (e.g. 0 / 50); each flight's row is
appended to ``FRAMES_PARITY_OUT`` (a JSON-lines file) when given."""

import json
import os
import sys

import pytest

from uavbridge.cli import args as A
from uavbridge.config import Config
from uavbridge.flight import ControllerSpec, fly, plan_flight
from uavbridge.models.metrics import OUTCOME_NAMES
from uavbridge.scenario import generate
from uavbridge.sim import run_episodes

N_SCENARIOS = 50
SUITE_COUNT = 8
pytestmark = [pytest.mark.expensive, pytest.mark.timeout(3600)]


def test_realistic_frames_keep_the_offline_outcome(tmp_path):
    start = int(os.environ.get("FRAMES_PARITY_START", "0"))
    count = int(os.environ.get("FRAMES_PARITY_COUNT", str(SUITE_COUNT)))
    out_file = os.environ.get("FRAMES_PARITY_OUT")
    cfg = Config()
    scs = generate("validation", N_SCENARIOS, 0, formation=True)[start:start + count]
    assert scs, "empty slice"
    name = A.default_controller()
    rows = []
    for sc in scs:
        f = tmp_path / f"{sc.name}.json"
        f.write_text(json.dumps(sc.to_json()))
        ctl = A.make_onboard_controller(name, None, None, None, cfg)
        s = fly(plan_flight(A.load_one_scenario(str(f)), ctl, ControllerSpec(name), cfg=cfg, lockstep=True,
                            log_dir=tmp_path / sc.name, plot=False, status=False, realistic_frames=True))
        off = run_episodes([sc], A.make_onboard_controller(name, None, None, None, cfg), cfg, formation=True)
        row = {"name": sc.name, "outcome": s["outcome"], "offline": OUTCOME_NAMES[int(off.outcome[0])],
               "steps": s["steps"], "offline_steps": int(off.steps[0]), "iv": s["inter_vehicle_collisions"],
               "landed": all(s["landed"].values()), "errors": s["errors"], "sync_timeouts": s["sync_timeouts"]}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
        if out_file:
            with open(out_file, "a") as fh:
                fh.write(json.dumps(row) + "\n")
    assert all(r["landed"] and not r["errors"] and r["sync_timeouts"] == 0 for r in rows), rows
    same = sum(r["outcome"] == r["offline"] for r in rows)
    assert same >= 0.95 * len(rows), [r for r in rows if r["outcome"] != r["offline"]]
    assert sum(r["iv"] for r in rows) == 0
