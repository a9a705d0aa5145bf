"""`uavbridge bench faults`: the fault matrix of issue 7, one full flight per row.

Each row flies a built-in scenario through the flight library (:func:`uavbridge.flight.fly`:
the SITL process, UDP MAVLink, Zenoh, the agents, as ``uavbridge fly``) with one fault,
and is judged against the issue's expectations:

* every row ends in a defined state: every agent has a known outcome (arrived, holding
  then landed, crashed, rebooted, ...), no unexpected error, every vehicle on the ground;
* no inter-vehicle collision in any row up to 30 % loss / 300 ms delay (the 50 % row is
  reported, not judged on it);
* no follower flew a step on a stale leader state (each follower's per-step log: either
  a zero-velocity hold or a leader state no older than ``stale_ms``);
* the leader still reaches the goal, except at 50 % loss and when the leader is killed;
* row-specific: the killed follower rejoins; the followers detect a killed leader, hold
  and land ("leader_lost"); the silenced vehicle's failsafe holds and the agent re-engages
  offboard; a rebooted vehicle / a vehicle collision is reported as an outcome.

Every row flies in lockstep (deterministic), the 2 s link silence too: the SITL
silences the vehicle's API link for 20 steps of the vehicle clock (``realtime`` rows, a
wall-clock fault, would fly in real time at ``--speed``, 4 by default). The table goes to stdout (``--markdown``/``--json`` to files),
progress to stderr.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from dataclasses import replace, dataclass, field
from pathlib import Path
from typing import Callable

from tqdm import tqdm

from uavbridge.cli import args as A
from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.flight import ControllerSpec, FlightPlan, fly, plan_flight
from uavbridge.runtime.faults import FaultConfig
from uavbridge.leader import LeaderController
from uavbridge.models.metrics import SUCCESS
from uavbridge.scenario import generate
from uavbridge.sim import run_episodes

log = logging.getLogger(__name__)

STALE_MS = 1000  # AgentConfig.stale_ms (the default every flight uses)
#: the outcomes an agent may end with (anything else, or an error, is not a defined state)
DEFINED_OUTCOMES = ("success", "collision", "out_of_bounds", "timeout", "leader_done", "leader_failed",
                    "leader_lost", "vehicle_crashed", "vehicle_rebooted", "stopped")
DEFINED_PREFIXES = ("left_offboard:", "failsafe:")
#: the collision row's candidates: a generated set (kind, count, seed); the row flies the
#: first scenario in which the offline simulator (which predicts the flight) has the leader
#: arrive and a follower hit an obstacle on the way (dynamic-0-0012 with the default
#: formation law; with the leader pacing on, none of these: validation-0-0067 has one; with
#: the followers' mover escape (session 11) none of these even without the filter, so the
#: row flies without it too: validation-0-0030)
COLLISION_SCENARIO = ("validation", 40, 0)


@dataclass(frozen=True)
class Row:
    """One fault of the matrix."""

    name: str
    fault: str  # what is injected, for the table
    faults: FaultConfig = FaultConfig()  # Zenoh sample faults (every agent)
    processes: bool = False  # one agent per process (kill/restart need it)
    chaos: str | None = None  # the --chaos drill (``{leader}``: the leader's id)
    realtime: bool = False  # wall-clock fault: fly at --speed, not lockstep
    #: the issue requires no inter-vehicle collision in this row
    no_collision: bool = True
    expect: str = "defined"  # row-specific check, see _checks
    #: the fault must not stop the leader reaching the goal (the swarm keeps flying)
    arrive: bool = True


ROWS: tuple[Row, ...] = (
    Row("none", "no fault (baseline)"),
    Row("loss10", "Zenoh sample loss 10 %", FaultConfig(loss=0.1)),
    Row("loss30", "Zenoh sample loss 30 %", FaultConfig(loss=0.3)),
    Row("loss50", "Zenoh sample loss 50 %", FaultConfig(loss=0.5), no_collision=False, arrive=False),
    Row("delay100", "Zenoh delay 100 ms", FaultConfig(delay_s=0.1)),
    Row("delay300", "Zenoh delay 300 ms", FaultConfig(delay_s=0.3)),
    Row("jitter", "Zenoh jitter 0-300 ms", FaultConfig(jitter_s=0.3)),
    Row("reorder", "Zenoh reordering 20 %", FaultConfig(reorder=0.2)),
    Row("duplicate", "Zenoh duplication 20 %", FaultConfig(duplicate=0.2)),
    Row("follower_kill", "follower 3 killed @60, restarted @110", processes=True, chaos="kill:3@60,restart:3@110",
        expect="rejoin"),
    Row("leader_kill", "leader killed @80", processes=True, chaos="kill:{leader}@80", expect="leader_lost",
        arrive=False),
    Row("silence", "MAVLink link of 2 silent 2 s @60", chaos="silence:2@60:2.0", expect="failsafe_recovered"),
    Row("reboot", "vehicle 4 rebooted @60", chaos="reboot:4@60", expect="rebooted"),
    Row("collision", "a follower hits an obstacle", expect="crashed"),
)
ROW_NAMES = tuple(r.name for r in ROWS)


@dataclass
class RowResult:
    row: Row
    outcome: str
    end_states: dict[str, str]
    max_rmse_m: float | None
    min_clearance_m: float | None
    collisions: int
    stale_steps: int  # follower steps flown (not held) on a leader state older than stale_ms
    holds: int  # follower steps held for want of a usable leader state
    checks: list[tuple[str, bool, str]] = field(default_factory=list)
    wall_s: float = 0.0
    log_dir: str = ""
    events: dict[str, list] = field(default_factory=dict)
    #: the swarm's verdict (issue 12: the leader arrived, every follower it heard in its slot
    #: after the settling, no contact) and the settled RMSE; None: the leader did not arrive
    swarm_success: bool | None = None
    rmse_settled_m: float | None = None

    @property
    def passed(self) -> bool:
        return all(ok for _, ok, _ in self.checks)

    def to_json(self) -> dict:
        return {"row": self.row.name, "fault": self.row.fault, "outcome": self.outcome, "end_states": self.end_states,
                "max_rmse_m": self.max_rmse_m, "min_clearance_m": self.min_clearance_m,
                "inter_vehicle_collisions": self.collisions, "stale_steps": self.stale_steps, "holds": self.holds,
                "checks": [{"check": c, "ok": ok, "detail": d} for c, ok, d in self.checks],
                "passed": self.passed, "wall_s": self.wall_s, "log_dir": self.log_dir, "events": self.events,
                "swarm_success": self.swarm_success, "rmse_settled_m": self.rmse_settled_m}


# ---------------------------------------------------------------------------- flying a row
def collision_scenario(out_dir: Path, controller: LeaderController, cfg: Config) -> Path:
    """The first candidate in which, flown offline with ``controller``, the leader arrives
    and a follower hits an obstacle before it does. A fixed index went stale whenever the
    formation law changed."""
    kind, count, seed = COLLISION_SCENARIO
    scs = generate(kind, count, seed, formation=True)
    res = run_episodes(scs, controller, cfg, formation=True, settle_steps=0)  # a flight ends with the leader's
    hits = [i for i in range(len(scs)) if res.outcome[i] == SUCCESS and res.follower_collisions[i] > 0]
    if not hits:
        raise RuntimeError(f"no {kind} scenario (count {count}, seed {seed}) has a follower hit an obstacle")
    sc = scs[hits[0]]
    path = out_dir / f"{sc.name}.json"
    path.write_text(json.dumps(sc.to_json()))
    return path


def row_plan(row: Row, out_dir: Path, scenario: str, speed: float, controller: str | None = None) -> FlightPlan:
    """The flight of one row (``{leader}`` in a row's drill: the leader's id); its logs in
    OUT_DIR/flight. ``controller`` None: the flight's default."""
    cfg = Config()
    name = controller or A.default_controller()
    ctl = A.make_onboard_controller(name, None, None, None, cfg)
    if row.name == "collision":
        # the drill needs a follower that does hit an obstacle: the safety filter and the
        # followers' mover escape (both on by default) keep followers off them, so this row
        # flies (and predicts) without either
        cfg = replace(cfg, safety=replace(cfg.safety, enabled=False),
                      consensus=replace(cfg.consensus, mover_escape=False))
        scenario = str(collision_scenario(out_dir, ctl, cfg))
        ctl.reset(1)
    sc = A.load_one_scenario(scenario)
    leader = sc.consensus(cfg.consensus).leader_id
    chaos = row.chaos.replace("{leader}", str(leader)) if row.chaos else None
    return plan_flight(sc, ctl, ControllerSpec(name), cfg=cfg, faults=row.faults, processes=row.processes,
                       chaos=chaos, speed=float(speed) if row.realtime else None, log_dir=out_dir / "flight",
                       status=False, plot=False)


def fly_row(plan: FlightPlan, timeout_s: float) -> dict:
    """One flight; past ``timeout_s`` it is interrupted (SIGINT: the swarm lands) and the
    row reads as hung."""
    timer = None
    if threading.current_thread() is threading.main_thread():
        timer = threading.Timer(timeout_s, lambda: os.kill(os.getpid(), signal.SIGINT))
        timer.daemon = True
        timer.start()
    try:
        return fly(plan)
    finally:
        if timer is not None:
            timer.cancel()


def agent_results(log_dir: Path, n: int) -> dict[int, dict]:
    """agent_<i>.json of a flight (the AgentResult JSON), those that exist."""
    out = {}
    for i in range(1, n + 1):
        p = log_dir / f"agent_{i}.json"
        try:
            out[i] = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
    return out


# ---------------------------------------------------------------------------- judging
def defined(outcome: str) -> bool:
    return outcome in DEFINED_OUTCOMES or outcome.startswith(DEFINED_PREFIXES)


def stale_flown(agent: dict, stale_ms: int = STALE_MS) -> tuple[int, int]:
    """(steps flown on a leader state older than stale_ms or none, steps held) of one
    follower's per-step log."""
    lg = agent.get("log", {})
    ages = lg.get("leader_age_ms") or []
    holds = lg.get("holding") or []
    flown = sum(1 for a, h in zip(ages, holds) if not h and (a is None or a > stale_ms))
    return flown, sum(1 for h in holds if h)


def crash_pairs(events: dict[str, list]) -> set[frozenset]:
    """Vehicle pairs whose collision the vehicles reported ("Collision with vehicle J")."""
    pairs = set()
    for uav, evs in events.items():
        for ev in evs:
            if len(ev) >= 3 and ev[1] == "vehicle_crashed" and "with vehicle " in str(ev[2]):
                other = str(ev[2]).split("with vehicle ", 1)[1].split(":")[0].strip()
                if other.isdigit():
                    pairs.add(frozenset((int(uav), int(other))))
    return pairs


def events_of(summary: dict, agents: dict[int, dict]) -> dict[str, list]:
    ev = {str(k): list(v) for k, v in (summary.get("events") or {}).items()}
    for i, a in agents.items():  # the agents' own record (older summaries had no events)
        if not ev.get(str(i)):
            ev[str(i)] = list(a.get("events", []))
    return ev


def judge(row: Row, summary: dict, agents: dict[int, dict], leader_id: int, n: int) -> RowResult:
    outcomes = {str(i): str(summary.get("outcomes", {}).get(str(i), agents.get(i, {}).get("outcome", "no_result")))
                for i in range(1, n + 1)}
    gcs = summary.get("gcs_landing") or {}
    landed = {str(i): bool(summary.get("landed", {}).get(str(i))) or gcs.get(str(i)) == "landed"
              for i in range(1, n + 1)}
    events = events_of(summary, agents)
    pairs = crash_pairs(events)
    collisions = max(int(summary.get("inter_vehicle_collisions") or 0), len(pairs))
    stale = holds = 0
    for i, a in agents.items():
        if i != leader_id:
            f, h = stale_flown(a)
            stale += f
            holds += h
    end = {i: f"{o}, {'on ground' if landed[i] else 'AIRBORNE'}" for i, o in outcomes.items()}
    lead = outcomes[str(leader_id)]
    followers = [o for i, o in outcomes.items() if int(i) != leader_id]
    if lead == "success":
        outcome = "arrived"
    elif followers and all(o == "leader_lost" for o in followers):
        outcome = "holding -> landed (leader lost)"
    else:
        outcome = lead
    res = RowResult(row, outcome, end, summary.get("max_rmse_m"), summary.get("min_clearance_m"), collisions,
                    stale, holds, events=events, log_dir=str(summary.get("log_dir", "")))
    if summary.get("settle_steps") is not None:
        res.swarm_success, res.rmse_settled_m = bool(summary.get("swarm_success")), summary.get("rmse_settled_m")
    res.checks = _checks(row, summary, outcomes, landed, events, res, leader_id)
    return res


def _expected_error(row: Row, uav: str, err: str) -> bool:
    """Errors a drill causes on purpose (the killed agent's process)."""
    return row.name in ("follower_kill", "leader_kill") and "SIGKILL" in err


def _checks(row: Row, summary: dict, outcomes: dict[str, str], landed: dict[str, bool], events: dict[str, list],
            res: RowResult, leader_id: int) -> list[tuple[str, bool, str]]:
    c: list[tuple[str, bool, str]] = []
    bad = {i: o for i, o in outcomes.items() if not defined(o)}
    killed_leader = row.name == "leader_kill"
    if killed_leader:
        bad.pop(str(leader_id), None)  # its process was killed: no outcome of its own
    errors = {i: e for i, e in (summary.get("errors") or {}).items() if e and not _expected_error(row, i, str(e))}
    c.append(("defined end state", not bad and not errors and not summary.get("stopped"),
              f"undefined {bad}" if bad else (f"errors {errors}" if errors else
                                              ("interrupted (hung)" if summary.get("stopped") else "ok"))))
    air = [i for i, v in landed.items() if not v]
    c.append(("every vehicle on the ground", not air, f"airborne {air}" if air else "ok"))
    if row.no_collision:
        c.append(("no inter-vehicle collision", res.collisions == 0, f"{res.collisions}"))
    c.append(("no follower flew on a stale leader state", res.stale_steps == 0,
              f"{res.stale_steps} steps" + (f" ({res.holds} held)" if res.holds else "")))
    names = {i: [e[1] for e in ev] for i, ev in events.items()}
    if row.arrive:
        c.append(("arrived", res.outcome == "arrived", res.outcome))
    if row.expect == "rejoin":
        c.append(("killed follower rejoined", "rejoined" in names.get("3", []), str(names.get("3", []))[:80]))
    elif row.expect == "leader_lost":
        fol = [i for i in outcomes if int(i) != leader_id]
        ok = all(outcomes[i] == "leader_lost" and "leader_stale" in names.get(i, []) for i in fol)
        c.append(("followers detected it, held, landed", ok, str({i: outcomes[i] for i in fol})))
    elif row.expect == "failsafe_recovered":
        ev2 = names.get("2", [])
        ok = "link_back" in ev2 and ("failsafe" not in ev2 or "failsafe_recovered" in ev2)
        c.append(("silenced link back, failsafe re-engaged", ok and "failsafe_recovered" in ev2, str(ev2)[:80]))
    elif row.expect == "rebooted":
        c.append(("reboot reported", outcomes.get("4") == "vehicle_rebooted" and "vehicle_rebooted" in names.get("4", []),
                  outcomes.get("4", "")))
    elif row.expect == "crashed":
        crashed = [i for i, o in outcomes.items() if o == "vehicle_crashed" and "vehicle_crashed" in names.get(i, [])]
        c.append(("collision reported", bool(crashed), f"crashed {crashed}"))
    return c


# ---------------------------------------------------------------------------- the matrix
def run_rows(rows: list[Row], out_dir: Path, scenario: str = "several", speed: float = 4.0,
             controller: str | None = None, timeout_s: float = 300.0,
             progress: Callable[[str], None] | None = None) -> list[RowResult]:
    results = []
    for row in rows:
        d = out_dir / row.name
        d.mkdir(parents=True, exist_ok=True)
        if progress is not None:
            progress(row.name)
        t0 = time.monotonic()
        plan = row_plan(row, d, scenario, speed, controller)
        summary = fly_row(plan, timeout_s)
        cc = plan.mission.consensus
        res = judge(row, summary, agent_results(Path(summary["log_dir"]), cc.n_uav), cc.leader_id, cc.n_uav)
        res.wall_s = time.monotonic() - t0
        res.log_dir = summary["log_dir"]
        results.append(res)
        log.info("fault row %s: %s (%s)", row.name, res.outcome, "pass" if res.passed else "FAIL")
    return results


def _num(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isinf(x)) else f"{x:.1f}"


def _ends(res: RowResult) -> str:
    by: dict[str, list[str]] = {}
    for i, s in sorted(res.end_states.items(), key=lambda kv: int(kv[0])):
        by.setdefault(s, []).append(i)
    return "; ".join(f"{','.join(ids)}: {s}" for s, ids in by.items())


def _swarm(r: RowResult) -> str:
    if r.swarm_success is None:
        return "-"
    return f"{'success' if r.swarm_success else 'failed'} ({_num(r.rmse_settled_m)})"


def table(results: list[RowResult], markdown: bool = True) -> str:
    head = ["row", "fault", "outcome", "end states (uav: outcome, where)", "max RMSE m", "min clearance m",
            "inter-vehicle collisions", "swarm (settled RMSE m)", "stale steps flown (held)", "verdict"]
    rows = []
    for r in results:
        failed = [c for c, ok, d in r.checks if not ok]
        rows.append([r.row.name, r.row.fault, r.outcome, _ends(r), _num(r.max_rmse_m), _num(r.min_clearance_m),
                     str(r.collisions), _swarm(r), f"{r.stale_steps} ({r.holds})",
                     "pass" if r.passed else "FAIL: " + "; ".join(failed)])
    if markdown:
        lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
        lines += ["| " + " | ".join(x.replace("|", "/") for x in row) + " |" for row in rows]
        return "\n".join(lines)
    widths = [max(len(h), *(len(row[k]) for row in rows)) for k, h in enumerate(head)] if rows else [len(h) for h in head]
    fmt = "  ".join(f"{{:{w}}}" for w in widths)
    return "\n".join([fmt.format(*head)] + [fmt.format(*row) for row in rows])


def parse_rows(spec: str | None) -> list[Row]:
    if not spec:
        return list(ROWS)
    names = [s.strip() for s in spec.split(",") if s.strip()]
    unknown = [s for s in names if s not in ROW_NAMES]
    if unknown or not names:
        raise UserError(f"--rows {spec!r}: unknown row(s) {unknown} (rows: {', '.join(ROW_NAMES)})")
    return [r for r in ROWS if r.name in names]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rows", default=None, metavar="A,B", help=f"rows to fly (default all: {','.join(ROW_NAMES)})")
    p.add_argument("--scenario", default="several", help="built-in scenario of every row but 'collision' (default several)")
    p.add_argument("--speed", type=float, default=4.0, help="real-time speed of wall-clock rows (default 4)")
    p.add_argument("--controller", "-c", default=None, choices=A.CONTROLLERS,
                   help="leader controller (default: the flight's default, the shipped TD3-APF policy)")
    p.add_argument("--log", metavar="DIR", default=None, help="flight logs (default flight-logs/faults-<UTC time>)")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--markdown", metavar="FILE", help="write the table as Markdown")
    p.add_argument("--timeout", type=float, default=300.0, help="longest wall time of one row, s (then: hung)")


def run(args: argparse.Namespace) -> int:
    rows = parse_rows(args.rows)
    if not (math.isfinite(args.speed) and 0.5 <= args.speed <= 20):
        raise UserError("--speed must be in [0.5, 20]")
    if not (math.isfinite(args.timeout) and args.timeout > 0):
        raise UserError("--timeout must be > 0")
    out = Path(args.log) if args.log else Path("flight-logs") / time.strftime("faults-%Y%m%dT%H%M%SZ", time.gmtime())
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--log {out}: {exc.strerror}") from None
    bar = tqdm(total=len(rows), desc="fault matrix", file=sys.stderr, unit="row")

    def progress(name: str) -> None:
        bar.set_postfix_str(name)

    results = []
    t0 = time.monotonic()
    for row in rows:  # one at a time so the bar advances per row
        results += run_rows([row], out, args.scenario, args.speed, args.controller, args.timeout, progress)
        bar.update(1)
    bar.close()
    md = table(results, markdown=True)
    print(table(results, markdown=False))
    n_pass = sum(r.passed for r in results)
    print(f"{n_pass}/{len(results)} rows pass; {time.monotonic() - t0:.0f} s; logs in {out}")
    if args.markdown:
        Path(args.markdown).write_text(md + "\n")
    if args.json:
        Path(args.json).write_text(json.dumps([r.to_json() for r in results], indent=1))
    return 0 if n_pass == len(results) else 1
