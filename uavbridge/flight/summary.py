"""The flight's summary (``summary.json``, ``--json``) built from whatever the flight left
(complete results, agents cut short, nothing), and its human-readable lines."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import resource
import time
from typing import TextIO

from uavbridge.flight.logs import events_from_jsonl
from uavbridge.flight.metrics import flight_summary
from uavbridge.flight.state import Flight
from uavbridge.runtime.agents import AgentResult, FlightLog

log = logging.getLogger(__name__)


def cpu_s() -> float:
    """CPU seconds of this process and its waited-for children (the SITL, agent processes)."""
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def build_summary(flight: Flight, t0: float, cpu0: float, wall: float, error: str | None) -> dict:
    """The summary dict of ``flight`` (started at monotonic ``t0`` with ``cpu0`` CPU
    seconds; ``wall``: the deployment's flight time; ``error``: what ended it, if anything).
    Also writes a missing agent_<i>.json and the flight PNG (``plan.plot``)."""
    plan, intr = flight.plan, flight.intr
    mission, cfg, out_dir = plan.mission, plan.cfg, plan.out_dir
    results = dict(flight.results) or flight.fallback_results()
    for ac in flight.acs:
        if ac.uav_id not in results:
            results[ac.uav_id] = AgentResult(ac.uav_id, ac.role, "no_result", 0, FlightLog(), {}, {}, [], 0, False,
                                             None if intr.aborted else "agent never flew")
    summary, er = flight_summary(results, mission, cfg)
    n = mission.consensus.n_uav
    tlogs = {str(i): str(out_dir / f"vehicle_{i}.tlog") for i in range(1, n + 1)
             if (out_dir / f"vehicle_{i}.tlog").exists()}
    summary.update({"scenario": plan.sc.name, "controller": plan.controller_spec.name, "lockstep": plan.lockstep,
                    "speed": plan.speed, "kf": plan.use_kf, "inject_loss": plan.faults.loss,
                    "inject_delay_s": plan.faults.delay_s, "faults": dataclasses.asdict(plan.faults),
                    "bus_drops": dict(flight.bus_drops), "wall_s": time.monotonic() - t0, "flight_wall_s": wall,
                    "log_dir": str(out_dir), "tlogs": tlogs, "gcs_tlog": str(out_dir / "gcs.tlog"),
                    "jsonl": {str(i): str(out_dir / f"agent_{i}.jsonl") for i in range(1, n + 1)
                              if (out_dir / f"agent_{i}.jsonl").exists()},
                    "target": plan.target, "connect": list(plan.connect), "realtime_lag": flight.monitor.lag_report(), "deployment": plan.deployment, "stopped": flight.stop.is_set(), "aborted": intr.aborted,
                    "error": error, "signed": plan.signing_key is not None, "cpu_s": cpu_s() - cpu0,
                    "chaos": flight.chaos_records, "gcs_landing": flight.gcs_landing,
                    "log_write_errors": {k: w.errors for k, w in flight.writers.items() if w.errors},
                    "events": {str(i): events_from_jsonl(out_dir / f"agent_{i}.jsonl") for i in range(1, n + 1)}})
    if intr.aborted and summary["outcome"] in ("running", "no_result"):
        summary["outcome"] = "aborted"
    summary["cpu_fraction_of_one_core"] = summary["cpu_s"] / max(summary["wall_s"], 1e-9)
    for i, r in results.items():
        if not (out_dir / f"agent_{i}.json").exists():
            with contextlib.suppress(OSError):
                (out_dir / f"agent_{i}.json").write_text(json.dumps(r.to_json()))
    if er.trace is not None and er.trace.pos and plan.plot is not None and not intr.aborted:
        try:
            # imported here: matplotlib is only loaded by a flight that draws (agent processes never)
            from uavbridge.plotting import plot_flight

            summary["plots"] = plot_flight(plan.sc, er, cfg, plan.plot,
                                           title=f"{plan.sc.name} (SITL, {plan.controller_spec.name})")
        except Exception as exc:  # a plot must never cost the summary
            log.error("plot failed: %s", exc)
    return summary


def minimal_summary(flight: Flight, error: str) -> dict:
    """What is left to say when building the summary itself failed."""
    return {"outcome": "unknown", "steps": 0, "error": error, "stopped": flight.stop.is_set(),
            "aborted": flight.intr.aborted, "log_dir": str(flight.plan.out_dir), "chaos": flight.chaos_records,
            "landed": {}, "errors": {}}


def succeeded(s: dict) -> bool:
    """The leader reached the goal, every vehicle landed, no agent or flight error."""
    return s["outcome"] == "success" and all(s["landed"].values()) and not s["errors"] and not s.get("error")


def print_summary(s: dict, f: TextIO) -> None:
    """The summary's lines (a minimal summary: one line)."""
    if "wall_s" not in s:
        f.write(f"flight: {s['outcome']}: {s.get('error')}; logs in {s['log_dir']}\n")
        f.flush()
        return

    def num(x, unit="m"):
        return "-" if x is None else f"{x:.1f} {unit}"

    head = "ABORTED " if s.get("aborted") else ""
    f.write(f"flight: {head}{s['outcome']} after {s['steps']} steps ({s['sim_time_s']:.1f} s simulated, "
            f"{s['wall_s']:.1f} s wall), controller {s['controller']}\n"
            f"  min clearance {num(s['min_clearance_m'])}, max RMSE {num(s['max_rmse_m'])}, "
            f"final RMSE {num(s['final_rmse_m'])}, inter-vehicle collisions {s['inter_vehicle_collisions']}, "
            f"follower obstacle collisions {s['follower_obstacle_collisions']}\n"
            + (f"  swarm {'success' if s['swarm_success'] else 'FAILED'}: after {s['settle_steps']} settling steps "
               f"the farthest follower {num(s['slot_error_m'])} from its slot, RMSE at arrival "
               f"{num(s.get('rmse_arrival_m'))} / settled {num(s.get('rmse_settled_m'))}, min inter-vehicle gap "
               f"{num(s.get('min_inter_vehicle_gap_m'))}\n" if s.get("settle_steps") is not None else "")
            + f"  landed {sum(s['landed'].values())}/{len(s['landed'])}; logs in {s['log_dir']}\n")
    for c in s.get("chaos", []):
        f.write(f"  chaos {c['spec']} at step {c['at_step']}: {c['detail']}\n")
    for i, st in (s.get("gcs_landing") or {}).items():
        f.write(f"  uav {i}: landed from the GCS port: {st}\n")
    for i, e in s["errors"].items():
        f.write(f"  uav {i}: {e}\n")
    if s.get("error"):
        f.write(f"  flight error: {s['error']}\n")
    f.flush()
