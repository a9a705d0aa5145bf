"""Waiting helpers shared by the client tests (imported as ``client_helpers``): each waits
on a condition with a deadline and fails naming what it waited for, never on a bare sleep."""

from __future__ import annotations

import asyncio
import time


def ack(master, command: int, timeout_s: float = 5.0) -> int:
    """pymavlink ``mavutil`` connection: the result of the next COMMAND_ACK for ``command``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = master.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
        if m is not None and m.command == command:
            return m.result
    raise AssertionError(f"no COMMAND_ACK for {command}")


def wait(master, pred, msg_type: str, timeout_s: float):
    """``mavutil``: the first ``msg_type`` message for which ``pred(msg)`` holds."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = master.recv_match(type=msg_type, blocking=True, timeout=0.5)
        if m is not None and pred(m):
            return m
    raise AssertionError(f"timed out waiting for {msg_type}")


async def until_value(get, pred, timeout_s: float, what: str):
    """MAVSDK style: ``await get()`` until ``pred(value)`` holds; returns that value."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while True:
        val = await get()
        if pred(val):
            return val
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"timed out waiting for {what}: last {val}")
        await asyncio.sleep(0.1)


async def until(pred, timeout_s: float, what: str, poll_s: float = 0.02) -> None:
    """Until ``pred()`` holds (checked as the event loop runs), or fail after ``timeout_s``."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not pred():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(poll_s)
