"""The TD3-APF reward, eqs 25-28: every constant in :class:`RewardConfig`, each with its equation.

r_t = r_prog + r_risk + r_stag + r_smooth + r_term                       (eq 25)

* r_prog  = λ1 (d_{t-1} − d_t) − λ_time                                  (eq 26)
* r_risk  = −λ_in  (1 + (R_in − ρ)/R_in)        if ρ < R_in  (hazard)    (eq 27)
            −λ_out (R_out − ρ)/(R_out − R_in)   if R_in ≤ ρ < R_out (warning)
            0                                   otherwise
  with ρ the nearest *perceived* obstacle distance, R_out = 50 m, R_in = 30 m (Table II).
* r_stag  = −λ_stag once when the sliding-window stagnation detector switches on
  (a single heavy penalty per stagnation, re-armed when it switches off)
* r_smooth = −λ_dir ‖a_t − a_{t−1}‖²                                      (eq 28)
* r_term  = +R_goal on success, −R_coll on collision, −R_oob out of bounds, −R_timeout
  at the step limit (a truncation, still bootstrapped by TD3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uavbridge.models.metrics import COLLISION, OUT_OF_BOUNDS, SUCCESS, TIMEOUT


@dataclass(frozen=True)
class RewardConfig:
    lambda_progress: float = 0.2  # eq 26 λ1, per metre of progress toward the goal
    lambda_time: float = 0.05  # eq 26 λ_time, per step
    warning_range_m: float = 50.0  # eq 27 R_out (Table II warning range)
    hazard_range_m: float = 30.0  # eq 27 R_in (Table II hazardous action range)
    lambda_warning: float = 0.05  # eq 27 λ_out, max penalty per step in the warning zone
    lambda_hazard: float = 0.25  # eq 27 λ_in, per step in the hazard zone (doubles at contact)
    stag_window_steps: int = 30  # eq 25 r_stag sliding window (same as EscapeConfig)
    stag_min_progress_m: float = 6.0  # eq 25 r_stag: stuck if net displacement < this
    lambda_stag: float = 10.0  # eq 25 r_stag single heavy penalty
    lambda_dir: float = 0.05  # eq 28 λ_dir smoothness
    reward_goal: float = 50.0  # terminal, success
    penalty_collision: float = 50.0  # terminal, collision
    penalty_oob: float = 50.0  # terminal, out of bounds
    penalty_timeout: float = 10.0  # truncation at the step limit

    def __post_init__(self) -> None:
        if not 0 < self.hazard_range_m < self.warning_range_m:
            raise ValueError("need 0 < hazard_range_m < warning_range_m")
        if self.stag_window_steps < 2:
            raise ValueError("stag_window_steps must be >= 2")


def progress_term(cfg: RewardConfig, d_prev_m: np.ndarray, d_now_m: np.ndarray) -> np.ndarray:
    """eq 26."""
    return cfg.lambda_progress * (np.asarray(d_prev_m) - np.asarray(d_now_m)) - cfg.lambda_time


def risk_term(cfg: RewardConfig, rho_m: np.ndarray) -> np.ndarray:
    """eq 27, dual threshold; rho_m = inf when nothing is perceived."""
    rho = np.asarray(rho_m, dtype=float)
    r_in, r_out = cfg.hazard_range_m, cfg.warning_range_m
    safe = np.where(np.isfinite(rho), rho, r_out)
    hazard = -cfg.lambda_hazard * (1.0 + (r_in - safe) / r_in)
    warning = -cfg.lambda_warning * (r_out - safe) / (r_out - r_in)
    return np.where(safe < r_in, hazard, np.where(safe < r_out, warning, 0.0))


def stagnation_term(cfg: RewardConfig, onset: np.ndarray) -> np.ndarray:
    """eq 25 r_stag: −λ_stag where the detector has just switched on."""
    return np.where(np.asarray(onset, bool), -cfg.lambda_stag, 0.0)


def smoothness_term(cfg: RewardConfig, action: np.ndarray, prev_action: np.ndarray) -> np.ndarray:
    """eq 28."""
    d = np.asarray(action, dtype=float) - np.asarray(prev_action, dtype=float)
    return -cfg.lambda_dir * np.sum(d * d, axis=-1)


def terminal_term(cfg: RewardConfig, outcome: np.ndarray) -> np.ndarray:
    o = np.asarray(outcome)
    return np.select([o == SUCCESS, o == COLLISION, o == OUT_OF_BOUNDS, o == TIMEOUT],
                     [cfg.reward_goal, -cfg.penalty_collision, -cfg.penalty_oob, -cfg.penalty_timeout], 0.0)


def reward(cfg: RewardConfig, d_prev_m: np.ndarray, d_now_m: np.ndarray, rho_m: np.ndarray, stag_onset: np.ndarray,
           action: np.ndarray, prev_action: np.ndarray, outcome: np.ndarray) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """eq 25: total (B,) and each term (B,)."""
    terms = {
        "progress": progress_term(cfg, d_prev_m, d_now_m),
        "risk": risk_term(cfg, rho_m),
        "stagnation": stagnation_term(cfg, stag_onset),
        "smoothness": smoothness_term(cfg, action, prev_action),
        "terminal": terminal_term(cfg, outcome),
    }
    return sum(terms.values()), terms


__all__ = ["RewardConfig", "reward", "progress_term", "risk_term", "stagnation_term", "smoothness_term", "terminal_term"]
