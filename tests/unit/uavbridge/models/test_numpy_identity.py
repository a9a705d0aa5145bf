"""The pipeline's cheaper numpy forms give numpy's own bits (docs/performance.md, eighth pass).

Each rewrite of a model's numpy call must not change a result by a bit (the offline
figures and the lockstep flights are compared bit for bit): these tests compare each form
with the call it replaced on values that tell the orders of a sum apart (signed zeros,
infinities, tiny and huge magnitudes), and the safety filter's early return with its full
path (the same rows in a batch that takes the full path).
"""

from __future__ import annotations

import numpy as np
import pytest

from uavbridge.config import MULTICOPTER, KinematicsConfig, SafetyConfig
from uavbridge.models.kinematics import norm
from uavbridge.models.safety import safety_filter

SPECIAL = np.array([0.0, -0.0, 1.5, -2.25, 1e-310, -1e-310, 1e200, -1e200, np.inf, -np.inf, 3.0, 1e-160])


def _bits(a) -> tuple:
    a = np.asarray(a)
    return a.dtype.str, a.shape, np.ascontiguousarray(a).tobytes()


def _samples(rng: np.random.Generator, shape: tuple[int, ...]) -> list[np.ndarray]:
    return [rng.choice(SPECIAL, size=shape),
            rng.normal(size=shape) * 10.0 ** rng.integers(-150, 150, size=shape)]


@pytest.mark.parametrize("shape", [(2,), (1, 2), (5, 2), (200, 6, 36, 2), (1, 1, 36, 2), (3, 45, 2), (4, 3),
                                   (7, 1, 1, 2)])
def test_norm_is_numpys_norm_bit_for_bit(shape):
    rng = np.random.default_rng(len(shape) * 100 + shape[-1])
    for x in _samples(rng, shape) + [np.moveaxis(rng.normal(size=(shape[-1],) + shape[:-1]), 0, -1)]:
        for keepdims in (False, True):
            with np.errstate(all="ignore"):
                want, got = np.linalg.norm(x, axis=-1, keepdims=keepdims), norm(x, keepdims=keepdims)
            assert type(got) is type(want) and _bits(got) == _bits(want)
    assert _bits(norm(np.array([[3, 4]]))) == _bits(np.linalg.norm(np.array([[3, 4]]), axis=-1))  # ints: as floats


def _scenes(rng: np.random.Generator, b: int) -> tuple[np.ndarray, ...]:
    """b rows, each a vehicle with points and other vehicles around it at every range: some
    far (the filter returns at once), some near (it brakes or turns)."""
    state = np.c_[rng.uniform(-50, 50, (b, 2)), rng.uniform(0, 2 * np.pi, b), rng.uniform(0, 25.0, b)]
    cmd = rng.uniform(-8.0, 8.0, (b, 2))
    reach = rng.choice([8.0, 25.0, 60.0, 400.0], size=(b, 1, 1))
    rel = rng.uniform(-1, 1, (b, 6, 2)) * reach
    mask = rng.random((b, 6)) < 0.8
    p_o = state[:, None, :2] + rng.uniform(-1, 1, (b, 3, 2)) * reach
    v_o = rng.uniform(-25, 25, (b, 3, 2))
    return state, cmd, rel, mask, p_o, v_o, rng.random((b, 3)) < 0.8


@pytest.mark.parametrize("airframe", ["unicycle", MULTICOPTER])
def test_safety_filter_rows_alone_equal_the_batch(airframe):
    # a row alone whose nominal is safe returns at once; in a batch with rows the filter
    # changes it goes the whole way (candidates, pick, `keep`): the same bits either way
    kin, sf = KinematicsConfig(airframe=airframe), SafetyConfig()
    rng = np.random.default_rng(11)
    state, cmd, rel, mask, p_o, v_o, o_mask = _scenes(rng, 48)
    accel = rng.uniform(-3, 3, (48, 2)) if airframe == MULTICOPTER else None
    closing = np.where(rng.random((48, 6)) < 0.3, rng.uniform(0, 10, (48, 6)), 0.0) if accel is not None else None
    batch = safety_filter(state, cmd, kin, sf, rel, mask, p_o, v_o, o_mask, accel_m_s2=accel,
                          obs_closing_m_s=closing)
    touched = np.any(batch != cmd, axis=-1)
    assert 0 < touched.sum() < 48  # both kinds of row are in the batch
    for i in range(48):
        one = safety_filter(state[i:i + 1], cmd[i:i + 1], kin, sf, rel[i:i + 1], mask[i:i + 1], p_o[i:i + 1],
                            v_o[i:i + 1], o_mask[i:i + 1], accel_m_s2=None if accel is None else accel[i:i + 1],
                            obs_closing_m_s=None if closing is None else closing[i:i + 1])
        assert _bits(one[0]) == _bits(batch[i]), i
