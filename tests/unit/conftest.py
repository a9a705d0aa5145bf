"""Shared fixtures of the unit tests: the default configuration and a world factory."""

from __future__ import annotations

import pytest
from unit_worlds import make_world

from uavbridge.config import DEFAULT, Config


@pytest.fixture
def cfg() -> Config:
    return DEFAULT


@pytest.fixture
def world_of():
    """Factory: world_of([("circle", (x, y), r), ("square", (x, y), half_side)])."""
    return make_world
