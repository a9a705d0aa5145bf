"""Shared fixtures of the unit tests: the default configuration and a world factory."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, settings
from unit_worlds import make_world

from uavbridge.config import DEFAULT, Config

# The fixtures the property tests use are immutable (a frozen config, a pure factory).
settings.register_profile("unit", deadline=None, max_examples=150,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.load_profile("unit")


@pytest.fixture
def cfg() -> Config:
    return DEFAULT


@pytest.fixture
def world_of():
    """Factory: world_of([("circle", (x, y), r), ("square", (x, y), half_side)])."""
    return make_world
