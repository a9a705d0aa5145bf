"""Opt-in pytest plugin (``-p suite_timing``): where the suite's wall time goes, per xdist worker.

Each test's wall time and CPU time (its process's user + system time and that of the
children it waited for: the `uavbridge fly` / SITL subprocesses) travel to the controller
in the report's ``user_properties``; the terminal summary prints, per worker, its busy
wall time, its CPU time and when it ran out of work, and the tests that used the least of
their wall time on a CPU (real-time flights, the soak: a worker held by one of them idles).
With ``-n 2`` on a 2-core machine the suite's wall time is bounded by the busiest worker.
``SUITE_TIMING_OUT=file.jsonl`` also writes one row per test."""

from __future__ import annotations

import json
import os
import time

import pytest

_KEY = "suite_timing"
_start = pytest.StashKey[tuple]()
_rows: list[dict] = []


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    item.stash[_start] = (time.time(), os.times())
    yield


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    if rep.when == "teardown" and _start in item.stash:
        t0, c0 = item.stash[_start]
        c1 = os.times()
        rep.user_properties.append((_KEY, {"t0": t0, "t1": time.time(), "cpu": sum(c1[:4]) - sum(c0[:4]),
                                           "worker": os.environ.get("PYTEST_XDIST_WORKER", "main")}))


def pytest_runtest_logreport(report):
    for k, v in getattr(report, "user_properties", ()):
        if k == _KEY:
            _rows.append({"id": report.nodeid, **v})


def pytest_terminal_summary(terminalreporter):
    if not _rows:
        return
    tr = terminalreporter
    t0 = min(r["t0"] for r in _rows)
    tr.write_sep("=", "suite timing (per worker: busy wall, CPU, out of work at)")
    for w in sorted({r["worker"] for r in _rows}):
        rs = [r for r in _rows if r["worker"] == w]
        tr.write_line(f"{w}: {len(rs)} tests, busy {sum(r['t1'] - r['t0'] for r in rs):.0f} s, "
                      f"CPU {sum(r['cpu'] for r in rs):.0f} s, last test ended at {max(r['t1'] for r in rs) - t0:.0f} s")
    wall_bound = sorted(_rows, key=lambda r: (r["t1"] - r["t0"]) - r["cpu"], reverse=True)[:10]
    tr.write_line("wall time not spent on a CPU (wall - CPU), largest:")
    for r in wall_bound:
        tr.write_line(f"  {r['t1'] - r['t0'] - r['cpu']:7.1f} s  (wall {r['t1'] - r['t0']:.1f}, CPU {r['cpu']:.1f})  "
                      f"{r['worker']}  {r['id']}")
    out = os.environ.get("SUITE_TIMING_OUT")
    if out:
        with open(out, "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in _rows)
