"""`uavbridge sitl` (uavbridge.cli.sitl): the parent watch that stops an orphaned SITL.
The SIGKILLed flight is in tests/e2e/test_orphan.py."""

from __future__ import annotations

import asyncio


def test_parent_watch_stops_once_reparented(monkeypatch):
    from uavbridge.cli import sitl as cli

    parents = iter([42, 42, 1])
    monkeypatch.setattr(cli.os, "getppid", lambda: next(parents))
    stopped = []
    asyncio.run(asyncio.wait_for(cli._watch_parent(42, lambda: stopped.append(True), period_s=0.01), 5))
    assert stopped == [True]
