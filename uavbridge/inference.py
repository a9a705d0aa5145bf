"""Batch-invariant inference of the leader's MLP (numpy only, runs on board).

The same observation must give the same gains whether ``uavbridge eval`` flies it in a batch
of 200 or ``uavbridge fly`` / ``plot`` flies it alone. A batched matrix product does not
promise that: BLAS picks another kernel (and another summation order) for another batch
size, the last bits differ, and the closed loop amplifies them into another outcome (a
validation scenario succeeded after 727 steps in a batch and collided after 482 alone).

:class:`RowInvariantMLP` evaluates every row with the very same operations whatever the
batch: each layer is a stacked matrix product ``(B, 1, D) @ (D, H)`` (numpy calls one
vector-matrix kernel per row, the same call for B = 1 and B = 200; the tests check it
across batch sizes and memory alignments), the element-wise steps (normalisation, bias,
ReLU, the gain map) are correctly rounded IEEE operations, and tanh is libm's
``math.tanh`` (numpy's vectorised tanh may round SIMD lanes and the scalar tail
differently). It computes in float64 from the float32 weights and rounds the gains to
float32 once: closer to the exact network than any float32 runtime, so TorchScript and
ONNX stay within the export's 1e-5 parity bound of it.
"""

from __future__ import annotations

import math

import numpy as np

F32 = np.float32
F64 = np.float64


class RowInvariantMLP:
    """``gains(obs (B, D) float32) -> (B, 4) float32 [k_att, k_rep, cos θ, sin θ]`` of an
    actor ``tanh(L_n(relu(... relu(L_1((obs - mean) / std)))))`` followed by eqs 14-16's map.

    ``layers``: [(weight (out, in), bias (out,)), ...] as torch's ``nn.Linear`` stores them."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], obs_mean: np.ndarray, obs_std: np.ndarray,
                 k_att_range: tuple[float, float], k_rep_range: tuple[float, float]):
        self.w_t = [np.ascontiguousarray(np.asarray(w, F32).astype(F64).T) for w, _ in layers]  # (in, out)
        self.b = [np.asarray(b, F32).astype(F64) for _, b in layers]
        self.mean = np.asarray(obs_mean, F32).astype(F64)
        self.std = np.asarray(obs_std, F32).astype(F64)
        self.k_att = np.asarray(k_att_range, F32).astype(F64)
        self.k_rep = np.asarray(k_rep_range, F32).astype(F64)
        self.obs_dim = self.w_t[0].shape[0]

    def action(self, obs: np.ndarray) -> np.ndarray:
        """Raw actions (B, 4) in [-1, 1], float64."""
        x = ((np.asarray(obs, F32).astype(F64) - self.mean) / self.std)[:, None, :]  # (B, 1, D)
        last = len(self.w_t) - 1
        for k, (w, b) in enumerate(zip(self.w_t, self.b)):
            x = np.matmul(x, w) + b
            if k < last:
                x = np.maximum(x, 0.0)
        flat = x[:, 0, :].ravel()
        return np.array([math.tanh(v) for v in flat], F64).reshape(x.shape[0], -1)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        a = np.clip(self.action(obs), -1.0, 1.0)
        k_att = self.k_att[0] + (a[:, 0] + 1.0) * 0.5 * (self.k_att[1] - self.k_att[0])
        k_rep = self.k_rep[0] + (a[:, 1] + 1.0) * 0.5 * (self.k_rep[1] - self.k_rep[0])
        c = 1.0 + a[:, 2]
        s = a[:, 3]
        norm = np.sqrt(c * c + s * s)
        corner = norm < 1e-12
        safe = np.where(corner, 1.0, norm)
        cos_t = np.where(corner, 1.0, c / safe)
        sin_t = np.where(corner, 0.0, s / safe)
        return np.stack([k_att, k_rep, cos_t, sin_t], axis=1).astype(F32)


__all__ = ["RowInvariantMLP"]
