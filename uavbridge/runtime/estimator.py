"""Neighbour estimation: one constant-velocity Kalman filter (filterpy's arithmetic) per neighbour.

State x = [north_m, east_m, v_north_m_s, v_east_m_s]; each Zenoh sample measures all four
(z = x + noise) at its own ``stamp_ms``. Between samples the filter predicts with the
constant-velocity model, and :meth:`NeighbourEstimator.predict_to` extrapolates to the
follower's control instant without touching the filter. ``HoldEstimator`` (``--no-kf``)
returns the last sample as is, for contrast.

Parity rule: a sample stamped AT the control instant (age 0) is the neighbour's state as
exactly as the wire carries it, so :meth:`NeighbourEstimator.predict_to` returns that raw
sample, not the filter's posterior (which, with any measurement noise, is not the sample:
the offline simulator hears the sample itself). The filter is used only to predict over an
age > 0 (delayed or lost samples). Ages are in the vehicles' clock (``stamp_ms`` is
LOCAL_POSITION_NED.time_boot_ms: sim time in lockstep).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from uavbridge.runtime.wire import StateSample


@dataclass(frozen=True)
class KfConfig:
    """Noise model. accel_std_m_s2: white-acceleration process noise (the unicycle turns
    and accelerates up to a_max = 10 m/s²; CHOICE 10); pos_std_m / vel_std_m_s: measurement
    noise of a sample (float32 telemetry; CHOICE 2 mm, 2 mm/s: samples are exact up to float32, so the filter follows them and earns its keep between samples)."""

    accel_std_m_s2: float = 10.0
    pos_std_m: float = 0.002
    vel_std_m_s: float = 0.002
    #: predictions further than this past the last sample are clamped (stale neighbour)
    max_horizon_s: float = 2.0


def _transition(dt: float) -> np.ndarray:
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt
    return f


def _process_noise(dt: float, q: float) -> np.ndarray:
    """Continuous white-acceleration noise integrated over dt, per axis
    [[dt^3/3, dt^2/2], [dt^2/2, dt]]·q^2 (full rank, unlike the piecewise-constant form,
    so a filter with precise measurements follows them)."""
    qm = np.zeros((4, 4))
    a, b, c = dt ** 3 / 3.0, dt ** 2 / 2.0, dt
    for p, v in ((0, 2), (1, 3)):
        qm[p, p], qm[p, v], qm[v, p], qm[v, v] = a, b, b, c
    return qm * q * q


class _Cov:
    """One covariance state of the filter (P, and the gain K that produced it) on the
    chain of (previous state, dt) steps. P and K never depend on the samples, only on
    the dt between them: every neighbour estimator of a process whose samples came at
    the same stamps walks the same chain, so each step's P and K are computed once (an
    agent hearing 47 neighbours does not invert 47 identical 4x4 matrices)."""

    __slots__ = ("serial", "P", "K")

    def __init__(self, serial: int, P: np.ndarray, K: np.ndarray | None):
        self.serial, self.P, self.K = serial, P, K


#: (previous _Cov serial, dt, cfg) -> the next _Cov; cleared when it holds _CHAIN_MAX
#: (estimators keep their own _Cov, so a clear costs recomputation only)
_CHAIN: dict[tuple, _Cov] = {}
_CHAIN_MAX = 20000
_serials = itertools.count(1)
_EYE = np.eye(4)


def _root(cfg: KfConfig) -> _Cov:
    key = (0, None, cfg)
    c = _CHAIN.get(key)
    if c is None:
        c = _CHAIN[key] = _Cov(next(_serials), np.diag([cfg.pos_std_m ** 2] * 2 + [cfg.vel_std_m_s ** 2] * 2), None)
    return c


def _next_cov(prev: _Cov, dt: float, cfg: KfConfig, R: np.ndarray) -> _Cov:
    """The covariance after a predict over ``dt`` (none at dt 0) and an update, with
    filterpy's KalmanFilter arithmetic operation for operation (H = I, alpha = 1, so
    the states are bit-identical to filterpy's)."""
    key = (prev.serial, dt, cfg)
    c = _CHAIN.get(key)
    if c is not None:
        return c
    P = prev.P
    if dt > 0:
        F = _transition(dt)
        P = 1.0 * np.dot(np.dot(F, P), F.T) + _process_noise(dt, cfg.accel_std_m_s2)
    H = _EYE
    PHT = np.dot(P, H.T)
    S = np.dot(H, PHT) + R
    K = np.dot(PHT, np.linalg.inv(S))
    I_KH = _EYE - np.dot(K, H)
    P = np.dot(np.dot(I_KH, P), I_KH.T) + np.dot(np.dot(K, R), K.T)
    if len(_CHAIN) >= _CHAIN_MAX:
        _CHAIN.clear()
    c = _CHAIN[key] = _Cov(next(_serials), P, K)
    return c


class NeighbourEstimator:
    """Constant-velocity KF of one neighbour, fed with timestamped samples.

    The filter is filterpy's ``KalmanFilter(dim_x=4, dim_z=4)`` with H = I (the
    arithmetic, operation for operation, is in :func:`_next_cov` and :meth:`update`;
    tests/unit/uavbridge/runtime/test_estimator.py checks the states bit for bit against
    filterpy), with the covariance chain shared (see :class:`_Cov`)."""

    def __init__(self, cfg: KfConfig = KfConfig()):
        self.cfg = cfg
        self._cov = _root(cfg)
        self._R = self._cov.P
        self.x = np.zeros(4)  # the posterior state
        self.t_s: float | None = None
        self.z = np.zeros(4)  # the last sample, as received
        self.updates = 0

    @property
    def P(self) -> np.ndarray:
        """The posterior covariance."""
        return self._cov.P

    def update(self, sample: StateSample) -> None:
        z = np.array([*sample.pos_ned_m, *sample.vel_ned_m_s], float)
        t = sample.stamp_s
        self.z = z
        if self.t_s is None:
            self.x = z.copy()
            self._cov = _root(self.cfg)
        else:
            dt = max(0.0, t - self.t_s)
            x = self.x
            if dt > 0:
                x = np.dot(_transition(dt), x)
            self._cov = c = _next_cov(self._cov, dt, self.cfg, self._R)
            y = z - np.dot(_EYE, x)
            self.x = x + np.dot(c.K, y)
        self.t_s = t
        self.updates += 1

    def predict_to(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(pos (2,), vel (2,)) extrapolated to ``t_s`` (never backwards, at most max_horizon);
        at age 0 the last sample itself (bit-exact, see the module docstring)."""
        assert self.t_s is not None, "no sample yet"
        dt = min(max(0.0, t_s - self.t_s), self.cfg.max_horizon_s)
        if dt <= 0.0:
            return self.z[:2].copy(), self.z[2:].copy()
        x = _transition(dt) @ self.x
        return x[:2].copy(), x[2:].copy()


class HoldEstimator:
    """No filter: the last sample, held (``--no-kf``)."""

    def __init__(self) -> None:
        self.x = np.zeros(4)
        self.t_s: float | None = None
        self.updates = 0

    def update(self, sample: StateSample) -> None:
        self.x = np.array([*sample.pos_ned_m, *sample.vel_ned_m_s], float)
        self.t_s = sample.stamp_s
        self.updates += 1

    def predict_to(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        assert self.t_s is not None, "no sample yet"
        return self.x[:2].copy(), self.x[2:].copy()


def make_estimator(use_kf: bool, cfg: KfConfig = KfConfig()):
    return NeighbourEstimator(cfg) if use_kf else HoldEstimator()
