"""`uavbridge eval --plot --plot-episode worst`: which episode is the worst, and the picture."""

import numpy as np

from uavbridge.cli.evaluate import worst_episode
from uavbridge.models.metrics import COLLISION, SUCCESS
from uavbridge.sim import EpisodeResults


def _res(**kw):
    n = len(kw["outcome"])
    base = dict(names=[f"s{i}" for i in range(n)], steps=np.full(n, 100), min_clearance_m=np.full(n, 5.0))
    base.update(kw)
    return EpisodeResults(**base)


def test_worst_alone_is_a_failure_then_the_tightest_clearance():
    r = _res(outcome=np.array([SUCCESS, SUCCESS, COLLISION, SUCCESS]), min_clearance_m=np.array([3.0, 0.5, 2.0, 1.0]))
    assert worst_episode(r) == 2
    r = _res(outcome=np.array([SUCCESS, SUCCESS, SUCCESS]), min_clearance_m=np.array([3.0, 0.5, 2.0]))
    assert worst_episode(r) == 1


def test_worst_formation_is_a_swarm_failure_then_contacts_then_slot_error():
    out = np.array([SUCCESS] * 4)
    r = _res(outcome=out, swarm_success=np.array([True, False, False, False]),
             follower_collisions=np.array([0, 0, 0, 0]), inter_vehicle_collisions=np.array([0, 0, 1, 0]),
             slot_error_m=np.array([1.0, 90.0, 6.0, 40.0]))
    assert worst_episode(r) == 2  # a contact outranks any slot error
    r.inter_vehicle_collisions = np.zeros(4, int)
    assert worst_episode(r) == 1  # then the largest slot error
    r.slot_error_m = np.array([1.0, 90.0, np.nan, 40.0])  # the leader did not arrive: infinitely far
    assert worst_episode(r) == 2


def test_eval_plots_the_worst_formation_episode(tmp_path, capsys):
    from uavbridge.cli import main

    out = tmp_path / "worst.png"
    rc = main(["eval", "--generate", "validation", "--count", "3", "--formation", "-c", "apf-escape", "--plot",
               str(out), "--plot-episode", "worst", "--no-progress"])
    assert rc == 0
    assert out.stat().st_size > 10_000
    assert "wrote" in capsys.readouterr().out
