"""One batched decision per process per step: the followers of one process that decide in
the same event-loop turns are decided in ONE call of the shared pipeline
(:func:`uavbridge.runtime.cores.decide_followers` on (n, ...) arrays) instead of n calls on
(1, ...) arrays, whose cost is almost all numpy's per-call overhead.

Every agent of an asyncio process (``uavbridge fly`` runs them all in one; ``--processes``
one each) submits its follower decision to the loop's :class:`DecisionBatcher` and awaits
it. The batcher runs once the loop has gone one turn without a new submission (at most
:data:`MAX_DEFER_TURNS` turns after the first): in lockstep every follower of the process
decides on the same step's samples within a few turns, so they share one call; in real
time, telemetry arriving in different turns is decided in smaller batches. A decision is
the same bit for bit whatever its batch (the cores' pure function; tested), so batching
changes no flight, only when within the turn the answers go out.
"""

from __future__ import annotations

import asyncio
import weakref
from typing import Any

from uavbridge.runtime.cores import Decision, FollowerCore, FollowerInput, decide_followers

#: a batch waits for more submissions at most this many loop turns after its first
MAX_DEFER_TURNS = 8

_BY_LOOP: "weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, DecisionBatcher]" = weakref.WeakKeyDictionary()


def _alone(core: FollowerCore, x: FollowerInput) -> Decision:
    kw: dict[str, Any] = {}
    if x.vel_ned is not None:
        kw["vel_ned"] = x.vel_ned
    if x.yaw_rad is not None:
        kw["yaw_rad"] = x.yaw_rad
    return core.decide(x.state, x.dist_cm, x.heard, x.others, **kw)


class DecisionBatcher:
    """The follower decisions of one event loop, batched (see the module docstring)."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self._loop = loop
        self._pending: list[tuple[FollowerCore, FollowerInput, asyncio.Future]] = []
        self._scheduled = False
        self._checked = 0
        self._turns = 0
        #: batches run and decisions made (``rows / calls``: the mean batch)
        self.calls = 0
        self.rows = 0

    @classmethod
    def of_running_loop(cls) -> "DecisionBatcher":
        """The running loop's batcher (made on first use)."""
        loop = asyncio.get_running_loop()
        b = _BY_LOOP.get(loop)
        if b is None:
            b = _BY_LOOP[loop] = cls(loop)
        return b

    def decide(self, core: FollowerCore, x: FollowerInput) -> "asyncio.Future[Decision]":
        """The decision of ``core`` on ``x``, once its batch has run."""
        fut = self._loop.create_future()
        self._pending.append((core, x, fut))
        if not self._scheduled:
            self._scheduled, self._checked, self._turns = True, 0, 0
            self._loop.call_soon(self._run)
        return fut

    def _run(self) -> None:
        if len(self._pending) != self._checked and self._turns < MAX_DEFER_TURNS:
            self._checked, self._turns = len(self._pending), self._turns + 1
            self._loop.call_soon(self._run)  # more came this turn: one more turn for the rest
            return
        batch, self._pending, self._scheduled = self._pending, [], False
        live = [b for b in batch if not b[2].done()]  # (a cancelled agent's is not decided)
        if not live:
            return
        self.calls += 1
        self.rows += len(live)
        if len(live) == 1:
            core, x, fut = live[0]
            self._answer(fut, lambda: _alone(core, x))
            return
        try:
            decs = decide_followers([b[0] for b in live], [b[1] for b in live], True)
        except Exception:  # raised before any memory was touched (reading the inputs): each alone
            for core, x, fut in live:
                self._answer(fut, lambda core=core, x=x: _alone(core, x))
            return
        for (_core, _x, fut), dec in zip(live, decs):
            if isinstance(dec, Exception):  # that follower's own failure (the others decided)
                fut.set_exception(dec)
            else:
                fut.set_result(dec)

    @staticmethod
    def _answer(fut: asyncio.Future, fn) -> None:
        try:
            fut.set_result(fn())
        except Exception as exc:
            fut.set_exception(exc)


__all__ = ["DecisionBatcher", "MAX_DEFER_TURNS"]
