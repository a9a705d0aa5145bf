"""Recovering a flight's record from the crash-safe logs: an agent's per-step log and
its lifecycle events from its ``agent_<i>.jsonl`` (every run of it: a killed and
restarted agent appends)."""

from __future__ import annotations

from pathlib import Path

from uavbridge.runtime.agents import FlightLog
from uavbridge.runtime.tlog import read_jsonl


def log_from_jsonl(path: Path) -> tuple[FlightLog, int]:
    """An agent's per-step log rebuilt from its agent_<i>.jsonl (every run of it, by
    stamp), and its last step."""
    rows, _bad = read_jsonl(path)
    by_stamp = {}
    for r in rows:
        if r.get("type") == "step" and isinstance(r.get("stamp_ms"), int):
            by_stamp[r["stamp_ms"]] = r
    steps = [by_stamp[k] for k in sorted(by_stamp)]
    last = int(steps[-1].get("step") or 0) if steps else 0
    try:
        return FlightLog.from_json({"stamp_ms": [r["stamp_ms"] for r in steps], "pos_m": [r["pos_m"] for r in steps],
                                    "heading_rad": [r["heading_rad"] for r in steps],
                                    "speed_m_s": [r["speed_m_s"] for r in steps], "cmd": [r["cmd"] for r in steps],
                                    "gains": [r["gains"] for r in steps],
                                    "clearance_m": [r["clearance_m"] for r in steps]}), last
    except (KeyError, TypeError, ValueError):
        return FlightLog(), 0


def events_from_jsonl(path: Path) -> list[list]:
    """[stamp_ms, event, detail] of every lifecycle event in an agent_<i>.jsonl."""
    rows, _bad = read_jsonl(path)
    return [[r.get("stamp_ms"), r.get("event"), r.get("detail", "")] for r in rows if r.get("type") == "event"]
