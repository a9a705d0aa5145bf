"""Finding free UDP ports on loopback for the PX4-style port convention (base + i)."""

from __future__ import annotations

import random
import socket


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
