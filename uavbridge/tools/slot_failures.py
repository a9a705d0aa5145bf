"""Classify the swarm failures that are slot errors only (the leader arrived, no contact of
any kind, a follower farther than 5 m from its slot when the settling ended), from a
recorded offline flight of the set `uavbridge eval --formation` flies.

    PYTHONPATH=. python uavbridge/tools/slot_failures.py --generate validation --seed 0 [--count 200]
    PYTHONPATH=. python uavbridge/tools/slot_failures.py -s policies/scenarios/dynamic
        [--set FIELD=VALUE ...] [--airframe multicopter] [--json OUT.json]

Each failing follower gets one class, the first of these that fits (its slot error at the
leader's arrival e_a, the smallest during the settling e_min, at the end e_end):

* ``slot-blocked``: its final slot is within 3 m of an obstacle surface (or inside one);
* ``pushed``: it was within 5 m of its slot during the settling (e_min <= 5 m) and left it,
  or it was on its way (e_a > 30 m) and ended farther out still; ``pushed-mover`` when a
  mover came within 20 m of it meanwhile;
* ``late``: e_a > 30 m (it was still on its way when the leader arrived);
* ``crossing``: at the arrival it was nearer another follower's slot than its own, or the
  assignment of followers to slots with the least summed distance is not the identity and
  moves it;
* ``dragged``: a follower-edge neighbour (eq 20) ended farther than 15 m from its own slot
  and this follower ended within 25 m of its slot;
* ``stuck``: an obstacle within 15 m of it at the end, moving slower than 1 m/s;
* ``slow``: the rest (close but not settled within the 100 steps).

An episode's class (``primary``) is that of its follower farthest from its slot at the end.
Figures and what they led to: docs/models.md "The slot-error failures classified".
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from dataclasses import replace

import numpy as np

from uavbridge.cli import args as A
from uavbridge.cli.evaluate import _spawn_in_free_space
from uavbridge.config import DEFAULT, Config
from uavbridge.models import consensus as cons
from uavbridge.models.metrics import SUCCESS
from uavbridge.models.world import World, stack_worlds, surface_distance
from uavbridge.scenario import generate, resolve
from uavbridge.tools.formation_compare import _config as config_with  # FIELD=VALUE settings


def best_assignment(pos: np.ndarray, slots: np.ndarray) -> tuple[int, ...]:
    """The permutation p (follower k -> slot p[k]) with the least summed distance (brute force)."""
    n = len(pos)
    d = np.linalg.norm(pos[:, None, :] - slots[None, :, :], axis=-1)
    best, best_p = np.inf, tuple(range(n))
    for p in itertools.permutations(range(n)):
        s = d[np.arange(n), p].sum()
        if s < best - 1e-9:
            best, best_p = s, p
    return best_p


def classify(scenarios, res, cfg: Config) -> list[dict]:
    tr = res.trace.arrays()
    pos, speed, obst = tr["pos"], tr["speed"], tr["obstacles"]  # (T, B, V, 2), (T, B, V), (T, B, M, 2)
    ccs = [sc.consensus(cfg.consensus) for sc in scenarios]
    cc = ccs[0]
    lead = cc.leader_id - 1
    topo = cons.Topology.from_config(cc)
    fol = [i for i in range(cc.n_uav) if i != lead]
    nbrs = {i: [int(j) for j, w in zip(topo.nbr[i], topo.weight[i]) if w > 0 and j != lead] for i in fol}
    world = stack_worlds([sc.world() for sc in scenarios])
    rows = []
    for b, sc in enumerate(scenarios):
        ok_leader = res.outcome[b] == SUCCESS
        contact = res.follower_collisions[b] > 0 or res.inter_vehicle_collisions[b] > 0
        if not ok_leader or contact or res.swarm_success[b]:
            continue
        off = np.asarray(ccs[b].offsets_ned_m, float)
        t_arr = int(res.steps[b]) - 1
        t_end = t_arr + int(res.settle_steps[b])
        slots = pos[:, b, lead:lead + 1] + (off - off[lead])[None]  # (T, V, 2)
        err = np.linalg.norm(pos[:, b] - slots, axis=-1)  # (T, V)
        w = world.take([b])
        movers = np.linalg.norm(w.vel_m_s[0], axis=-1) > 0
        sd_end, _ = surface_distance(slots[t_end][None], replace(w, centers_m=obst[t_end, b][None]))
        assign = best_assignment(pos[t_arr, b, fol], slots[t_arr, fol])
        out = {}
        for k, i in enumerate(fol):
            if err[t_end, i] <= 5.0:
                continue
            e_a, e_min, e_end = err[t_arr, i], err[t_arr:t_end + 1, i].min(), err[t_end, i]
            near_slot = int(np.argmin(np.linalg.norm(pos[t_arr, b, i] - slots[t_arr, fol], axis=-1)))
            mover_near = False
            for t in range(t_arr, t_end + 1):
                d = np.linalg.norm(obst[t, b][movers & w.mask[0]] - pos[t, b, i], axis=-1) - w.half_m[0][movers & w.mask[0]]
                if d.size and d.min() < 20.0:
                    mover_near = True
                    break
            d_obs_end = np.min(np.linalg.norm(obst[t_end, b][w.mask[0]] - pos[t_end, b, i], axis=-1)
                               - w.half_m[0][w.mask[0]], initial=np.inf)
            nb_far = [j for j in nbrs[i] if err[t_end, j] > 15.0]
            if sd_end[0, i].min(initial=np.inf) < 3.0:
                cls = "slot-blocked"
            elif e_min <= 5.0:
                cls = "pushed-mover" if mover_near else "pushed"
            elif e_a > 30.0 and e_end > e_a:
                cls = "pushed-mover" if mover_near else "pushed"  # on its way, and driven back
            elif e_a > 30.0:
                cls = "late"
            elif fol[near_slot] != i or assign[k] != k:
                cls = "crossing"
            elif nb_far and e_end <= 25.0:
                cls = "dragged"
            elif d_obs_end < 15.0 and speed[t_end, b, i] < 1.0:
                cls = "stuck"
            else:
                cls = "slow"
            out[i + 1] = dict(cls=cls, e_arrival=round(float(e_a), 1), e_min=round(float(e_min), 1),
                              e_end=round(float(e_end), 1), mover_near=mover_near,
                              nearest_slot=fol[near_slot] + 1, neighbours_far=[j + 1 for j in nb_far],
                              obstacle_m=round(float(d_obs_end), 1))
        worst = max(out, key=lambda i: out[i]["e_end"]) if out else None
        rows.append(dict(name=sc.name, primary=out[worst]["cls"] if out else "none", settle_steps=int(res.settle_steps[b]), slot_error_m=round(float(res.slot_error_m[b]), 1),
                         assignment=[fol[a] + 1 for a in assign], followers=out))
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--generate", default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--count", type=int, default=200)
    p.add_argument("-s", "--scenarios", default=None, help="a directory of scenario files")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--airframe", default="unicycle")
    p.add_argument("--json", default=None, help="write the rows here")
    a = p.parse_args(argv)
    cfg = config_with(A.config_with_airframe(DEFAULT, a.airframe), a.set)
    if a.scenarios:
        scs = resolve(a.scenarios)
    else:
        scs = generate(a.generate or "validation", a.count, a.seed, formation=True)
    scs, _ = _spawn_in_free_space(scs, None, cfg)
    ctl = A.make_controller("td3-apf", None, None, None, cfg)
    from uavbridge.sim import run_episodes
    res = run_episodes(scs, ctl, cfg, formation=True, record=True)
    rows = classify(scs, res, cfg)
    counts: dict[str, int] = {}
    primary: dict[str, int] = {}
    for r in rows:
        primary[r["primary"]] = primary.get(r["primary"], 0) + 1
        for f in r["followers"].values():
            counts[f["cls"]] = counts.get(f["cls"], 0) + 1
        cl = sorted({f["cls"] for f in r["followers"].values()})
        print(f"{r['name']}  {r['primary']:<13} settle {r['settle_steps']:3d}  worst {r['slot_error_m']:6.1f} m  classes {','.join(cl)}  "
              + "  ".join(f"UAV{i}:{f['cls']}(a{f['e_arrival']}/min{f['e_min']}/end{f['e_end']}"
                          f"{'/mv' if f['mover_near'] else ''}{'/nb' + str(f['neighbours_far']) if f['neighbours_far'] else ''}"
                          f"/near{f['nearest_slot']}/obs{f['obstacle_m']})"
                          for i, f in r["followers"].items()) + f"  assign {r['assignment']}")
    n = len(scs)
    print(f"swarm success {float(np.mean(res.swarm_success)):.1%}  leader {float(np.mean(res.outcome == SUCCESS)):.1%}  "
          f"slot-only failures {len(rows)} of {n}  by the worst follower {primary}  all failing followers {counts}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(dict(rows=rows, counts=counts, primary=primary, swarm=float(np.mean(res.swarm_success))), fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
