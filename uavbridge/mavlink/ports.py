"""Free loopback ports: one UDP or TCP port, or a PX4-style block (base + i).

The one home of these helpers: the flight (SITL API block, GCS port, Zenoh endpoints of
``--processes``) and the benchmarks use them. A port found free can be taken by another
process before it is bound again: callers bind soon after."""

from __future__ import annotations

import random
import socket


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now (a Zenoh ``tcp/`` endpoint)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def free_port_block(n: int, host: str = "127.0.0.1", tries: int = 200) -> int:
    """A base B such that UDP ports B+1..B+n are free on ``host`` right now.

    Raises OSError when no such block is found in ``tries`` attempts."""
    rng = random.Random()
    for _ in range(tries):
        base = rng.randrange(20000, 60000 - n)
        socks = []
        try:
            for i in range(1, n + 1):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no free block of {n} UDP ports on {host}")
