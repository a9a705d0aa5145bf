"""The first follower-obstacle contact of formation episodes, and what the follower knew
before it: one block per episode, printed.

    PYTHONPATH=. python uavbridge/tools/mover_contacts.py validation-0-0094 validation-1-0099 \\
        [--set policies/scenarios/dynamic] [--every 4] [--before 40] [FIELD=VALUE ...]

An episode ``validation-S-NNNN`` is drawn from ``--generate validation --count 200 --seed S``
(others from ``--set DIR``), spawned as ``uavbridge eval --formation`` spawns it, flown offline
with the settings (``formation_compare``'s: a ``ConsensusConfig`` field, ``safety.FIELD``, or
``sensor.motion_points=...``). For each follower's first contact: the step, whether the leader
had arrived (settling), the obstacle (mover or not), then every ``--every`` steps over the
``--before`` steps before it: the follower's speed and heading (its telemetry view), the
obstacle's surface distance, bearing from the heading, velocity (from its track) and true
closing speed, the perceived point nearest that bearing and its closing speed as the
follower's obstacle-motion estimate had it, the nearest other obstacle, its slot's distance
and bearing, the law's acceleration u, its command [a_c, ω_c] and the filter's; ``ESC`` marks
the steps where consensus.mover_escape turned the follower away sideways."""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import replace

import numpy as np

from uavbridge import step as S
from uavbridge.cli import args as A
from uavbridge.cli.evaluate import _spawn_in_free_space
from uavbridge.config import DEFAULT
from uavbridge.models import consensus as cons
from uavbridge.models.world import World, surface_distance
from uavbridge.scenario import generate, resolve
from uavbridge.sim import run_episodes
from uavbridge.tools.formation_compare import _config


def _deg(a: float) -> float:
    return (math.degrees(a) + 180.0) % 360.0 - 180.0


class _Spy:
    """Records, step by step, what the follower pipeline saw and decided (batch of one)."""

    def __init__(self) -> None:
        self.rec: dict[str, list] = {}
        self.esc: dict[int, tuple] = {}

    def __enter__(self) -> "_Spy":
        self.saved = (S.obstacle_motion, S.follower_command, cons.follower_control, cons.mover_escape)
        om, fc, fctl, me = self.saved
        rec = self.rec

        def om2(memory, view, rel, mask, cfg):
            c = om(memory, view, rel, mask, cfg)
            for k, v in (("view", view), ("rel", rel), ("mask", mask), ("closing", c)):
                rec.setdefault(k, []).append(None if v is None else v.copy())
            return c

        def fctl2(*a, **k):
            u, cmd = fctl(*a, **k)
            rec.setdefault("u", []).append(u.copy())
            rec.setdefault("nom", []).append(cmd.copy())
            return u, cmd

        def fc2(*a, **k):
            out = fc(*a, **k)
            rec.setdefault("cmd", []).append(out.copy())
            return out

        def me2(*a, **k):
            r = me(*a, **k)
            if r is not None:
                self.esc[len(rec.get("u", []))] = (r[1].copy(), r[3].copy())
            return r

        S.obstacle_motion, S.follower_command, cons.follower_control, cons.mover_escape = om2, fc2, fctl2, me2
        return self

    def __exit__(self, *exc) -> None:
        S.obstacle_motion, S.follower_command, cons.follower_control, cons.mover_escape = self.saved


def report(sc, cfg, every: int, before: int) -> None:
    with _Spy() as spy:
        res = run_episodes([sc], A.make_controller("td3-apf", None, None, None, cfg), cfg, formation=True, record=True)
    rec, tr = spy.rec, res.trace.arrays()
    cc = sc.consensus(cfg.consensus)
    lead = cc.leader_id - 1
    offs = np.asarray(cc.offsets_ned_m, float)
    w0 = sc.world()
    mover = np.linalg.norm(w0.vel_m_s[0], axis=-1) > 0
    arrive = int(res.steps[0])
    print(f"== {sc.name}: leader outcome {int(res.outcome[0])} after {arrive} steps, settling {int(res.settle_steps[0])}, "
          f"swarm success {bool(res.swarm_success[0])}, followers hit {int(res.follower_collisions[0])}, "
          f"slot error {res.slot_error_m[0]:.1f} m")

    def world_at(t: int) -> World:
        return World(tr["obstacles"][max(t, 0)], w0.half_m, w0.kind, w0.vel_m_s, w0.mask, w0.arena_max_m,
                     w0.arena_min_m)

    first: dict[int, tuple[int, int]] = {}
    for t in range(tr["pos"].shape[0]):
        d, _ = surface_distance(tr["pos"][t], world_at(t))
        for f in range(d.shape[1]):
            if f != lead and f not in first and d[0, f].min() <= cfg.kin.vehicle_radius_m:
                first[f] = (t, int(np.argmin(d[0, f])))
    for f, (t, m) in sorted(first.items(), key=lambda x: x[1][0]):
        print(f"  UAV {f + 1} hits obstacle {m} ({'mover' if mover[m] else 'static'}) at step {t + 1}, "
              f"{'settling' if t >= arrive else 'flying'} ({t + 1 - arrive:+d} from the leader's arrival)")
        for k in sorted(set(range(max(0, t - before), t + 1, every)) | {t}):
            view = rec["view"][k][0, f]
            p, psi, v = view[:2], view[2], view[3]
            c, cn = tr["obstacles"][k - 1 if k else 0][0], tr["obstacles"][k][0]
            vm = (cn[m] - c[m]) / cfg.kin.dt_s
            dd, _ = surface_distance(rec["view"][k][:, :, :2], world_at(k - 1))
            rel_m = c[m] - p
            brg = math.atan2(rel_m[1], rel_m[0])
            close = -float(np.dot(vm, rel_m / np.linalg.norm(rel_m)))
            rel, mk, cl = rec["rel"][k][0, f], rec["mask"][k][0, f], rec["closing"][k]
            seen = "nothing perceived"
            if mk.any():
                dang = np.where(mk, np.abs(np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - brg)))), np.inf)
                j = int(np.argmin(dang))
                est = float("nan") if cl is None else cl[0, f, j]
                seen = f"point {np.linalg.norm(rel[j]):5.1f} m {math.degrees(dang[j]):4.1f}° off, closing {est:4.2f}"
            other = [o for o in np.argsort(dd[0, f]) if o != m][0]
            slot = tr["pos"][k - 1 if k else 0][0, lead] + offs[f] - offs[lead] - p
            u, nom, cmd = rec["u"][k][0, f], rec["nom"][k][0, f], rec["cmd"][k][0, f]
            e = spy.esc.get(k)
            tag = "ESC" if e is not None and e[0][0, f] else "   "
            print(f"   {tag} {k + 1:4d} v {v:5.2f} hdg {_deg(psi):6.1f} | obstacle {dd[0, f, m]:5.1f} m at "
                  f"{_deg(brg - psi):6.1f}°, vel ({vm[0]:+.1f},{vm[1]:+.1f}), closing {close:+.2f} | {seen} | "
                  f"next {other} ({'mover' if mover[other] else 'static'}) {dd[0, f, other]:5.1f} m | slot "
                  f"{np.linalg.norm(slot):5.1f} m at {_deg(math.atan2(slot[1], slot[0]) - psi):6.1f}° | u ({u[0]:+.1f},"
                  f"{u[1]:+.1f}) law [{nom[0]:+.1f},{nom[1]:+.2f}] filter [{cmd[0]:+.1f},{cmd[1]:+.2f}]")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("episodes", nargs="+", help="episode names, then FIELD=VALUE settings")
    p.add_argument("--set", help="a scenario directory for names that are not validation-S-NNNN")
    p.add_argument("--every", type=int, default=4)
    p.add_argument("--before", type=int, default=40)
    a, extra = p.parse_known_args(argv)
    if any("=" not in x for x in extra):
        p.error(f"unrecognized arguments: {' '.join(x for x in extra if '=' not in x)}")
    names = [x for x in a.episodes if "=" not in x]
    settings = [x for x in a.episodes + extra if "=" in x]
    points = [x for x in settings if x.startswith("sensor.motion_points=")]
    cfg = _config(DEFAULT, [x for x in settings if x not in points])
    if points:
        cfg = replace(cfg, sensor=replace(cfg.sensor, motion_points=points[-1].split("=", 1)[1].strip("'\"")))
    for name in names:
        parts = name.split("-")
        if parts[0] == "validation":
            scs = [s for s in generate("validation", 200, int(parts[1]), formation=True) if s.name == name]
        else:
            scs = [s for s in resolve(a.set) if s.name == name] if a.set else []
        if not scs:
            print(f"mover_contacts: no episode {name!r}", file=sys.stderr)
            return 2
        scs, _ = _spawn_in_free_space(scs, None, cfg)
        report(scs[0], cfg, a.every, a.before)
    return 0


if __name__ == "__main__":
    sys.exit(main())
