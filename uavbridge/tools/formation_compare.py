"""One validation episode of a six-UAV formation flown offline with two configurations side
by side, one PNG: every vehicle's path (dots where a follower flies the leader's trail; a
dot every 5 s on each path), its final slot (×), the obstacles (movers' tracks dotted), the
goal, and each side's verdict (leader outcome, steps, farthest follower from its slot at the
end, follower-obstacle and inter-vehicle contacts).

    PYTHONPATH=. python uavbridge/tools/formation_compare.py validation-0-0019 OUT.png \\
        --left pace_min=1.0 --right pace_min=0.3 [--airframe multicopter]

A setting is a ``ConsensusConfig`` field (``pace_goal_m=80``) or a ``SafetyConfig`` one
(``safety.follower_fence_trail=False``); values are Python literals. The episode name
gives the ``--generate validation`` seed. (The pictures of docs/models.md "The leader's
trail": ``--left trail=False --right trail=True``.)
"""

from __future__ import annotations

import argparse
import ast
import sys
from dataclasses import fields, replace

import numpy as np

from uavbridge.cli import args as A
from uavbridge.config import DEFAULT, Config, ConsensusConfig, SafetyConfig
from uavbridge.scenario import generate
from uavbridge.sim import run_episodes
from uavbridge.cli.evaluate import _spawn_in_free_space as spawn_in_free_space
from uavbridge.models.metrics import OUTCOME_NAMES


def _config(base: Config, settings: list[str]) -> Config:
    cc_names = {f.name for f in fields(ConsensusConfig)}
    sf_names = {f.name for f in fields(SafetyConfig)}
    cc_kw, sf_kw = {}, {}
    for item in settings:
        key, sep, text = item.partition("=")
        if not sep:
            raise SystemExit(f"formation_compare: {item!r} is not FIELD=VALUE")
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            raise SystemExit(f"formation_compare: {text!r} ({key}) is not a Python literal") from None
        if key.startswith("safety."):
            if key[7:] not in sf_names:
                raise SystemExit(f"formation_compare: SafetyConfig has no field {key[7:]!r}")
            sf_kw[key[7:]] = value
        elif key in cc_names:
            cc_kw[key] = value
        else:
            raise SystemExit(f"formation_compare: ConsensusConfig has no field {key!r}")
    return replace(base, consensus=replace(base.consensus, **cc_kw), safety=replace(base.safety, **sf_kw))


def _fly(name: str, cfg: Config):
    seed = int(name.split("-")[1])
    scs = [s for s in generate("validation", 200, seed, formation=True) if s.name == name]
    if not scs:
        raise SystemExit(f"formation_compare: no episode {name!r} in --generate validation --count 200 --seed {seed}")
    scs, _moved = spawn_in_free_space(scs, None, cfg)
    trail_on: list[np.ndarray] = []
    from uavbridge.models import trail as T

    update = T.LeaderTrail.update

    def spy(self, *a, **k):  # where each follower flies the trail, step by step
        u, on = update(self, *a, **k)
        trail_on.append(on[0].copy())
        return u, on

    T.LeaderTrail.update = spy
    try:
        res = run_episodes(scs, A.make_controller("td3-apf", None, None, None, cfg), cfg, formation=True, record=True)
    finally:
        T.LeaderTrail.update = update
    return scs[0], res, (np.array(trail_on) if trail_on else None)


def _draw(ax, sc, res, on, title: str, cfg: Config) -> None:
    import matplotlib.pyplot as plt

    tr = res.trace.arrays()
    pos, obs = tr["pos"][:, 0], tr["obstacles"][:, 0]
    for o, ob in zip(sc.obstacles, obs[0]):
        r = o.half_m
        patch = plt.Circle((ob[1], ob[0]), r) if o.shape == "circle" else plt.Rectangle((ob[1] - r, ob[0] - r), 2 * r, 2 * r)
        patch.set(color="gray", alpha=0.4)
        ax.add_patch(patch)
    for m in range(obs.shape[1]):
        if np.linalg.norm(obs[-1, m] - obs[0, m]) > 1:
            ax.plot(obs[:, m, 1], obs[:, m, 0], "k:", lw=0.5)
    cc = sc.consensus(cfg.consensus)
    off = np.asarray(cc.offsets_ned_m, float)
    lead = cc.leader_id - 1
    every = max(1, int(round(5.0 / cfg.kin.dt_s)))
    for i in range(pos.shape[1]):
        (line,) = ax.plot(pos[:, i, 1], pos[:, i, 0], lw=1, label=f"UAV {i + 1}" + (" (leader)" if i == lead else ""))
        c = line.get_color()
        ax.plot(pos[::every, i, 1], pos[::every, i, 0], ".", ms=4, color=c)
        if on is not None and on.shape[0] == pos.shape[0] and i != lead:
            ax.plot(pos[on[:, i], i, 1], pos[on[:, i], i, 0], ".", ms=2, color=c)
        ax.plot(pos[-1, i, 1], pos[-1, i, 0], "o", color=c)
        slot = pos[-1, lead] + off[i] - off[lead]
        if i != lead:
            ax.plot(slot[1], slot[0], "x", ms=9, color=c)
    ax.plot(sc.goal_m[1], sc.goal_m[0], "r*", ms=15)
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.legend(fontsize=7)
    verdict = "swarm success" if res.swarm_success[0] else "swarm failure"
    ax.set_title(f"{title}\n{verdict}: leader {OUTCOME_NAMES[int(res.outcome[0])]} "
                 f"after {res.steps[0]} steps, farthest follower {res.slot_error_m[0]:.1f} m from its slot, "
                 f"follower contacts {res.follower_collisions[0]}, inter-vehicle {res.inter_vehicle_collisions[0]}",
                 fontsize=8)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="formation_compare", description=__doc__.split("\n\n")[0])
    p.add_argument("name", help="a validation episode, e.g. validation-0-0019")
    p.add_argument("out_png")
    p.add_argument("--left", nargs="*", default=[], metavar="FIELD=VALUE")
    p.add_argument("--right", nargs="*", default=[], metavar="FIELD=VALUE")
    p.add_argument("--airframe", default="unicycle")
    a = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = A.config_with_airframe(DEFAULT, a.airframe)
    fig, axes = plt.subplots(1, 2, figsize=(16, 8))
    for ax, settings in zip(axes, (a.left, a.right)):
        cfg = _config(base, settings)
        sc, res, on = _fly(a.name, cfg)
        _draw(ax, sc, res, on, f"{a.name}: {' '.join(settings) or 'shipped'}", cfg)
    fig.tight_layout()
    fig.savefig(a.out_png, dpi=80)
    print(a.out_png)
    return 0


if __name__ == "__main__":
    sys.exit(main())
