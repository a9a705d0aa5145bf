"""Free loopback ports: one UDP or TCP port, a block, or a whole SITL port plan.

The one home of these helpers: the flight (the SITL's port plan, Zenoh endpoints of
``--processes``), the benchmarks and the tests use them. A port found free can be taken by another
process before it is bound again: callers bind soon after."""

from __future__ import annotations

import contextlib
import random
import socket

from uavbridge.mavlink.endpoints import ARDUPILOT, PX4, PortPlan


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


#: where a free plan's ports are looked for: below the kernel's ephemeral range when the
#: plan fits there (a socket bound to port 0 elsewhere can then never take one of them
#: between this search and the SITL's bind), else anywhere in this range
FREE_PLAN_RANGE = (10000, 60000)
EPHEMERAL_RANGE_FILE = "/proc/sys/net/ipv4/ip_local_port_range"


def _plan_range(span: int) -> tuple[int, int]:
    lo, hi = FREE_PLAN_RANGE
    try:
        with open(EPHEMERAL_RANGE_FILE) as f:
            eph_lo = int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return lo, hi
    return (lo, eph_lo) if eph_lo - lo > 2 * span else (lo, hi)


def free_port_plan(autopilot: str, n: int, host: str = "127.0.0.1", tries: int = 200) -> PortPlan:
    """The personality's port plan for ``n`` vehicles moved to where every one of its
    ports (UDP and TCP) is free on ``host`` right now (same layout as the defaults).

    Raises OSError when no such plan is found in ``tries`` attempts."""
    plan = PortPlan.default(autopilot, n, host)
    ports = plan.udp_ports() + plan.tcp_ports()
    lo, hi = _plan_range(max(ports) - min(ports))
    # never the stacks' own ports (a stock client or SITL on this machine may use them)
    stock = {p for ap in (PX4, ARDUPILOT) for p in PortPlan.default(ap, n, host).udp_ports()}
    stock_tcp = {p for ap in (PX4, ARDUPILOT) for p in PortPlan.default(ap, n, host).tcp_ports()}
    rng = random.Random()
    for _ in range(tries):
        cand = plan.shifted(rng.randrange(lo - min(ports), hi - max(ports)))
        if stock.intersection(cand.udp_ports()) or stock_tcp.intersection(cand.tcp_ports()):
            continue
        if _all_free(host, cand.udp_ports(), socket.SOCK_DGRAM) and _all_free(host, cand.tcp_ports(), socket.SOCK_STREAM):
            return cand
    raise OSError(f"no free {autopilot} port plan for {n} vehicles on {host}")


def _all_free(host: str, ports: list[int], kind: int) -> bool:
    with contextlib.ExitStack() as stack:
        for p in ports:
            s = stack.enter_context(socket.socket(socket.AF_INET, kind))
            try:
                s.bind((host, p))
            except OSError:
                return False
    return True
