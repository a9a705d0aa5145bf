import numpy as np
import pytest

from uavbridge.models.metrics import COLLISION, OUT_OF_BOUNDS, RUNNING, SUCCESS, TIMEOUT

from policies.reward import (RewardConfig, progress_term, reward, risk_term, smoothness_term, stagnation_term,
                             terminal_term)

C = RewardConfig(lambda_progress=0.5, lambda_time=0.1, lambda_warning=0.2, lambda_hazard=1.0, lambda_stag=7.0,
                 lambda_dir=0.3, reward_goal=40.0, penalty_collision=30.0, penalty_oob=20.0, penalty_timeout=5.0)


def test_progress_eq26():
    # 0.5 * (100 - 98) - 0.1 = 0.9 ; moving away 3 m: 0.5 * -3 - 0.1 = -1.6
    assert progress_term(C, np.array([100.0, 50.0]), np.array([98.0, 53.0])) == pytest.approx([0.9, -1.6])


def test_risk_eq27_dual_threshold():
    rho = np.array([np.inf, 60.0, 50.0, 40.0, 30.0, 15.0, 0.0])
    # warning zone [30, 50): -0.2 (50 - rho) / 20 ; hazard (< 30): -1.0 (1 + (30 - rho) / 30)
    expect = [0.0, 0.0, 0.0, -0.1, -0.2, -1.5, -2.0]  # 30 m is still the warning zone
    assert risk_term(C, rho) == pytest.approx(expect)


def test_stagnation_single_heavy_penalty():
    assert stagnation_term(C, np.array([True, False])) == pytest.approx([-7.0, 0.0])


def test_smoothness_eq28():
    a = np.array([[1.0, 0.0, 0.5, -0.5]])
    b = np.array([[0.0, 0.0, 0.0, 0.5]])
    # |a - b|^2 = 1 + 0.25 + 1 = 2.25 -> -0.3 * 2.25
    assert smoothness_term(C, a, b) == pytest.approx([-0.675])


def test_terminal_terms():
    o = np.array([RUNNING, SUCCESS, COLLISION, OUT_OF_BOUNDS, TIMEOUT])
    assert terminal_term(C, o) == pytest.approx([0.0, 40.0, -30.0, -20.0, -5.0])


def test_total_is_sum_of_terms():
    r, terms = reward(C, np.array([10.0]), np.array([9.0]), np.array([40.0]), np.array([True]),
                      np.zeros((1, 4)), np.ones((1, 4)), np.array([SUCCESS]))
    # 0.4 - 0.1 - 7 - 1.2 + 40
    assert r == pytest.approx([0.4 - 0.1 - 7.0 - 1.2 + 40.0])
    assert set(terms) == {"progress", "risk", "stagnation", "smoothness", "terminal"}


def test_config_validates():
    with pytest.raises(ValueError):
        RewardConfig(hazard_range_m=60.0)
