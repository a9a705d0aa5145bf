"""Ctrl-C / SIGTERM during a flight: once lands the swarm, twice aborts."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from typing import Callable

log = logging.getLogger(__name__)


class Interrupts:
    """Ctrl-C / SIGTERM: the first sets ``stop`` (the swarm lands), the second aborts
    (cancels the flight now: nothing waits for a landing; the summary is still written)."""

    def __init__(self, stop: asyncio.Event):
        self.stop = stop
        self.hits = 0
        self.aborted = False
        self.main = asyncio.current_task()
        self.on_abort: list[Callable[[], None]] = []
        self._installed: list[int] = []

    def install(self) -> "Interrupts":
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, self.handle)
                self._installed.append(sig)
        return self

    def handle(self) -> None:
        self.hits += 1
        if self.hits == 1:
            log.warning("interrupted: landing the swarm (again to abort)")
            self.stop.set()
            return
        if self.aborted:
            return
        log.warning("interrupted twice: aborting")
        self.aborted = True
        for fn in self.on_abort:
            with contextlib.suppress(Exception):
                fn()
        # the agents' own landings are cancelled too: abort means now
        for t in asyncio.all_tasks():
            if t is not self.main:
                t.cancel()
        if self.main is not None:
            self.main.cancel()

    def remove(self) -> None:
        loop = asyncio.get_running_loop()
        for s in self._installed:
            loop.remove_signal_handler(s)
        self._installed = []
