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
