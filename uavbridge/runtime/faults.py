"""Bus fault injection for tests and demos: loss, delay, jitter, reordering, duplication.

Applied by each receiving agent to the samples it hears (so in the one-process
deployment every agent still has its own faulty link). Every random decision about a
sample is drawn from one generator seeded with (seed, receiver, sender, stamp_ms relative
to the first controlled step) — :func:`fault_draw` — so what happens to a sample depends
only on which sample of the flight it is, not on how many samples (take-off, hover) came
before it or in which order they arrived, and a lockstep flight with faults is
reproducible. The generator's draws, in order: loss, jitter, reorder, duplicate (the loss
draw is the generator's first, as it always was).

Times are the swarm clock (``stamp_ms``: the sender's time_boot_ms on swarm time, sim time
in lockstep, where one step takes a few milliseconds of wall time, so a wall-clock delay
would mean nothing there; in real time the vehicle clock runs with the wall clock):

* loss: Bernoulli(``loss``) per sample;
* delay: a sample is delivered once the receiver's clock passed ``stamp + delay_s``
  (150 ms = 1.5 steps: a sample is used 2 steps after its stamp);
* jitter: plus a uniform extra delay in [0, ``jitter_s``] per sample (so a later sample
  can overtake an earlier one, which the receiver's sequence gate then drops);
* reorder: with probability ``reorder`` a sample is held back one more control step
  (``step_ms``) and, due together with its successor, delivered after it;
* duplicate: with probability ``duplicate`` a sample is delivered twice in a row.

Due samples are released at the receiver's control instant (:meth:`FaultInjector.release`)
in the order (due time, held-back last, arrival).
"""

from __future__ import annotations

import collections
from dataclasses import dataclass

import numpy as np

from uavbridge.runtime.wire import StateSample


@dataclass(frozen=True)
class FaultConfig:
    loss: float = 0.0  # probability that a received sample is dropped
    delay_s: float = 0.0  # age at which a received sample is delivered
    seed: int = 0
    jitter_s: float = 0.0  # uniform extra delay in [0, jitter_s] per sample
    reorder: float = 0.0  # probability a sample is held back one step (arrives after its successor)
    duplicate: float = 0.0  # probability a sample is delivered twice

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError("--inject-loss must be in [0, 1)")
        if not 0.0 <= self.delay_s <= 10.0:
            raise ValueError("--inject-delay must be in [0, 10] s")
        if not 0.0 <= self.jitter_s <= 10.0:
            raise ValueError("--inject-jitter must be in [0, 10] s")
        if not 0.0 <= self.reorder < 1.0:
            raise ValueError("--inject-reorder must be in [0, 1)")
        if not 0.0 <= self.duplicate < 1.0:
            raise ValueError("--inject-duplicate must be in [0, 1)")

    @property
    def active(self) -> bool:
        return self.loss > 0 or self.delay_s > 0 or self.jitter_s > 0 or self.reorder > 0 or self.duplicate > 0

    @property
    def queued(self) -> bool:
        """Samples go through the delay line (else they are delivered on arrival)."""
        return self.delay_s > 0 or self.jitter_s > 0 or self.reorder > 0

    def to_argv(self) -> list[str]:
        """The `uavbridge agent` / `fly` flags that rebuild this configuration exactly
        (``repr`` of a float round-trips)."""
        return ["--inject-loss", repr(float(self.loss)), "--inject-delay", repr(float(self.delay_s)),
                "--inject-jitter", repr(float(self.jitter_s)), "--inject-reorder", repr(float(self.reorder)),
                "--inject-duplicate", repr(float(self.duplicate)), "--fault-seed", str(int(self.seed))]


@dataclass(frozen=True)
class FaultDraw:
    """What happens to one received sample."""

    lost: bool
    extra_delay_ms: int = 0  # jitter
    held_back: bool = False  # reorder
    duplicated: bool = False


def fault_draw(cfg: FaultConfig, receiver: int, sender: int, rel_stamp_ms: int) -> FaultDraw:
    """The fate of sender's sample stamped ``rel_stamp_ms`` after the first controlled step,
    as heard by ``receiver``: a pure function of its arguments."""
    key = [int(cfg.seed), int(receiver), int(sender), int(rel_stamp_ms) % (1 << 32)]
    u = np.random.default_rng(key).random(4)
    if float(u[0]) < cfg.loss:
        return FaultDraw(True)
    return FaultDraw(False, int(round(float(u[1]) * cfg.jitter_s * 1000.0)) if cfg.jitter_s > 0 else 0,
                     float(u[2]) < cfg.reorder, float(u[3]) < cfg.duplicate)


@dataclass(frozen=True)
class _Queued:
    due_ms: int
    held_back: bool
    order: int
    sample: StateSample


class FaultInjector:
    """``offer(sample, origin_ms)`` -> samples to accept now (the rest wait in the delay
    line); ``release(now_ms)`` -> the queued samples now due. ``counts``: offered, and per
    fault (lost, jittered, held_back, duplicated)."""

    def __init__(self, cfg: FaultConfig, salt: int = 0, step_ms: int = 100):
        self.cfg = cfg
        self.salt = salt  # the receiver's id
        self.step_ms = int(step_ms)
        self.queue: list[_Queued] = []
        self.delay_ms = int(round(cfg.delay_s * 1000))
        self.counts: collections.Counter[str] = collections.Counter()
        self._order = 0

    def draw(self, sample: StateSample, origin_ms: int = 0) -> FaultDraw:
        if not self.cfg.active:
            return FaultDraw(False)
        return fault_draw(self.cfg, self.salt, sample.sender_id, int(sample.stamp_ms) - int(origin_ms))

    def admit(self, sample: StateSample, origin_ms: int = 0) -> bool:
        """False: lost. ``origin_ms``: the swarm's first controlled step once known (the
        draw is keyed by the stamp relative to it, so flights whose take-off took a
        different number of steps lose the same samples of their controlled flight)."""
        if self.cfg.loss <= 0:
            return True
        return not self.draw(sample, origin_ms).lost

    def offer(self, sample: StateSample, origin_ms: int = 0) -> list[StateSample]:
        """Apply every fault to one received sample; returns what is delivered now."""
        d = self.draw(sample, origin_ms)
        self.counts["offered"] += 1
        if d.lost:
            self.counts["lost"] += 1
            return []
        copies = 2 if d.duplicated else 1
        if d.duplicated:
            self.counts["duplicated"] += 1
        if d.extra_delay_ms:
            self.counts["jittered"] += 1
        if d.held_back:
            self.counts["held_back"] += 1
        if not self.cfg.queued:
            return [sample] * copies
        due = int(sample.stamp_ms) + self.delay_ms + d.extra_delay_ms + (self.step_ms if d.held_back else 0)
        for _ in range(copies):
            self.queue.append(_Queued(due, d.held_back, self._order, sample))
            self._order += 1
        return []

    def push(self, sample: StateSample) -> None:
        """Queue a sample with the plain delay (no draw)."""
        self.queue.append(_Queued(int(sample.stamp_ms) + self.delay_ms, False, self._order, sample))
        self._order += 1

    def release(self, now_ms: int) -> list[StateSample]:
        """Samples due at ``now_ms``, in (due time, held-back last, arrival) order."""
        due = [q for q in self.queue if q.due_ms <= now_ms]
        if not due:
            return []
        self.queue = [q for q in self.queue if q.due_ms > now_ms]
        due.sort(key=lambda q: (q.due_ms, q.held_back, q.order))
        return [q.sample for q in due]
