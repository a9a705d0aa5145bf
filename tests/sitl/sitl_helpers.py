"""Helpers shared by the SITL tests (imported as ``sitl_helpers``; pytest puts this
folder on sys.path)."""

from __future__ import annotations

import contextlib
import random
import socket

from uavbridge.scenario import Obstacle, Scenario


def free_udp_port() -> int:
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_DGRAM)) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_block(n: int) -> int:
    """A base port B such that B+1..B+n are free UDP ports on loopback right now."""
    for _ in range(200):
        base = random.randint(20000, 60000 - n)
        socks = []
        try:
            for p in range(base + 1, base + n + 1):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port block")


def open_scenario(**kw) -> Scenario:
    """An obstacle-free 600 m arena, start in the middle (nothing to hit in the legs)."""
    base = dict(name="test-open", arena_m=(600.0, 600.0), start_m=(300.0, 300.0), goal_m=(550.0, 550.0),
                start_heading_rad=0.0)
    base.update(kw)
    return Scenario(**base)


def wall_scenario() -> Scenario:
    """One circle 30 m north of the start (for collision and OBSTACLE_DISTANCE tests)."""
    return open_scenario(obstacles=(Obstacle("circle", (330.0, 300.0), 10.0),))
