"""The flight's SITL child (uavbridge.flight.sitl.sitl_process): entering returns once the
SITL is up (its ports file written), however slow its start, so the agents' own HEARTBEAT
waits never run out while the SITL is still importing on a loaded machine; a SITL that
exits before it is up is an error that names its log."""

from __future__ import annotations

import sys

import pytest

from uavbridge.flight.sitl import sitl_process

pytestmark = pytest.mark.timeout(60)


def _fake_sitl(ready, gate) -> list[str]:
    """A stand-in SITL that writes ``ready`` only once the test creates ``gate`` (a slow
    start the test controls), then stays up."""
    code = ("import os, sys, time\n"
            "ready, gate = sys.argv[1:3]\n"
            "while not os.path.exists(gate): time.sleep(0.01)\n"
            "open(ready, 'w').write('{}')\n"
            "time.sleep(60)\n")
    return [sys.executable, "-c", code, str(ready), str(gate)]


async def test_entering_waits_until_the_sitl_is_up(tmp_path):
    import asyncio

    ready, gate = tmp_path / "sitl_ports.json", tmp_path / "gate"
    ready.write_text("{}")  # a previous flight's, in the same folder: not taken for this one
    entered = asyncio.Event()

    async def fly():
        async with sitl_process(_fake_sitl(ready, gate), tmp_path / "sitl.log", ready_file=ready) as proc:
            entered.set()
            assert ready.exists() and proc.returncode is None

    task = asyncio.create_task(fly())
    for _ in range(20):  # the SITL is not up: the flight does not go on
        await asyncio.sleep(0.05)
        assert not entered.is_set() and not ready.exists()
    gate.touch()
    await asyncio.wait_for(task, 30)
    assert entered.is_set()


async def test_a_sitl_that_exits_before_it_is_up_is_an_error(tmp_path):
    ready = tmp_path / "sitl_ports.json"
    with pytest.raises(RuntimeError, match=r"exited \(status 3\) before it was up; see .*sitl.log"):
        async with sitl_process([sys.executable, "-c", "raise SystemExit(3)"], tmp_path / "sitl.log",
                                ready_file=ready):
            pass
