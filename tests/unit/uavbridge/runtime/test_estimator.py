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


def test_kf_states_are_filterpys_bit_for_bit():
    """The filter is filterpy's KalmanFilter arithmetic with a shared covariance chain:
    the posterior state and covariance after every sample equal filterpy's exactly, for
    irregular sample times (dt 0, 100 ms, 300 ms ...) and two estimators on one chain."""
    from filterpy.kalman import KalmanFilter

    from uavbridge.runtime.estimator import KfConfig, _process_noise, _transition

    cfg = KfConfig()
    rng = np.random.default_rng(3)
    ref = KalmanFilter(dim_x=4, dim_z=4)
    ref.H = np.eye(4)
    ref.R = np.diag([cfg.pos_std_m ** 2] * 2 + [cfg.vel_std_m_s ** 2] * 2)
    ests = [NeighbourEstimator(cfg), NeighbourEstimator(cfg)]
    t_ms, last = 0, None
    for k in range(80):
        t_ms += int(rng.choice([0, 100, 100, 100, 200, 300]))
        z = rng.uniform(-300, 300, 4)
        smp = StateSample(2, k + 1, t_ms, 0, (float(z[0]), float(z[1])), (float(z[2]), float(z[3])), 0.0, 0.0)
        t = smp.stamp_s
        if last is None:
            ref.x, ref.P = z.copy(), ref.R.copy()
        else:
            dt = max(0.0, t - last)
            if dt > 0:
                ref.F, ref.Q = _transition(dt), _process_noise(dt, cfg.accel_std_m_s2)
                ref.predict()
            ref.update(z)
        last = t
        for e in ests:
            e.update(smp)
            assert e.x.tobytes() == ref.x.tobytes()
            assert e.P.tobytes() == ref.P.tobytes()
        p, v = ests[0].predict_to(t + 0.25)
        x = _transition((t + 0.25) - t) @ ref.x
        assert p.tobytes() == x[:2].tobytes() and v.tobytes() == x[2:].tobytes()


def test_filters_fed_the_same_sample_objects_share_each_update_bit_for_bit():
    """Every agent of a process hears the same sample object: the filters of one
    neighbour share the update (one posterior object) and it is the one a filter fed
    copies of the samples computes alone; a filter that missed a sample goes its own way
    (its state is a lone filter's of the samples it heard), and so does one fed copies."""
    import dataclasses

    rng = np.random.default_rng(5)
    samples = []
    t_ms = 0
    for k in range(60):
        t_ms += int(rng.choice([0, 100, 100, 300]))
        z = rng.uniform(-100, 100, 4)
        samples.append(StateSample(3, k + 1, t_ms, 0, (float(z[0]), float(z[1])), (float(z[2]), float(z[3])),
                                   0.0, 0.0))
    a, b, alone, gappy, gappy_alone = (NeighbourEstimator() for _ in range(5))
    for k, smp in enumerate(samples):
        a.update(smp)
        b.update(smp)
        alone.update(dataclasses.replace(smp))  # an equal sample, not the same object: computed anew
        if k != 20:
            gappy.update(smp)
            gappy_alone.update(dataclasses.replace(smp))
        assert a._post is b._post  # the update was made once
        assert a._post is not alone._post
        for e in (b, alone):
            assert e.x.tobytes() == a.x.tobytes() and e.P.tobytes() == a.P.tobytes()
        assert gappy.x.tobytes() == gappy_alone.x.tobytes() and gappy.P.tobytes() == gappy_alone.P.tobytes()
        if k >= 20:
            assert gappy._post is not a._post
        if k == 21:  # the missed sample shows (a longer interval): it did not borrow a's posterior
            assert gappy.P.tobytes() != a.P.tobytes()
        t = smp.stamp_s + 0.3
        for e in (b, alone):
            assert all(p.tobytes() == q.tobytes() for p, q in zip(e.predict_to(t), a.predict_to(t)))
    assert a.updates == b.updates == 60 and gappy.updates == 59
    pos, vel = a.predict_to(samples[-1].stamp_s)  # age 0: the sample, shared, so read-only
    assert pos is b.predict_to(samples[-1].stamp_s)[0] and not pos.flags.writeable and not vel.flags.writeable
