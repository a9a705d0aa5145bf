"""Neighbour estimation: one constant-velocity Kalman filter (filterpy) per neighbour.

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

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter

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


class NeighbourEstimator:
    """Constant-velocity KF of one neighbour, fed with timestamped samples."""

    def __init__(self, cfg: KfConfig = KfConfig()):
        self.cfg = cfg
        self.kf = KalmanFilter(dim_x=4, dim_z=4)
        self.kf.H = np.eye(4)
        self.kf.R = np.diag([cfg.pos_std_m ** 2] * 2 + [cfg.vel_std_m_s ** 2] * 2)
        self.t_s: float | None = None
        self.z = np.zeros(4)  # the last sample, as received
        self.updates = 0

    def update(self, sample: StateSample) -> None:
        z = np.array([*sample.pos_ned_m, *sample.vel_ned_m_s], float)
        t = sample.stamp_s
        self.z = z
        if self.t_s is None:
            self.kf.x = z.copy()
            self.kf.P = self.kf.R.copy()
        else:
            dt = max(0.0, t - self.t_s)
            if dt > 0:
                self.kf.F = _transition(dt)
                self.kf.Q = _process_noise(dt, self.cfg.accel_std_m_s2)
                self.kf.predict()
            self.kf.update(z)
        self.t_s = t
        self.updates += 1

    def predict_to(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(pos (2,), vel (2,)) extrapolated to ``t_s`` (never backwards, at most max_horizon);
        at age 0 the last sample itself (bit-exact, see the module docstring)."""
        assert self.t_s is not None, "no sample yet"
        dt = min(max(0.0, t_s - self.t_s), self.cfg.max_horizon_s)
        if dt <= 0.0:
            return self.z[:2].copy(), self.z[2:].copy()
        x = _transition(dt) @ self.kf.x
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
