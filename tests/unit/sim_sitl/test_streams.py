"""The SITL's telemetry streams without sockets: which streams a link sends at a step
(VehicleLink.due) and the frames of the low-rate status streams."""

from __future__ import annotations

import random

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl import server as S
from sim_sitl.config import LOCKSTEP, SitlConfig
from sim_sitl.server import LOCKSTEP_TRIO, STREAM_ORDER, SitlServer, VehicleLink
from uavbridge.config import UINT16_MAX
from uavbridge.scenario import builtin


def _server(**kw) -> SitlServer:
    return SitlServer(SitlConfig(n_vehicles=2, gcs_port=None, **kw), builtin("several"))


def _naive_due(link: VehicleLink, k: int, lock: bool) -> tuple[str, ...]:
    """The rule as written before the schedule was kept: every name, in order."""
    out = []
    for name in STREAM_ORDER:
        every = link.every_steps.get(name, 0)
        forced = lock and link.kind == "api" and name in LOCKSTEP_TRIO
        if forced or (every and k % every == 0):
            out.append(name)
    return tuple(out)


@pytest.mark.parametrize("kind", ["api", "gcs"])
def test_due_streams_follow_the_rates_through_rate_changes(kind):
    srv = _server(clock=LOCKSTEP)
    v = srv.vehicles[0]
    link = VehicleLink(srv, v, kind, None)
    rng = random.Random(3)
    dt = srv.kin.dt_s
    for rnd in range(12):
        for k in range(0, 230):
            for lock in (False, True):
                assert link.due(k, lock) == _naive_due(link, k, lock), (rnd, k, lock)
        # a SET_MESSAGE_INTERVAL-like change: 0 Hz (off), a slow odd rate, faster than the step
        name = rng.choice(STREAM_ORDER)
        hz = rng.choice([0.0, 10.0, 3.3, 0.7, 0.13, 25.0, 1 / (dt * 997), 1 / (dt * 1009)])
        link.set_rate(name, hz, dt)
        if rnd == 8:
            link.reset_rates()


def test_due_streams_with_a_common_period_too_long_to_keep():
    srv = _server()
    link = VehicleLink(srv, srv.vehicles[0], "api", None)
    dt = srv.kin.dt_s
    link.set_rate("SYS_STATUS", 1 / (dt * 997), dt)
    link.set_rate("BATTERY_STATUS", 1 / (dt * 1009), dt)  # lcm with 997: over DUE_PERIOD_MAX
    for k in list(range(0, 50)) + [997, 1009, 997 * 1009, 997 * 1009 + 20]:
        assert link.due(k, False) == _naive_due(link, k, False)
    assert not link._due  # nothing kept


class _Tx:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data, addr) -> None:
        self.sent.append(bytes(data))

    def is_closing(self) -> bool:
        return False


@pytest.mark.parametrize("name", ["SYS_STATUS", "EXTENDED_SYS_STATE", "FENCE_STATUS", "BATTERY_STATUS"])
def test_status_stream_frames_are_pymavlinks(name):
    """The frame _send_stream writes is the one pymavlink's ``<message>_send`` writes
    with the stream's fields (its defaults for the extension fields)."""
    srv = _server()
    v = srv.vehicles[0]
    link = VehicleLink(srv, v, "api", ("127.0.0.1", 9))
    link.transport = _Tx()
    v.fence.update(True, 1234)  # a breach: non-zero fence fields
    link.mav.seq = 77
    srv._send_stream(link, 0, name)
    got = link.transport.sent
    ref_out: list[bytes] = []
    from uavbridge.mavlink import protocol as P

    ref = P.new_codec(ref_out.append, v.sysid, 1)
    ref.seq = 77
    if name == "SYS_STATUS":
        health = S.SENSORS | (S.PREARM if v.prearm_ok() or v.armed else 0) | (0 if v.fence.breached else S.GEOFENCE)
        ref.sys_status_send(S.SENSORS | S.PREARM | S.GEOFENCE, S.SENSORS | S.PREARM | S.GEOFENCE, health, 100, 16200,
                            500, 90, 0, 0, 0, 0, 0, 0)
    elif name == "EXTENDED_SYS_STATE":
        ref.extended_sys_state_send(mavlink2.MAV_VTOL_STATE_UNDEFINED, v.landed_state())
    elif name == "FENCE_STATUS":
        ref.fence_status_send(**v.fence.status_fields())
    else:
        ref.battery_status_send(0, mavlink2.MAV_BATTERY_FUNCTION_ALL, mavlink2.MAV_BATTERY_TYPE_LIPO, 2500,
                                [4050] * 4 + [UINT16_MAX] * 6, 500, -1, -1, 90)
    assert got == ref_out and len(got) == 1
    assert link.mav.seq == ref.seq == 78
