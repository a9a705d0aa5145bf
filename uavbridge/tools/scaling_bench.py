"""`uavbridge bench runtime --vehicles 6,12,24,48`: how the swarm's cost grows with its size.

Per size N, four flights of ``several`` by a wedge of N (what ``uavbridge fly --sitl
--vehicles N`` flies: the SITL process, the agents in one process, UDP MAVLink, Zenoh),
each measured over one ``--seconds`` window by :mod:`uavbridge.tools.swarm_probe`:

* lockstep (the power-on protocol): world steps/s, and the CPU of SITL + agents per
  world step (ms; it does not depend on how busy the machine is, steps/s does);
* real time (``--speed 1``, 10 steps/s): the CPU share of the whole swarm (SITL +
  agents, /proc, % of one core) and the agents' tick latency (telemetry in -> setpoint
  out) p50 / p99;

once for this tree and once for the baseline (``--baseline-rev``, default the commit the
performance work started from; several revisions, comma-separated, are each measured), checked out in a temporary ``git worktree`` and run with
the same interpreter and the same probe (copied out of this tree, so the baseline needs
nothing new), the two interleaved size by size in the same run. The windows open at the
first controlled step (or after a bounded warm-up) and the flights are cut off after
them (no landing), so a 48-vehicle size takes about a minute per flight.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from tqdm import tqdm

from uavbridge.errors import UserError

ROOT = Path(__file__).resolve().parents[2]  # this tree (the directory holding uavbridge/)
PROBE = Path(__file__).resolve().with_name("swarm_probe.py")
MODES = ("lockstep", "realtime")
#: the first controlled step must come within this (a 48-vehicle baseline takes ~15-30 s on a busy machine; past it the window opens anyway)
WARMUP_MAX_S = 60.0


def parse_sizes(text: str) -> list[int]:
    """``6,12,24,48`` -> [6, 12, 24, 48]; a bad list is a one-line UserError."""
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"--vehicles {text!r}: a comma-separated list of integers, e.g. 6,12,24,48") from None
    if not sizes or any(not 2 <= n <= 250 for n in sizes):
        raise UserError(f"--vehicles {text!r}: every size in 2..250")
    return sizes


def _git(*args: str) -> str:
    try:
        p = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise UserError(f"git {' '.join(args)}: {exc}") from None
    if p.returncode != 0:
        line = (p.stderr.strip().splitlines() or ["failed"])[-1]
        raise UserError(f"git {' '.join(args)}: {line}")
    return p.stdout.strip()


def baseline_tree(rev: str, parent: Path, name: str = "baseline") -> tuple[Path, str]:
    """A detached worktree of ``rev`` under ``parent``; (its path, the full commit)."""
    commit = _git("rev-parse", "--verify", f"{rev}^{{commit}}")
    path = parent / name
    _git("worktree", "add", "--detach", str(path), commit)
    return path, commit


def baseline_names(revs: str) -> list[tuple[str, str]]:
    """``--baseline-rev`` -> [(tree name in the table, revision)]: one revision is
    "baseline", several (comma-separated) are named by the revision as written."""
    out = [r.strip() for r in revs.split(",") if r.strip()]
    if not out or len(set(out)) != len(out):
        raise UserError(f"--baseline-rev {revs!r}: one revision, or several different ones separated by commas")
    return [("baseline", out[0])] if len(out) == 1 else [(r, r) for r in out]


def probe(tree: Path, probe_file: Path, n: int, mode: str, seconds: float) -> dict:
    """One measured flight of ``tree``'s code (its ``uavbridge`` and ``sim_sitl``)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, str(probe_file), "--vehicles", str(n), "--mode", mode, "--seconds", str(seconds),
           "--warmup-max", str(WARMUP_MAX_S)]
    try:
        p = subprocess.run(cmd, cwd=str(tree), env=env, capture_output=True, text=True,
                           timeout=WARMUP_MAX_S + seconds + 120)
    except subprocess.TimeoutExpired:
        return {"error": "timed out"}
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        tail = (p.stderr.strip().splitlines() or [f"exit {p.returncode}, no output"])[-1]
        return {"error": tail}
    return json.loads(lines[-1])


def _num(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def table(rows: list[dict], trees: list[str]) -> list[str]:
    """The printed table: one line per (size, tree)."""
    out = [f"{'N':>3} {'code':<9} {'lockstep steps/s':>16} {'CPU ms/step':>11} {'RT steps/s':>10} "
           f"{'RT CPU ms/step':>14} {'real-time CPU %':>15} {'tick p50 ms':>11} {'tick p99 ms':>11}"]
    for r in rows:
        for t in trees:
            ls, rt = r[t]["lockstep"], r[t]["realtime"]
            a = (f"{_num(ls.get('steps_per_s'), '16.1f')} {_num(ls.get('cpu_ms_per_step'), '11.1f')}"
                 if "error" not in ls else f"{'error':>16} {'':>11}")
            b = (f"{_num(rt.get('steps_per_s'), '10.1f')} {_num(rt.get('cpu_ms_per_step'), '14.1f')} "
                 f"{_num(rt.get('cpu_pct_one_core'), '15.1f')} {_num(rt.get('tick_p50_ms'), '11.2f')} "
                 f"{_num(rt.get('tick_p99_ms'), '11.2f')}" if "error" not in rt else f"{'error':>10}")
            errs = "; ".join(f"{m}: {x['error']}" for m, x in (("lockstep", ls), ("real time", rt)) if "error" in x)
            out.append(f"{r['vehicles']:>3} {t:<9} {a} {b}" + (f"  ({errs})" if errs else ""))
    return out


def run_scaling(args: argparse.Namespace) -> int:
    sizes = parse_sizes(args.vehicles)
    if not args.seconds > 0:
        raise UserError("--seconds must be > 0")
    if not Path("/proc/self/stat").exists():
        raise UserError("the CPU figures need /proc (Linux)")
    # SIGTERM (a `timeout`, a CI limit) unwinds like Ctrl-C: the baseline worktree is removed
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    bases = [] if args.no_baseline else baseline_names(args.baseline_rev)
    work = Path(tempfile.mkdtemp(prefix="uavbridge-scaling-"))
    probe_file = work / "swarm_probe.py"
    shutil.copyfile(PROBE, probe_file)  # the baseline tree has no probe of its own
    trees = {"this": ROOT}
    commits: dict[str, str] = {}
    try:
        for i, (name, rev) in enumerate(bases):
            trees[name], commits[name] = baseline_tree(rev, work, f"baseline{i}")
        order = [name for name, _rev in bases] + ["this"]
        said = ", ".join(f"{n} = {c}" for n, c in commits.items()) if len(commits) > 1 else \
            f"baseline = {commits.get('baseline', 'none')}"
        print(f"uavbridge bench runtime --vehicles {args.vehicles} --seconds {args.seconds:g}: `several`, wedge of "
              f"N, apf-escape; {said}")
        print("lockstep: world steps/s and CPU (SITL + agents) per world step; real time (--speed 1, RT): steps/s "
              "(10 = real time kept), CPU per step, CPU of SITL + agents (% of one core), the agents' tick latency")
        print(table([], order)[0], flush=True)
        rows = []
        bar = tqdm(total=len(sizes) * len(order) * len(MODES), desc="bench runtime --vehicles", file=sys.stderr,
                   leave=False)
        for n in sizes:
            row: dict = {"vehicles": n}
            for t in order:
                row[t] = {}
                for mode in MODES:
                    bar.set_postfix_str(f"N={n} {t} {mode}")
                    row[t][mode] = probe(trees[t], probe_file, n, mode, args.seconds)
                    bar.update(1)
            rows.append(row)
            bar.clear()
            print("\n".join(table([row], order)[1:]), flush=True)  # each size as soon as it is measured
        bar.close()
    finally:
        for name in commits:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(trees[name])],
                           capture_output=True, timeout=120)
        shutil.rmtree(work, ignore_errors=True)
    if args.json:
        print(json.dumps({"baseline_commit": commits.get("baseline", next(iter(commits.values()), None)),
                          "baseline_commits": commits, "seconds": args.seconds, "rows": rows}, sort_keys=True))
    return 0
