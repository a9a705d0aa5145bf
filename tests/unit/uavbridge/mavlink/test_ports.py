"""Free loopback ports (uavbridge.mavlink.ports): a whole port plan found free."""

from __future__ import annotations

import socket

import pytest

from uavbridge.mavlink.endpoints import PortPlan
from uavbridge.mavlink.ports import free_port_plan


@pytest.mark.parametrize("autopilot,n", [("px4", 1), ("px4", 12), ("ardupilot", 3)])
def test_free_port_plan_is_the_default_layout_on_free_ports(autopilot, n):
    p = free_port_plan(autopilot, n)
    d = PortPlan.default(autopilot, n)
    offset = p.api_port_base - d.api_port_base
    assert offset != 0 and p == d.shifted(offset)
    socks = []
    try:  # every port of it can be bound right now
        for port in p.udp_ports():
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind(("127.0.0.1", port))
        for port in p.tcp_ports():
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            socks.append(s)
            s.bind(("127.0.0.1", port))
    finally:
        for s in socks:
            s.close()


def test_a_busy_port_is_never_handed_out(monkeypatch):
    from uavbridge.mavlink import ports

    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    port = busy.getsockname()[1]
    d = PortPlan.default("px4", 1)
    offsets = iter([port - d.api_port_base, port - d.api_port_base + 7])  # the first candidate hits it
    monkeypatch.setattr(ports.random.Random, "randrange", lambda self, a, b: next(offsets))
    try:
        p = ports.free_port_plan("px4", 1)
        assert port not in p.udp_ports() and p.api_port_base == port + 7
    finally:
        busy.close()


@pytest.mark.parametrize("autopilot,n", [("px4", 6), ("ardupilot", 6), ("px4", 250)])
def test_free_plans_avoid_the_stock_ports_and_the_ephemeral_range(autopilot, n):
    from uavbridge.mavlink import ports

    stock = set(PortPlan.default("px4", n).udp_ports()) | set(PortPlan.default("ardupilot", n).udp_ports())
    lo, hi = ports._plan_range(1)
    for _ in range(20):
        p = free_port_plan(autopilot, n)
        assert not stock & set(p.udp_ports()) and 5760 not in p.tcp_ports()
        assert all(lo <= x < hi for x in p.udp_ports() + p.tcp_ports())
    try:
        with open(ports.EPHEMERAL_RANGE_FILE) as f:
            eph_lo = int(f.read().split()[0])
    except OSError:
        return
    assert hi <= eph_lo  # a kernel-chosen port (bind to 0) can never take one of them
