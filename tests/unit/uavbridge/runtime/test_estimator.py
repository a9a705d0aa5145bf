"""The per-neighbour Kalman filter: follows exact samples, extrapolates between them."""

import numpy as np

from uavbridge.runtime.estimator import HoldEstimator, NeighbourEstimator
from uavbridge.runtime.wire import StateSample


def s(k, pos, vel):
    return StateSample(2, k + 1, k * 100, 0, tuple(pos), tuple(vel), 0.0, float(np.hypot(*vel)))


def test_kf_tracks_constant_velocity_and_predicts_ahead():
    kf = NeighbourEstimator()
    v = np.array([12.0, -5.0])
    for k in range(20):
        kf.update(s(k, np.array([10.0, 20.0]) + v * 0.1 * k, v))
    p, vel = kf.predict_to(1.9 + 0.35)  # 350 ms after the last sample
    np.testing.assert_allclose(p, np.array([10.0, 20.0]) + v * 2.25, atol=1e-3)
    np.testing.assert_allclose(vel, v, atol=1e-3)


def test_kf_follows_exact_samples_at_their_stamp():
    from uavbridge.config import KinematicsConfig
    from uavbridge.models.kinematics import step, velocity_ned

    kin = KinematicsConfig()
    kf = NeighbourEstimator()
    rng = np.random.default_rng(0)
    state = np.array([100.0, 100.0, 0.3, 5.0])
    for k in range(60):  # a turning, accelerating unicycle at full limits
        pos, vel = state[:2], velocity_ned(state)
        kf.update(s(k, pos, vel))
        p, vv = kf.predict_to(k / 10)
        np.testing.assert_allclose(p, pos, atol=0.02)
        np.testing.assert_allclose(vv, vel, atol=0.05)
        state = step(state, rng.uniform([-10, -2], [10, 2]), kin, (0, 0), (600, 600))


def test_hold_estimator_does_not_extrapolate():
    h = HoldEstimator()
    h.update(s(0, (1.0, 2.0), (10.0, 0.0)))
    p, _ = h.predict_to(0.5)
    np.testing.assert_allclose(p, [1.0, 2.0])


def test_kf_returns_the_raw_sample_at_age_zero_even_with_measurement_noise():
    from uavbridge.runtime.estimator import KfConfig

    kf = NeighbourEstimator(KfConfig(pos_std_m=5.0, vel_std_m_s=5.0))  # a posterior far from the samples
    rng = np.random.default_rng(1)
    for k in range(10):
        pos, vel = rng.uniform(0, 500, 2), rng.uniform(-20, 20, 2)
        kf.update(s(k, pos, vel))
        p, v = kf.predict_to(k / 10)
        assert p.tolist() == pos.tolist() and v.tolist() == vel.tolist()  # bit-exact: the offline simulator's input
    p, _ = kf.predict_to(0.9 + 0.2)  # age > 0: the filter's prediction, not the held sample
    assert p.tolist() != pos.tolist()


def test_injected_loss_depends_only_on_which_sample_of_the_flight_it_is():
    from uavbridge.runtime.faults import FaultConfig, FaultInjector

    cfg = FaultConfig(loss=0.3, seed=4)
    a, b = FaultInjector(cfg, salt=2), FaultInjector(cfg, salt=2)
    for k in range(37):  # b heard a longer take-off first
        b.admit(s(k, (0, 0), (0, 0)), 0)
    ka = [a.admit(s(100 + k, (0, 0), (0, 0)), 10_000) for k in range(200)]
    kb = [b.admit(s(150 + k, (0, 0), (0, 0)), 15_000) for k in range(200)]
    assert ka == kb
    assert 0.2 < 1 - np.mean(ka) < 0.4
