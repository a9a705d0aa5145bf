"""Helpers for the hostile-MAVLink and signing fault tests (imported as ``mav_helpers``):
socket-free SITL and link harnesses, frame builders and state snapshots that a hostile
frame must leave unchanged."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as M

from sim_sitl.config import SitlConfig
from sim_sitl.server import SitlServer, VehicleLink
from uavbridge.mavlink import protocol as P
from uavbridge.scenario import Scenario

#: the values a hostile sender puts in float fields (float32 on the wire: 1e38 and 3.4e38 stay finite)
HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38)
GCS_SYSID, GCS_COMP = 255, 190
REFUSALS = (M.MAV_RESULT_DENIED, M.MAV_RESULT_FAILED, M.MAV_RESULT_UNSUPPORTED, M.MAV_RESULT_TEMPORARILY_REJECTED)


def open_scenario() -> Scenario:
    return Scenario(name="hostile-open", arena_m=(600.0, 600.0), start_m=(300.0, 300.0), goal_m=(550.0, 550.0),
                    start_heading_rad=0.0)


def frame(msg, sysid: int = GCS_SYSID, comp: int = GCS_COMP, key: bytes | None = None, stamp: int | None = None,
          link_id: int = 0) -> bytes:
    """One MAVLink 2 frame with a valid CRC (and a signature with ``key``)."""
    mav = M.MAVLink(None, srcSystem=sysid, srcComponent=comp)
    if key is not None:
        P.setup_signing(mav, key, link_id=link_id, timestamp_10us=stamp)
    return bytes(msg.pack(mav))


@dataclass
class OfflineSitl:
    """A SITL with no sockets: datagrams go straight into a vehicle link's receive path and
    what the vehicle sends is captured (per link) for decoding."""

    srv: SitlServer
    sent: dict[tuple[int, str], list[bytes]] = field(default_factory=dict)

    def link(self, sysid: int = 1, kind: str = "api") -> VehicleLink:
        api, gcs = self.srv.links[sysid - 1]
        return api if kind == "api" else gcs  # type: ignore[return-value]

    def feed(self, data: bytes, sysid: int = 1, kind: str = "api") -> None:
        self.link(sysid, kind).on_datagram(data, ("127.0.0.1", 40000))

    def replies(self, sysid: int = 1, kind: str = "api") -> list:
        """Decode and clear what link (sysid, kind) sent."""
        raw = self.sent.get((sysid, kind), [])
        mav = P.new_codec(lambda b: None, GCS_SYSID, GCS_COMP)
        rx = P.RxCounters()
        out = []
        for chunk in raw:
            out += P.parse_datagram(mav, chunk, rx)
        raw.clear()
        return out

    def acks(self, sysid: int = 1, kind: str = "api") -> list:
        return [m for m in self.replies(sysid, kind) if m.get_type() == "COMMAND_ACK"]

    def steps(self, n: int) -> None:
        for _ in range(n):
            self.srv.step()
            self.srv._emit_step()


def offline_sitl(n: int = 1, *, autopilot: str = "px4", clock: str = "realtime", key: bytes | None = None,
                 state: str = "ground") -> OfflineSitl:
    """``state``: "ground" (disarmed), "armed" (on the ground), "offboard" (airborne at
    3 m under setpoint control, flying 1 m/s north with a 0.1 rad/s yaw rate)."""
    cfg = SitlConfig(n_vehicles=n, autopilot=autopilot, clock=clock, signing_key=key)  # its ports are never bound
    srv = SitlServer(cfg, open_scenario())
    off = OfflineSitl(srv)
    for v in srv.vehicles:
        links = []
        for kind, dest in (("api", ("127.0.0.1", 9)), ("gcs", ("127.0.0.1", 10))):
            link = VehicleLink(srv, v, kind, dest)
            box = off.sent.setdefault((v.sysid, kind), [])
            link._sendto = box.append  # type: ignore[method-assign]
            links.append(link)
        srv.links.append((links[0], links[1]))
    if state in ("armed", "offboard"):
        for v in srv.vehicles:
            assert v.arm(True, False, srv.now_s) == M.MAV_RESULT_ACCEPTED
    if state == "offboard":
        for v in srv.vehicles:
            if autopilot == "ardupilot":
                assert v.set_mode_by_name("guided", srv.now_s) == M.MAV_RESULT_ACCEPTED
            assert v.takeoff(3.0, srv.now_s) == M.MAV_RESULT_ACCEPTED
        off.steps(12)
        for v in srv.vehicles:
            assert v.phase == "air"
            sp = M.MAVLink_set_position_target_local_ned_message(
                srv.time_boot_ms, v.sysid, 1, M.MAV_FRAME_LOCAL_NED, P.TYPEMASK_VELOCITY_YAW_RATE,
                0, 0, 0, 1.0, 0.0, 0.0, 0, 0, 0, 0, 0.1)
            off.feed(frame(sp, key=key), v.sysid)
            if autopilot == "px4":
                assert v.set_mode_by_name("offboard", srv.now_s) == M.MAV_RESULT_ACCEPTED
        off.steps(3)
        for v in srv.vehicles:
            off.feed(frame(M.MAVLink_set_position_target_local_ned_message(
                srv.time_boot_ms, v.sysid, 1, M.MAV_FRAME_LOCAL_NED, P.TYPEMASK_VELOCITY_YAW_RATE,
                0, 0, 0, 1.0, 0.0, 0.0, 0, 0, 0, 0, 0.1), key=key), v.sysid)
            assert v.under_setpoint_control(srv.now_s)
    for k in off.sent:
        off.sent[k].clear()
    for v in srv.vehicles:
        v.statustext.clear()
    return off


_VEHICLE_SKIP = {"counters", "statustext"}


def sitl_snapshot(srv: SitlServer) -> dict:
    """Everything a hostile frame must not change (counters and queued texts excepted:
    refusals are counted and may say why). ``reply_to`` is left out on purpose: any
    decodable frame from a new address makes the vehicle copy its replies there (clients
    that do not listen on the convention port); signing is what keeps strangers out."""
    vehicles = []
    for v in srv.vehicles:
        d = {k: (dict(val) if isinstance(val, dict) else val) for k, val in vars(v).items() if k not in _VEHICLE_SKIP}
        vehicles.append(d)
    return {
        "vehicles": vehicles,
        "state": srv.state.tolist(),
        "last_cmd": srv.physics.last_cmd.tolist(),
        "step": srv.step_index,
        "lockstep": dict(srv.attachment),
        "stragglers": sorted(srv._straggling),
        "rates": [(dict(a.every_steps), dict(g.every_steps) if g else None) for a, g in srv.links],
        "world": [np.asarray(x).tolist() for x in vars(srv.world).values() if isinstance(x, np.ndarray)],
    }


def assert_same(before: dict, after: dict, what: str) -> None:
    if before != after:
        diff = _diff(before, after)
        raise AssertionError(f"{what} changed state: {diff}")


def _diff(a, b, path: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if a.get(k) != b.get(k):
                return _diff(a.get(k), b.get(k), f"{path}.{k}")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return _diff(x, y, f"{path}[{i}]")
    return f"{path}: {a!r} -> {b!r}"


def assert_sane(srv: SitlServer) -> None:
    """Finite state everywhere, and the world still steps."""
    assert np.all(np.isfinite(srv.state))
    for v in srv.vehicles:
        assert math.isfinite(v.down_m) and all(math.isfinite(x) for x in v.params.values())
        if v.setpoint is not None:
            assert all(math.isfinite(x) for x in v.setpoint.vel_m_s)
    k = srv.step_index
    srv.step()
    assert srv.step_index == k + 1 and np.all(np.isfinite(srv.state))


def link_snapshot(link) -> dict:
    """A :class:`MavlinkLink`'s vehicle-facing state (counters excepted)."""
    scan = link.latest_scan
    return {
        "latest": link.latest,
        "scan": None if scan is None else (scan.time_usec, tuple(scan.distances_cm.tolist()), scan.increment_deg,
                                            scan.angle_offset_deg, scan.min_distance_cm, scan.max_distance_cm,
                                            scan.frame),
        "armed": link.armed, "mode": link.mode, "system_status": link.system_status,
        "amsl_offset_m": link.amsl_offset_m, "landed_state": link.landed_state,
        "target": (link.target_system, link.target_component), "autopilot": link.autopilot,
        "yaw": link._yaw, "texts": list(link.status_texts), "last_rx_mono": link.last_rx_mono,
        "last_hb": link._last_hb_mono, "tel_seq": link._tel_seq, "lost": link._lost,
        "acks_pending": {k: f.done() for k, f in link._acks.items()},
    }


# ----------------------------------------------------------------------------- over sockets
class running_sitl:
    """``async with running_sitl(n, **SitlConfig kwargs) as srv``: a SITL on a free port
    plan of its personality (loopback), closed on exit."""

    def __init__(self, n: int = 1, scenario: Scenario | None = None, **kw) -> None:
        from uavbridge.mavlink.ports import free_port_plan

        kw = {**free_port_plan(kw.get("autopilot", "px4"), n).bases(), **kw}
        self.srv = SitlServer(SitlConfig(n_vehicles=n, **kw), scenario or open_scenario())

    async def __aenter__(self) -> SitlServer:
        await self.srv.start()
        return self.srv

    async def __aexit__(self, *exc) -> None:
        await self.srv.close()


class Injector:
    """A raw UDP sender on loopback (the attacker)."""

    def __init__(self) -> None:
        import socket

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))

    def send(self, data: bytes, port: int) -> None:
        self.sock.sendto(data, ("127.0.0.1", port))

    def close(self) -> None:
        self.sock.close()


def decode_types(raw: bytes) -> list:
    """Decoded messages of one datagram (no signing checks)."""
    mav = P.new_codec(lambda b: None, GCS_SYSID, GCS_COMP)
    return P.parse_datagram(mav, raw, P.RxCounters())
