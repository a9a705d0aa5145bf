"""World builders shared by the unit tests (a plain module: conftest modules are not importable)."""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, settings

from uavbridge.models.world import CIRCLE, SQUARE, World

#: hypothesis settings of the unit property tests, applied per test (not a global profile,
#: which would change other folders' property tests in the same session). The fixtures
#: they use are immutable (a frozen config, a pure factory).
PROPERTY = settings(deadline=None, max_examples=150,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def make_world(obstacles: list, arena_m: tuple[float, float] = (600.0, 600.0),
               velocities: list[tuple[float, float]] | None = None) -> World:
    """One world (B = 1) from (shape, (x_north, y_east), half size) triples; half size is
    a circle's radius or half a square's side."""
    m = len(obstacles)
    vel = np.zeros((1, m, 2)) if velocities is None else np.asarray(velocities, float).reshape(1, m, 2)
    return World(
        centers_m=np.array([c for _, c, _ in obstacles], float).reshape(1, m, 2),
        half_m=np.array([h for _, _, h in obstacles], float).reshape(1, m),
        kind=np.array([CIRCLE if s == "circle" else SQUARE for s, _, _ in obstacles], np.int8).reshape(1, m),
        vel_m_s=vel,
        mask=np.ones((1, m), bool),
        arena_max_m=np.array([arena_m], float),
    )
