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
age > 0 (delayed or lost samples). Ages are on the swarm clock (``stamp_ms`` is the sender's
LOCAL_POSITION_NED.time_boot_ms mapped onto swarm time, :mod:`uavbridge.runtime.frames`:
sim time in lockstep).
"""

from __future__ import annotations

import itertools
import weakref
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


class _Post:
    """One posterior of a neighbour filter: what :meth:`NeighbourEstimator.update` leaves
    (x, the covariance node, the sample's time and the sample as received). Immutable once
    made; ``after`` remembers the latest update made from it, ``(sample, weak reference to
    the next _Post)``: every agent of a process hears the same sample object (the bus
    decodes a sample once and hands it to every listener) and, in a flight without faults,
    had the same posterior before it (every filter of a configuration starts from one
    initial posterior), so the first agent's update is the others' result too (the same
    inputs, the same arithmetic: bit for bit) and the N·(N-1) filter updates of a step
    cost N. The reference is weak: a posterior no estimator holds any more is freed."""

    __slots__ = ("x", "cov", "t_s", "z", "after", "_sample", "__weakref__")

    def __init__(self, x: np.ndarray, cov: _Cov, t_s: float | None, z: np.ndarray):
        self.x, self.cov, self.t_s, self.z = x, cov, t_s, z
        self.after: tuple[StateSample, weakref.ref] | None = None
        self._sample: tuple[np.ndarray, np.ndarray] | None = None

    def sample(self) -> tuple[np.ndarray, np.ndarray]:
        """(pos (2,), vel (2,)) of the sample as received, read-only (made once, shared by
        every estimator at this posterior)."""
        pv = self._sample
        if pv is None:
            pos, vel = self.z[:2].copy(), self.z[2:].copy()
            pos.flags.writeable = vel.flags.writeable = False
            pv = self._sample = (pos, vel)
        return pv


#: the posterior every filter of a configuration starts from (before its first sample)
_INITIAL: dict[KfConfig, _Post] = {}


def _initial(cfg: KfConfig) -> _Post:
    p = _INITIAL.get(cfg)
    if p is None:
        p = _INITIAL[cfg] = _Post(np.zeros(4), _root(cfg), None, np.zeros(4))
    return p


#: the transition matrix per dt (the few sample intervals a flight has), never written to
_F: dict[float, np.ndarray] = {}


def _transition_of(dt: float) -> np.ndarray:
    f = _F.get(dt)
    if f is None:
        if len(_F) >= _CHAIN_MAX:
            _F.clear()
        f = _F[dt] = _transition(dt)
    return f


class NeighbourEstimator:
    """Constant-velocity KF of one neighbour, fed with timestamped samples.

    The filter is filterpy's ``KalmanFilter(dim_x=4, dim_z=4)`` with H = I (the
    arithmetic, operation for operation, is in :func:`_next_cov` and :meth:`update`;
    tests/unit/uavbridge/runtime/test_estimator.py checks the states bit for bit against
    filterpy), with the covariance chain shared (see :class:`_Cov`) and an update made
    from the same posterior with the same sample object shared (see :class:`_Post`)."""

    def __init__(self, cfg: KfConfig = KfConfig()):
        self.cfg = cfg
        self._R = _root(cfg).P
        self._post = _initial(cfg)
        self.updates = 0

    @property
    def x(self) -> np.ndarray:
        """The posterior state."""
        return self._post.x

    @property
    def t_s(self) -> float | None:
        return self._post.t_s

    @property
    def z(self) -> np.ndarray:
        """The last sample, as received."""
        return self._post.z

    @property
    def P(self) -> np.ndarray:
        """The posterior covariance."""
        return self._post.cov.P

    def update(self, sample: StateSample) -> None:
        post = self._post
        after = post.after
        self.updates += 1
        if after is not None and after[0] is sample:
            nxt = after[1]()
            if nxt is not None:
                self._post = nxt
                return
        z = np.array([*sample.pos_ned_m, *sample.vel_ned_m_s], float)
        t = sample.stamp_s
        if post.t_s is None:
            nxt = _Post(z.copy(), _root(self.cfg), t, z)
        else:
            dt = max(0.0, t - post.t_s)
            x = post.x
            if dt > 0:
                x = np.dot(_transition_of(dt), x)
            c = _next_cov(post.cov, dt, self.cfg, self._R)
            y = z - np.dot(_EYE, x)
            nxt = _Post(x + np.dot(c.K, y), c, t, z)
        post.after = (sample, weakref.ref(nxt))
        self._post = nxt

    def predict_to(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(pos (2,), vel (2,)) extrapolated to ``t_s`` (never backwards, at most max_horizon);
        at age 0 the last sample itself (bit-exact, see the module docstring; read-only
        arrays, shared by the estimators at that posterior)."""
        post = self._post  # N·(N-1) calls a step in one process: the age-0 case first
        assert post.t_s is not None, "no sample yet"
        dt = t_s - post.t_s
        if not dt > 0.0:  # max(0.0, dt) <= 0.0
            pv = post._sample
            return post.sample() if pv is None else pv
        dt = min(dt, self.cfg.max_horizon_s)
        if dt <= 0.0:  # a horizon <= 0
            return post.sample()
        x = _transition_of(dt) @ post.x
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
