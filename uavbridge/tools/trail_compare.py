"""One validation episode flown offline with the leader's trail off (left) and on (right),
one PNG: every vehicle's path (dots where a follower flies the trail), the obstacles (movers'
tracks dotted), the goal, and each side's verdict.

    PYTHONPATH=. python uavbridge/tools/trail_compare.py validation-0-0159 OUT.png [ConsensusConfig_field=value ...]

(AIRFRAME=multicopter in the environment for that airframe; the episode name gives the
``--generate validation`` seed.)"""
import sys
from dataclasses import replace
import numpy as np
import matplotlib; matplotlib.use('Agg')
import matplotlib.pyplot as plt
from uavbridge.config import DEFAULT
from uavbridge.cli import args as A
from uavbridge.scenario import generate
from uavbridge.sim import run_episodes
from uavbridge.cli.evaluate import _spawn_in_free_space
import uavbridge.models.trail as T
name, out_png = sys.argv[1], sys.argv[2]
from uavbridge.cli import args as A0
import os
base = A0.config_with_airframe(DEFAULT, os.environ.get('AIRFRAME', 'unicycle'))
kw = {}
for a in sys.argv[3:]:
    k, v = a.split('='); kw[k] = eval(v)
seed = int(name.split('-')[1])
sc = [s for s in generate('validation', 200, seed, formation=True) if s.name == name]
fig, axes = plt.subplots(1, 2, figsize=(16, 8))
log = []
orig = T.LeaderTrail.update
def upd(self, *a, **k):
    u, on = orig(self, *a, **k); log.append(on.copy()); return u, on
T.LeaderTrail.update = upd
for ax, tr_on in zip(axes, (False, True)):
    log.clear()
    cfg = replace(base, consensus=replace(base.consensus, trail=tr_on, **kw))
    scs, _ = _spawn_in_free_space(sc, None, cfg)
    ctl = A.make_controller('td3-apf', None, None, None, cfg)
    res = run_episodes(scs, ctl, cfg, formation=True, record=True)
    tr = res.trace.arrays()
    pos = tr['pos'][:, 0]
    obs = tr['obstacles'][:, 0]
    for o, ob in zip(scs[0].obstacles, obs[0]):
        r = o.half_m
        if o.shape == 'circle':
            ax.add_patch(plt.Circle((ob[1], ob[0]), r, color='gray', alpha=.4))
        else:
            ax.add_patch(plt.Rectangle((ob[1] - r, ob[0] - r), 2 * r, 2 * r, color='gray', alpha=.4))
    for m in range(obs.shape[1]):
        if np.linalg.norm(obs[-1, m] - obs[0, m]) > 1:
            ax.plot(obs[:, m, 1], obs[:, m, 0], 'k:', lw=.5)
    on = np.array(log)[:, 0] if log else None
    for i in range(pos.shape[1]):
        l, = ax.plot(pos[:, i, 1], pos[:, i, 0], lw=1, label=f'{i+1}')
        if on is not None and on.shape[0] == pos.shape[0]:
            ax.plot(pos[on[:, i], i, 1], pos[on[:, i], i, 0], '.', ms=2, color=l.get_color())
        ax.plot(pos[-1, i, 1], pos[-1, i, 0], 'o', color=l.get_color())
    g = scs[0].goal_m
    ax.plot(g[1], g[0], 'r*', ms=15)
    ax.set_aspect('equal'); ax.legend()
    ax.set_title(f"trail={tr_on} out={res.outcome[0]} steps={res.steps[0]} slot_err={res.slot_error_m[0]:.1f} fcol={res.follower_collisions[0]} iv={res.inter_vehicle_collisions[0]}")
fig.savefig(out_png, dpi=80)
print(out_png)
