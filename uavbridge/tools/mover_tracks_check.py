"""How well the multicopter followers' on-board mover velocity estimate
(:class:`uavbridge.models.obstacle_motion.MoverTracks`, ``step.mover_tracks``) matches the
simulator's true mover velocities (a diagnostic: it reads the world; the flight code does
not).

    PYTHONPATH=. python uavbridge/tools/mover_tracks_check.py [--count N] [--seed S] [--min-scans K]

Flies ``--generate validation`` in formation with ``--airframe multicopter`` (the CLI's
free-space spawn; ``ConsensusConfig.mover_tracks`` on, the sidestep off, so the flights are
main's; ``--set key=value,...`` overrides ConsensusConfig fields) and, every step, matches each follower's tracked centre known for at least
``--min-scans`` scans to the nearest true obstacle centre (within 5 m): the error of its
velocity against that obstacle's true velocity, per shape (circle / square) and for static
obstacles; and coverage: of the (follower, step) pairs with a true mover's surface within
``--near`` m, the share with a known track on that mover. An *encounter* is a (follower,
mover) pair that came within ``--near`` m at some step (counted per batch row: approximate
once episodes end and rows leave the batch).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np

from uavbridge import step as S
from uavbridge import sim
from uavbridge.models.world import SQUARE


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--count", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-scans", type=int, default=None)
    ap.add_argument("--near", type=float, default=30.0)
    ap.add_argument("--set", default=None, help="key=value ConsensusConfig overrides, comma-separated")
    a = ap.parse_args(argv)
    cfg, ctrl, scs = _setup(a)
    min_scans = cfg.consensus.track_min_scans if a.min_scans is None else a.min_scans
    rec: dict[str, list] = {"circle": [], "square": [], "static": []}
    cover = {"circle": [0, 0], "square": [0, 0]}
    enc: dict[str, set] = {"circle": set(), "square": set()}
    enc_known: dict[str, set] = {"circle": set(), "square": set()}
    state: dict = {}
    orig_tracks, orig_advance = S.mover_tracks, S.advance

    def tracks_hook(memory, scan_cm, view, rel_m, mask, cfg_):
        out = orig_tracks(memory, scan_cm, view, rel_m, mask, cfg_)
        state["tracks"], state["pos"] = out, view[..., :2].copy()
        return out

    def advance_hook(st, cmd, world, kin, active=None, still=None, movers=True):
        tr = state.pop("tracks", None)
        if tr is not None:
            _score(tr, state["pos"], world, min_scans, a.near, rec, cover, enc, enc_known, state.setdefault("t", [0]))
        return orig_advance(st, cmd, world, kin, active, still, movers)

    S.mover_tracks, S.advance = tracks_hook, advance_hook
    try:
        sim.run_episodes(scs, ctrl, cfg, formation=True)
    finally:
        S.mover_tracks, S.advance = orig_tracks, orig_advance
    out = {}
    for k, errs in rec.items():
        e = np.asarray(errs).reshape(-1, 2) if errs else np.zeros((0, 2))
        if len(e):
            out[k] = {"samples": len(e), "err_median_m_s": float(np.median(e[:, 0])),
                      "err_p90_m_s": float(np.percentile(e[:, 0], 90)),
                      "heading_err_median_deg": float(np.median(e[:, 1])) if k != "static" else None,
                      "heading_err_p90_deg": float(np.percentile(e[:, 1], 90)) if k != "static" else None}
        else:
            out[k] = {"samples": 0}
    for k in cover:
        out[k]["near_steps"], out[k]["near_steps_known"] = cover[k]
        out[k]["encounters"], out[k]["encounters_known"] = len(enc[k]), len(enc_known[k])
    print(json.dumps(out, indent=1))
    return 0


def _setup(a):
    import contextlib
    import io
    from uavbridge.cli import args as A
    from uavbridge.cli.evaluate import _spawn_in_free_space
    from uavbridge.config import DEFAULT, MULTICOPTER
    from uavbridge.scenario import generate
    cfg = A.config_with_airframe(DEFAULT, MULTICOPTER)
    # the estimate on, flown as main flies (nothing reads it unless --set mover_sidestep=True)
    cfg = replace(cfg, consensus=replace(cfg.consensus, mover_tracks=True, mover_sidestep=False))
    if a.set:
        kv = dict(x.split("=") for x in a.set.split(","))
        cfg = replace(cfg, consensus=replace(cfg.consensus, **{k: (v == "True") if isinstance(
            getattr(cfg.consensus, k), bool) else type(getattr(cfg.consensus, k))(v) for k, v in kv.items()}))
    with contextlib.redirect_stderr(io.StringIO()):
        scs, _ = _spawn_in_free_space(generate("validation", a.count, a.seed, formation=True), None, cfg)
    ctrl = A.make_controller("td3-apf", None, None, None, cfg)
    return cfg, ctrl, scs


def _score(tr, pos, world, min_scans, near, rec, cover, enc, enc_known, tick):
    tick[0] += 1
    c_rel, _r, vel, n = tr[:4]
    c = pos[..., None, :] + c_rel  # (B, V, K, 2)
    known = n >= min_scans
    centres, vtrue, kind, omask = world.centers_m, world.vel_m_s, world.kind, world.mask
    corner = (_r == 0.0)
    moving = omask & (np.linalg.norm(vtrue, axis=-1) > 0.1)
    b = c.shape[0]
    for i in range(b):
        m_c, m_v, m_k, m_ok, m_mv = centres[i], vtrue[i], kind[i], omask[i], moving[i]
        if not m_ok.any():
            continue
        # the error of every known track against the nearest true centre
        kv = np.argwhere(known[i])
        for vv, kk in kv:
            d = _anchor_gap(m_c, world.half_m[i], m_k, c[i, vv, kk], corner[i, vv, kk])
            d = np.where(m_ok, d, np.inf)
            j = int(np.argmin(d))
            if d[j] > 5.0:
                continue
            err = float(np.linalg.norm(vel[i, vv, kk] - m_v[j]))
            if m_mv[j]:
                e = vel[i, vv, kk]
                ang = abs(np.degrees(np.arctan2(m_v[j, 0] * e[1] - m_v[j, 1] * e[0], np.dot(m_v[j], e))))
                rec["square" if m_k[j] == SQUARE else "circle"].append((err, ang))
            else:
                rec["static"].append((err, 0.0))
        # coverage: followers near a true mover
        for j in np.flatnonzero(m_mv):
            shape = "square" if m_k[j] == SQUARE else "circle"
            gap = np.linalg.norm(pos[i] - m_c[j], axis=-1) - world.half_m[i, j]
            for vv in np.flatnonzero(gap < near):
                cover[shape][0] += 1
                enc[shape].add((i, int(vv), int(j)))
                d = np.array([_anchor_gap(m_c[j:j + 1], world.half_m[i, j:j + 1], m_k[j:j + 1], c[i, vv, kk],
                                          corner[i, vv, kk])[0] for kk in range(c.shape[2])])
                if np.any(known[i, vv] & (d < 5.0)):
                    cover[shape][1] += 1
                    enc_known[shape].add((i, int(vv), int(j)))


def _anchor_gap(centres, half, kind, anchor, is_corner):
    """Distance of an anchor from each obstacle's (M,) own anchor: its centre for a circle's
    anchor, its nearest corner for a corner's (a square's corners: centre ± half side)."""
    if not is_corner:
        return np.linalg.norm(centres - anchor, axis=-1)
    q = np.abs(anchor - centres)  # (M, 2) offsets folded into one quadrant
    d = np.linalg.norm(q - half[:, None], axis=-1)
    return np.where(kind == SQUARE, d, np.inf)


if __name__ == "__main__":
    raise SystemExit(main())
