"""Metrics: formation RMSE (eq 32), clearance, episode outcomes."""

from __future__ import annotations

import numpy as np

RUNNING, SUCCESS, COLLISION, OUT_OF_BOUNDS, TIMEOUT = 0, 1, 2, 3, 4
OUTCOME_NAMES = {RUNNING: "running", SUCCESS: "success", COLLISION: "collision",
                 OUT_OF_BOUNDS: "out_of_bounds", TIMEOUT: "timeout"}


def formation_rmse(pos_m: np.ndarray, offsets_m: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """eq 32: sqrt(mean over edges (i, j) of |(p_j − p_i) − (δ_j − δ_i)|²).

    pos_m (..., N, 2), offsets_m (N, 2) or (..., N, 2), edges (E, 2) row pairs -> (...).
    """
    i, j = edges[:, 0], edges[:, 1]
    err = (pos_m[..., j, :] - pos_m[..., i, :]) - (offsets_m[..., j, :] - offsets_m[..., i, :])
    return np.sqrt(np.mean(np.sum(err * err, axis=-1), axis=-1))
