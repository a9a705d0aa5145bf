"""Where a late follower lost the distance to its slot: for each follower out of its slot
(> 5 m) when the settling ended, its slot error when the leader was 300 / 200 / 120 / 60 m
from its goal, at the leader's arrival and at the end, and its mean speed against the
leader's over the leader's final 120 m (and how much of it on the leader's trail); recorded offline flights of the set `uavbridge eval
--formation` flies (the same free-space spawn).

    PYTHONPATH=. python uavbridge/tools/late_followers.py validation-0-0149 validation-0-0198 \\
        [--set FIELD=VALUE ...]

The episode name gives the ``--generate validation`` seed; settings as
uavbridge/tools/formation_compare.py's. Figures and what they led to: docs/models.md "Late
followers (session 12)".
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from uavbridge.cli import args as A
from uavbridge.config import DEFAULT
from uavbridge.tools.formation_compare import _config as config_with, _fly

#: the leader's distances to its goal (m) at which the slot errors are read
MARKS_M = (300.0, 200.0, 120.0, 60.0)


def error_marks(pos: np.ndarray, off: np.ndarray, lead: int, goal_m: np.ndarray, t_arrival: int, t_end: int,
                marks_m: tuple[float, ...] = MARKS_M) -> tuple[dict, np.ndarray]:
    """pos (T, V, 2) one episode's positions, off (V, 2) its δ_i0: ({label: step} with the
    first step the leader was within each of ``marks_m`` of ``goal_m`` (0 if from the
    start), "arrival" and "end"; the slot errors (T, V))."""
    slots = pos[:, lead:lead + 1] + (off - off[lead])[None]
    err = np.linalg.norm(pos - slots, axis=-1)
    dg = np.linalg.norm(pos[:t_arrival + 1, lead] - np.asarray(goal_m, float), axis=-1)
    steps = {}
    for d in marks_m:
        within = np.flatnonzero(dg <= d)
        steps[f"{d:g}m"] = int(within[0]) if within.size else t_arrival
    steps["arrival"], steps["end"] = t_arrival, t_end
    return steps, err


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("episodes", nargs="+")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--airframe", default="unicycle")
    a = p.parse_args(argv)
    cfg = config_with(A.config_with_airframe(DEFAULT, a.airframe), a.set)
    for name in a.episodes:
        sc, res, trail_on = _fly(name, cfg)  # trail_on (T, V): where each follower flew the trail
        cc = sc.consensus(cfg.consensus)
        lead = cc.leader_id - 1
        tr = res.trace.arrays()
        pos, speed = tr["pos"][:, 0], tr["speed"][:, 0]
        t_arr = int(res.steps[0]) - 1
        t_end = t_arr + int(res.settle_steps[0])
        steps, err = error_marks(pos, np.asarray(cc.offsets_ned_m, float), lead, sc.goal_m, t_arr, t_end)
        final = slice(steps["120m"], t_arr + 1)
        print(f"{name}: swarm {bool(res.swarm_success[0])}, slot error {res.slot_error_m[0]:.1f} m; the leader "
              f"{speed[final, lead].mean():.1f} m/s over its last 120 m; steps {steps}")
        for i in range(cc.n_uav):
            if i == lead or err[t_end, i] <= 5.0:
                continue
            at = "  ".join(f"{k} {err[t, i]:.0f}" for k, t in steps.items())
            print(f"  UAV {i + 1}: slot error {at} m; {speed[final, i].mean():.1f} m/s over the leader's last 120 m, "
                  f"{speed[t_arr:t_end + 1, i].mean():.1f} m/s in the settling"
                  + ("" if trail_on is None else f"; on the trail {trail_on[final, i].mean():.0%} of the last 120 m"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
