"""Obstacle closing speeds estimated on board from successive OBSTACLE_DISTANCE scans."""

import numpy as np
import pytest

from uavbridge.config import DEFAULT
from uavbridge.models.obstacle_motion import ObstacleMotion
from uavbridge.models.sensor import distances_to_cm, perceive, scan_m
from uavbridge.models.world import World

DT = DEFAULT.kin.dt_s


def _world(center, vel):
    return World(centers_m=np.array([[center]], float), half_m=np.array([[15.0]]), kind=np.zeros((1, 1), int),
                 vel_m_s=np.array([[vel]], float), mask=np.ones((1, 1), bool),
                 arena_min_m=np.zeros((1, 2)), arena_max_m=np.full((1, 2), 600.0))


def _fly(obstacle_vel, vehicle_vel, steps=6):
    """Closing speeds the estimator reports, step by step, for one circle and one vehicle."""
    mem, out = ObstacleMotion(), []
    c, p = np.array([300.0, 330.0]), np.array([300.0, 280.0])
    for _ in range(steps):
        d = scan_m(p[None, None], _world(c, obstacle_vel), DEFAULT.sensor)
        rel, mask = perceive(distances_to_cm(d), DEFAULT.sensor)
        out.append(mem.update(rel, mask, p[None, None], DT, 3.0, 10.0, np.radians(2.5))[mask])
        c = c + np.asarray(obstacle_vel) * DT
        p = p + np.asarray(vehicle_vel) * DT
    return out


def test_static_obstacle_closes_at_zero_whatever_the_vehicle_does():
    for vel in ([0.0, 0.0], [3.0, 4.0], [0.0, 20.0], [-10.0, 5.0]):
        got = np.concatenate(_fly([0.0, 0.0], vel))
        assert np.all(got == 0.0), (vel, got)


@pytest.mark.parametrize("vehicle_vel", [[0.0, 0.0], [3.0, 4.0], [-5.0, 0.0]])
def test_mover_closing_in_is_measured(vehicle_vel):
    got = _fly([0.0, -5.0], vehicle_vel)  # 5 m/s straight at the vehicle (west)
    assert got[0].size and np.all(got[0] == 0.0)  # first scan: nothing to compare with
    for c in got[1:]:
        assert c.size == 1 and 4.4 <= c[0] <= 5.1  # less the noise floor, never more


def test_mover_flying_away_is_not_closing():
    got = np.concatenate(_fly([0.0, 5.0], [0.0, 0.0])[1:])
    assert np.all(got == 0.0)


def test_forget_starts_over():
    mem = ObstacleMotion()
    c, p = np.array([300.0, 330.0]), np.array([300.0, 280.0])
    for k in range(3):
        d = scan_m(p[None, None], _world(c + [0.0, -0.5 * k], [0.0, -5.0]), DEFAULT.sensor)
        rel, mask = perceive(distances_to_cm(d), DEFAULT.sensor)
        if k == 2:
            mem.forget()
        got = mem.update(rel, mask, p[None, None], DT, 3.0, 10.0)[mask]
        assert (got > 4.0).all() if k == 1 else (got == 0.0).all()


def test_closing_speed_on_the_perceived_prefix_equals_the_whole_arrays_bit_for_bit():
    """closing_speed matches only the columns up to the last point perceived in any row
    (now and in the last scan); the masked tail must change nothing, not even a bit."""
    from uavbridge.models.obstacle_motion import _closing_speed, closing_speed
    rng = np.random.default_rng(3)
    for trial in range(60):
        k, kp = rng.integers(0, 9), rng.integers(0, 9)
        shape = (int(rng.integers(1, 4)), int(rng.integers(1, 4)))
        rel = rng.normal(0.0, 6.0, shape + (12, 2))
        mask = np.zeros(shape + (12,), bool)
        mask[..., :k] = rng.random(shape + (int(k),)) < 0.7  # perceived points, then a masked tail
        pos = rng.normal(0.0, 20.0, shape + (2,))
        prev_pos = pos - rng.normal(0.0, 0.4, shape + (2,))
        prev_world = prev_pos[..., None, :] + rel + rng.normal(0.0, 0.3, rel.shape)
        prev_mask = np.zeros(shape + (12,), bool)
        prev_mask[..., :kp] = rng.random(shape + (int(kp),)) < 0.7
        args = (rel, mask, pos, prev_world, prev_mask, prev_pos, 0.1, 3.0, 10.0, 0.0436)
        got, whole = closing_speed(*args), _closing_speed(*args)
        assert got.shape == whole.shape and got.dtype == whole.dtype
        assert got.tobytes() == whole.tobytes(), trial
