"""uavbridge/tools/late_followers.py's reading of a flight: the steps at which the leader
comes within each distance of its goal, and each follower's slot error then."""

import numpy as np

from uavbridge.tools import late_followers as lf


def test_error_marks_on_a_synthetic_final_approach():
    # the leader flies north at 10 m/s (1 m a step) onto its goal at x = 400; the follower's
    # slot is 10 m behind it, and the follower falls back 0.5 m a step from step 200 on
    T, arrival = 400, 399
    t = np.arange(T, dtype=float)
    off = np.array([[0.0, 0.0], [-10.0, 0.0]])
    pos = np.zeros((T, 2, 2))
    pos[:, 0, 0] = t + 1.0
    pos[:, 1, 0] = t + 1.0 - 10.0 - 0.5 * np.maximum(t - 200.0, 0.0)
    steps, err = lf.error_marks(pos, off, 0, np.array([400.0, 0.0]), arrival, arrival, (300.0, 120.0, 60.0))
    assert steps == {"300m": 99, "120m": 279, "60m": 339, "arrival": 399, "end": 399}
    assert err[steps["300m"], 1] == 0.0
    assert err[steps["120m"], 1] == 0.5 * (279 - 200)
    assert err[:, 0].max() == 0.0  # the leader is in its own slot
    # a leader that starts within a mark: the mark is its first step
    steps, _ = lf.error_marks(pos[250:], off, 0, np.array([400.0, 0.0]), arrival - 250, arrival - 250, (300.0,))
    assert steps["300m"] == 0
