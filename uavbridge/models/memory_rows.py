"""Row protocol of the per-vehicle step memories, for deciding several vehicles in one call.

A memory of the pipeline (:class:`~uavbridge.models.obstacle_motion.ObstacleMotion`,
:class:`~uavbridge.models.obstacle_motion.MoverTracks`,
:class:`~uavbridge.models.airframe.AccelEstimate`,
:class:`~uavbridge.models.consensus.FollowerEscape`,
:class:`~uavbridge.models.trail.LeaderTrail`) holds the state of a batch of
vehicles, one row each. An onboard agent owns a memory of one row; a process deciding n
agents in one batched call (:func:`uavbridge.runtime.cores.decide_followers`) stacks their
memories into one memory of n rows, runs the shared pipeline once, and splits the rows
back. The memories' maths are not touched: a stacked memory holds exactly the rows the
agents' memories held (a forgotten one as the memory itself would start afresh), so each
row evolves as it would alone. The offline simulator's batch memory goes the other way:
when episodes end, ``keep(memory, rows)`` drops every other row in place
(:func:`uavbridge.sim.run_episodes` steps only the rows still flying).

Per type: ``key(memory)`` - rows whose keys differ cannot share a batch (a memory that
answers "nothing yet" (None, zeros) for a forgotten row gives that answer for the whole
batch); ``stack(memories)`` -> the batch memory; ``unstack(batch, memories)`` writes row i
back into memories[i]; ``keep(batch, rows)`` keeps only the batch rows ``rows`` (indices along
the first axis of the memory's arrays, ascending). A new memory type registers its four
with :func:`register`.
"""

from __future__ import annotations

from typing import Any, Callable, Hashable, Sequence

import numpy as np

from uavbridge.models.airframe import AccelEstimate
from uavbridge.models.consensus import FollowerEscape
from uavbridge.models.obstacle_motion import MoverTracks, ObstacleMotion
from uavbridge.models.trail import LeaderTrail

_PROTOCOL: dict[type, tuple[Callable[[Any], Hashable], Callable[[Sequence[Any]], Any],
                            Callable[[Any, Sequence[Any]], None], Callable[[Any, np.ndarray], None]]] = {}


def register(cls: type, key: Callable[[Any], Hashable], stack: Callable[[Sequence[Any]], Any],
             unstack: Callable[[Any, Sequence[Any]], None], keep: Callable[[Any, np.ndarray], None]) -> None:
    """Make memories of ``cls`` batchable."""
    _PROTOCOL[cls] = (key, stack, unstack, keep)


def _of(memory: Any):
    try:
        return _PROTOCOL[type(memory)]
    except KeyError:
        raise TypeError(f"{type(memory).__name__} has no row protocol (memory_rows.register)") from None


def key(memory: Any) -> Hashable:
    """Rows with different keys are decided in different batches."""
    return _of(memory)[0](memory)


def stack(memories: Sequence[Any]) -> Any:
    """One memory whose row i is memories[i]'s (one row each; same key)."""
    return _of(memories[0])[1](memories)


def unstack(batch: Any, memories: Sequence[Any]) -> None:
    """Row i of ``batch`` back into memories[i]."""
    _of(batch)[2](batch, memories)


def keep(batch: Any, rows: np.ndarray) -> None:
    """Keep only the rows ``rows`` of ``batch`` (in place; the others ended)."""
    _of(batch)[3](batch, np.asarray(rows, int))


def _rows(a: np.ndarray, i: int) -> np.ndarray:
    """Row i as a (1, ...) view of the batch's array: rows are disjoint, so a memory that
    updates its row in place (StagnationDetector) touches no other memory's."""
    return a[i:i + 1]


# -- ObstacleMotion: the last scan (points, mask, position); MoverTracks: the last scan's
# tracks (anchor, velocity, radius, count, point, scans coasted); either a tuple of arrays or None
def _tuple_stack(cls: type) -> Callable[[Sequence[Any]], Any]:
    def stack_(mems: Sequence[Any]) -> Any:
        out = cls()
        if mems[0]._prev is not None:
            out._prev = tuple(np.concatenate([m._prev[k] for m in mems]) for k in range(len(mems[0]._prev)))
        return out
    return stack_


def _tuple_unstack(batch: Any, mems: Sequence[Any]) -> None:
    prev = batch._prev
    for i, m in enumerate(mems):
        m._prev = None if prev is None else tuple(_rows(a, i) for a in prev)


def _tuple_keep(batch: Any, rows: np.ndarray) -> None:
    if batch._prev is not None:
        batch._prev = tuple(a[rows] for a in batch._prev)


def _tuple_key(m: Any) -> Hashable:
    return (m._prev is None, None if m._prev is None else m._prev[0].shape[1:])


register(ObstacleMotion, _tuple_key, _tuple_stack(ObstacleMotion), _tuple_unstack, _tuple_keep)
register(MoverTracks, _tuple_key, _tuple_stack(MoverTracks), _tuple_unstack, _tuple_keep)


# -- AccelEstimate: the last velocity, or None
def _acc_stack(mems: Sequence[AccelEstimate]) -> AccelEstimate:
    out = AccelEstimate()
    if mems[0]._prev is not None:
        out._prev = np.concatenate([m._prev for m in mems])  # type: ignore[misc]
    return out


def _acc_unstack(batch: AccelEstimate, mems: Sequence[AccelEstimate]) -> None:
    for i, m in enumerate(mems):
        m._prev = None if batch._prev is None else _rows(batch._prev, i)


def _acc_keep(batch: AccelEstimate, rows: np.ndarray) -> None:
    if batch._prev is not None:
        batch._prev = batch._prev[rows]


register(AccelEstimate, lambda m: (m._prev is None, None if m._prev is None else m._prev.shape[1:]),
         _acc_stack, _acc_unstack, _acc_keep)


# -- FollowerEscape: the stagnation window and the escape's hold / since / side; a row that
# never ran (or was forgotten) is stacked as FollowerEscape.vortex starts one afresh
def _esc_row(m: FollowerEscape) -> tuple[np.ndarray, ...]:
    d = m.detector
    if m.hold.shape == (1,) and d.hist.shape[0] == 1:
        return d.hist, d.count, m.hold, m.since, m.side
    return (np.zeros((1, d.window, 2)), np.zeros(1, dtype=int), np.zeros(1, int), np.full(1, 1 << 30),
            np.ones(1))


def _esc_stack(mems: Sequence[FollowerEscape]) -> FollowerEscape:
    out = FollowerEscape(mems[0].cc)
    if not out.cc.escape:  # never called (consensus.follower_control): nothing to carry
        return out
    rows = [_esc_row(m) for m in mems]
    hist, count, hold, since, side = (np.concatenate([r[k] for r in rows]) for k in range(5))
    out.detector.hist, out.detector.count = hist, count
    out.hold, out.since, out.side = hold, since, side
    return out


def _esc_unstack(batch: FollowerEscape, mems: Sequence[FollowerEscape]) -> None:
    if not batch.cc.escape:
        return
    d = batch.detector
    for i, m in enumerate(mems):
        m.detector.hist, m.detector.count = _rows(d.hist, i), _rows(d.count, i)
        m.hold, m.since, m.side = _rows(batch.hold, i), _rows(batch.since, i), _rows(batch.side, i)


def _esc_keep(batch: FollowerEscape, rows: np.ndarray) -> None:
    if batch.hold.size == 0:  # never ran, or forgotten: it starts afresh anyway
        return
    d = batch.detector  # its window runs over the vehicles flattened: (B * V, window, 2)
    per = batch.hold.shape
    d.hist = d.hist.reshape(per + d.hist.shape[1:])[rows].reshape((-1,) + d.hist.shape[1:])
    d.count = d.count.reshape(per)[rows].reshape(-1)
    batch.hold, batch.since, batch.side = batch.hold[rows], batch.since[rows], batch.side[rows]


register(FollowerEscape, lambda m: None, _esc_stack, _esc_unstack, _esc_keep)  # the cores of one batch share cc


# -- LeaderTrail: the trail's points (each row padded to the batch's longest capacity: points
# past a row's count are never read), counts, progress, mode and the ring of slot errors,
# whose position (k) is the memory's: rows at another k, or never run, decide apart
_TRAIL_ROWS = ("n", "prog", "on", "clear_n", "err")


def _trail_stack(mems: Sequence[LeaderTrail]) -> LeaderTrail:
    out = LeaderTrail(mems[0].cc)
    if mems[0].shape is None or not out.cc.trail:
        return out
    cap = max(m.pts.shape[-2] for m in mems)
    out.shape = (len(mems),)
    out.pts = np.zeros((len(mems), cap, 2))
    for i, m in enumerate(mems):
        out.pts[i, :m.pts.shape[-2]] = m.pts[0]
    for name in _TRAIL_ROWS:
        setattr(out, name, np.concatenate([getattr(m, name) for m in mems]))
    out.k = mems[0].k
    return out


def _trail_unstack(batch: LeaderTrail, mems: Sequence[LeaderTrail]) -> None:
    if batch.shape is None:
        return
    for i, m in enumerate(mems):
        m.shape, m.k, m.pts = (1,), batch.k, _rows(batch.pts, i)
        for name in _TRAIL_ROWS:
            setattr(m, name, _rows(getattr(batch, name), i))


def _trail_keep(batch: LeaderTrail, rows: np.ndarray) -> None:
    if batch.shape is None:
        return
    batch.pts = batch.pts[rows]
    for name in _TRAIL_ROWS:
        setattr(batch, name, getattr(batch, name)[rows])
    batch.shape = (len(rows),) + batch.shape[1:]


register(LeaderTrail, lambda m: None if m.shape is None else m.k, _trail_stack, _trail_unstack, _trail_keep)


__all__ = ["register", "key", "stack", "unstack", "keep"]
