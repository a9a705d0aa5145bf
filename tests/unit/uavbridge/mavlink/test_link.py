"""The link's pure parts (uavbridge.mavlink.link): URL parsing. The link over loopback is
in tests/integration/test_mavlink_link*.py."""

from __future__ import annotations

import pytest

from uavbridge.mavlink.link import parse_url


def test_parse_url():
    assert parse_url("udpin:127.0.0.1:14541") == ("in", "127.0.0.1", 14541)
    assert parse_url("udpout:127.0.0.1:5") == ("out", "127.0.0.1", 5)
    assert parse_url("udp:10.0.0.2:14550") == ("out", "10.0.0.2", 14550)
    assert parse_url("tcp:127.0.0.1:5760") == ("tcp", "127.0.0.1", 5760)  # ArduPilot SITL, MAVProxy's form
    assert parse_url("tcpout://127.0.0.1:5770") == ("tcp", "127.0.0.1", 5770)  # MAVSDK's form
    assert parse_url("udpin://0.0.0.0:14540") == ("in", "0.0.0.0", 14540)
    for bad in ("serial:/dev/ttyUSB0:57600", "udpin:127.0.0.1", "udpin:127.0.0.1:99999", "udpin:h:p", "tcp::5760"):
        with pytest.raises(ValueError):
            parse_url(bad)
