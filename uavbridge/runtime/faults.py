"""Bus fault injection for tests and demos: sample loss and delivery delay.

Applied by each receiving agent to the samples it hears (so in the one-process
deployment every agent still has its own lossy link). Loss is Bernoulli(P) per sample,
drawn from a generator seeded with (seed, receiver, sender, stamp_ms relative to the first
controlled step): whether a sample is lost depends only on which sample of the flight it
is, not on how many samples (take-off, hover) came before it, so a lockstep flight with
faults is reproducible. Delay holds a sample back
until the receiver's vehicle clock has passed ``stamp + delay``: the delay is injected in
the vehicles' clock (``stamp_ms`` is LOCAL_POSITION_NED.time_boot_ms), which in lockstep is
sim time (150 ms = 1.5 steps: a sample is used 2 steps after its stamp), so the flight stays
deterministic; in real time the vehicle clock runs with the wall clock. A wall-clock delay
would mean nothing in lockstep, where one step takes a few milliseconds of wall time.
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

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError("--inject-loss must be in [0, 1)")
        if not 0.0 <= self.delay_s <= 10.0:
            raise ValueError("--inject-delay must be in [0, 10] s")

    @property
    def active(self) -> bool:
        return self.loss > 0 or self.delay_s > 0


class FaultInjector:
    """``admit(sample) -> bool`` (False = lost); ``push``/``release(now_ms)`` delay line."""

    def __init__(self, cfg: FaultConfig, salt: int = 0):
        self.cfg = cfg
        self.salt = salt  # the receiver's id
        self.queue: collections.deque[StateSample] = collections.deque()
        self.delay_ms = int(round(cfg.delay_s * 1000))

    def admit(self, sample: StateSample, origin_ms: int = 0) -> bool:
        """False: lost. ``origin_ms``: the swarm's first controlled step once known (the
        draw is keyed by the stamp relative to it, so flights whose take-off took a
        different number of steps lose the same samples of their controlled flight)."""
        if self.cfg.loss <= 0:
            return True
        key = [self.cfg.seed, self.salt, sample.sender_id, (int(sample.stamp_ms) - int(origin_ms)) % (1 << 32)]
        return not np.random.default_rng(key).random() < self.cfg.loss

    def push(self, sample: StateSample) -> None:
        self.queue.append(sample)

    def release(self, now_ms: int) -> list[StateSample]:
        """Samples whose age at ``now_ms`` reached the delay, in arrival order."""
        out = []
        keep: collections.deque[StateSample] = collections.deque()
        while self.queue:
            s = self.queue.popleft()
            (out if now_ms - s.stamp_ms >= self.delay_ms else keep).append(s)
        self.queue = keep
        return out
