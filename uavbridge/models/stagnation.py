"""Stagnation: a vehicle that makes no net progress (the leader's apf-escape, eq 25's
r_stag, and the followers' escape of :mod:`uavbridge.models.consensus`)."""

from __future__ import annotations

import numpy as np


class StagnationDetector:
    """Sliding window over positions: stuck when the net displacement over the last
    ``window`` steps is below ``min_progress_m`` (shared by apf-escape and eq 25's r_stag)."""

    def __init__(self, window: int, min_progress_m: float):
        self.window = window
        self.min_progress_m = min_progress_m
        self.hist = np.zeros((0, window, 2))
        self.count = np.zeros(0, dtype=int)

    def reset(self, batch: int, rows: np.ndarray | None = None) -> None:
        if rows is None or self.hist.shape[0] != batch:
            self.hist = np.zeros((batch, self.window, 2))
            self.count = np.zeros(batch, dtype=int)
        else:
            self.count[rows] = 0

    def keep(self, rows: np.ndarray) -> None:
        """Keep only the rows ``rows`` (the others ended)."""
        self.hist, self.count = self.hist[rows], self.count[rows]

    def update(self, pos_m: np.ndarray) -> np.ndarray:
        """Push positions (B, 2); return (B,) bool stuck (needs a full window)."""
        idx = self.count % self.window
        b = np.arange(pos_m.shape[0])
        oldest = self.hist[b, idx].copy()  # the sample `window` steps ago (once full)
        self.hist[b, idx] = pos_m
        self.count += 1
        full = self.count > self.window
        moved = np.linalg.norm(pos_m - oldest, axis=-1)
        return full & (moved < self.min_progress_m)


__all__ = ["StagnationDetector"]
