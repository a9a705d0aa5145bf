"""PNG figures of a flight: what the paper's Figs 9-25 show.

Map axes follow NED on a map: east to the right, north up.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from uavbridge.config import Config  # noqa: E402
from uavbridge.models.metrics import OUTCOME_NAMES  # noqa: E402
from uavbridge.scenario import Scenario  # noqa: E402


def draw_map(ax, sc: Scenario, pos: np.ndarray, obstacles_t: np.ndarray | None, leader: int, labels: list[str]) -> None:
    """pos (T, V, 2) NED; obstacles_t (T, M, 2) mover centres over time (optional)."""
    ax.set_xlim(0, sc.arena_m[0])
    ax.set_ylim(0, sc.arena_m[1])
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    for k, o in enumerate(sc.obstacles):
        moving = any(o.velocity_m_s)
        color = "tab:green" if moving else "0.45"
        cn, ce = o.center_m
        if obstacles_t is not None and moving:
            tr = obstacles_t[:, k]
            ax.plot(tr[:, 1], tr[:, 0], ":", color=color, lw=0.8)
            cn, ce = tr[-1]
        if o.shape == "circle":
            ax.add_patch(Circle((ce, cn), o.half_m, color=color, alpha=0.6))
        else:
            ax.add_patch(Rectangle((ce - o.half_m, cn - o.half_m), 2 * o.half_m, 2 * o.half_m, color=color, alpha=0.6))
    cmap = plt.get_cmap("tab10")
    for v in range(pos.shape[1]):
        style = dict(lw=2.2, color="tab:red") if v == leader else dict(lw=1.0, color=cmap(v % 10))
        ax.plot(pos[:, v, 1], pos[:, v, 0], label=labels[v], **style)
        ax.plot(pos[-1, v, 1], pos[-1, v, 0], "o", ms=3, color=style["color"])
    ax.plot(sc.start_m[1], sc.start_m[0], "ks", ms=6, label="start")
    ax.add_patch(Circle((sc.goal_m[1], sc.goal_m[0]), sc.goal_radius_m, fill=False, color="tab:blue", lw=1.5))
    ax.plot(sc.goal_m[1], sc.goal_m[0], "b*", ms=10, label="goal")
    ax.legend(fontsize=6, loc="best")


def _draw_slots(ax, pos: np.ndarray, offsets_m: np.ndarray, leader: int) -> None:
    """Each follower's slot at the end (the leader's last position + δ_i0 − δ_leader) and
    the line from where the follower is to it."""
    slot = pos[-1, leader] + (offsets_m - offsets_m[leader])
    for i in range(pos.shape[1]):
        if i == leader:
            continue
        ax.plot([pos[-1, i, 1], slot[i, 1]], [pos[-1, i, 0], slot[i, 0]], "-", color="0.3", lw=0.6)
        ax.plot(slot[i, 1], slot[i, 0], "x", color="k", ms=5, label="slots at the end" if i == (leader == 0) else None)


def _min_gaps(pos: np.ndarray, radius_m: float) -> np.ndarray:
    """(T,) smallest disc-to-disc gap between two vehicles at each step."""
    d = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)
    d[:, np.arange(pos.shape[1]), np.arange(pos.shape[1])] = np.inf
    return d.min(axis=(1, 2)) - 2 * radius_m


def plot_flight(sc: Scenario, res, cfg: Config, out: str | Path, title: str | None = None) -> list[str]:
    """One PNG: map, formation error (eq 32), control accelerations and turn rates, gains."""
    tr = res.trace.arrays()
    pos = tr["pos"][:, 0]  # (T, V, 2)
    cmd = tr["cmd"][:, 0]
    speed = tr["speed"][:, 0]
    v = pos.shape[1]
    formation = v > 1
    leader = sc.consensus(cfg.consensus).leader_id - 1 if formation else 0
    labels = [f"UAV {i + 1}" + (" (leader)" if i == leader else "") for i in range(v)]
    fig, axes = plt.subplots(2, 2, figsize=(12, 10))
    outcome = OUTCOME_NAMES[int(res.outcome[0])]
    fig.suptitle(f"{title or sc.name}: {outcome} after {int(res.steps[0])} steps")
    draw_map(axes[0, 0], sc, pos, tr["obstacles"][:, 0] if tr["obstacles"].size else None, leader, labels)
    t = np.arange(pos.shape[0])
    ax = axes[0, 1]
    if formation:
        _draw_slots(axes[0, 0], pos, np.asarray(sc.consensus(cfg.consensus).offsets_ned_m, float), leader)
        axes[0, 0].legend(fontsize=6, loc="best")
        ax.plot(t, tr["rmse"][:, 0], color="k", label="RMSE (eq 32)")
        ax.set_ylabel("formation RMSE, eq 32 (m)")
        ax.set_title("formation error; settling after the leader's end")
        end = int(res.steps[0])
        if end < t[-1]:
            ax.axvspan(end, t[-1], color="tab:blue", alpha=0.08, label="settling")
        ax.axvline(end, color="tab:blue", ls="--", lw=0.8)
        gap = _min_gaps(pos, cfg.kin.vehicle_radius_m)
        k = int(np.argmin(gap))
        ax2 = ax.twinx()
        ax2.plot(t, gap, color="tab:orange", lw=0.8)
        ax2.plot(t[k], gap[k], "v", color="tab:orange", ms=6)
        ax2.set_ylabel(f"min inter-vehicle gap (m); lowest {gap[k]:.2f} m at step {k}", color="tab:orange")
        ax2.set_ylim(0, max(10.0, float(np.percentile(gap, 90))))
        ax.legend(fontsize=7, loc="upper left")
    else:
        g = tr["gains"][:, 0]
        ax.plot(t, g[:, 0], label="k_att")
        ax.plot(t, g[:, 1] / 200.0, label="k_rep / 200")
        ax.plot(t, g[:, 2], label="θ (rad)")
        ax.set_title("field parameters")
        ax.legend(fontsize=7)
    ax.set_xlabel("step")
    for vv in range(v):
        kw = dict(lw=1.8, color="tab:red") if vv == leader else dict(lw=0.8)
        axes[1, 0].plot(t, cmd[:, vv, 0], **kw)
        axes[1, 1].plot(t, speed[:, vv], **kw, label=labels[vv])
    axes[1, 0].set_title("control acceleration a_c (m/s²)")
    axes[1, 0].set_xlabel("step")
    axes[1, 1].set_title("speed v (m/s)")
    axes[1, 1].set_xlabel("step")
    axes[1, 1].legend(fontsize=6)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return [str(out)]
