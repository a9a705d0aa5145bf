"""The bridge's asyncio MAVLink link to one vehicle (contract: docs in link_api).

pymavlink's generated codec only (``parse_buffer`` + a file-like writer), UDP through
``loop.create_datagram_endpoint``; nothing here blocks the event loop.

* ``udpin:HOST:PORT`` listens (the vehicle sends to us, PX4 API-port style; replies go to
  the last sender, with ``target_system`` set the last address that system spoke from:
  PX4 instances >= 10 share one API port, so other vehicles' traffic arrives there too and
  is ignored, ``stats["rx_other_system"]``); ``udpout:HOST:PORT`` and ``udp:HOST:PORT`` send to HOST:PORT from an
  ephemeral port (NB: mavutil reads ``udp:`` as listen; this link follows its contract).
* A setpoint streamer re-sends the latest velocity + yaw-rate setpoint at ``stream_hz``;
  a watchdog replaces it with a zero-velocity hold when it was not refreshed for
  ``stale_s``. Re-sent setpoints keep the ``time_boot_ms`` stamp they were made for, so
  in lockstep they never answer a step they were not computed for.
* Link loss (no HEARTBEAT for ``link_timeout_s``) is counted; with ``udpin`` the next
  datagram from any address re-establishes the link (``stats["reconnects"]``).
* ``tap(raw, outbound)`` sees every datagram that crosses the socket (a tlog writer);
  :meth:`MavlinkLink.silence` simulates a radio outage: nothing crosses, in either
  direction, for that long (dropped datagrams are counted, never tapped).
* Hostile input: a frame that does not decode, is not signed as it must be (signing on:
  ``rx_unsigned_rejected`` / ``rx_bad_signature_rejected`` / ``rx_replay_rejected``), or
  carries implausible values (NaN, inf, out of the physical range below) is a counted drop
  and changes no state.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import AsyncIterator, Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from uavbridge.mavlink import protocol as P
from uavbridge.models.geodesy import GeodesyError, GeoPoint, from_e7
from uavbridge.runtime.link_api import CommandRefused

log = logging.getLogger(__name__)

#: plausibility bounds of received telemetry (anything beyond is a counted drop)
MAX_ABS_POS_M = P.MAX_ABS_POS_M
MAX_ABS_VEL_M_S = P.MAX_ABS_VEL_M_S
MAX_ABS_ANGLE_RAD = P.MAX_ABS_ANGLE_RAD
#: GLOBAL_POSITION_INT: AMSL - relative altitude (the home's AMSL altitude) in this range
AMSL_OFFSET_RANGE_M = (-1000.0, 10000.0)
#: OBSTACLE_DISTANCE frames a vehicle may report in (MAVLink common.xml)
OBSTACLE_FRAMES = (mavlink2.MAV_FRAME_GLOBAL, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_BODY_FRD)
STATUS_TEXTS_MAXLEN = 64
#: wall seconds after the first HEARTBEAT the link waits for the vehicle's clock and EKF
#: origin before its telemetry is used without them (:attr:`MavlinkLink.frame_pending`)
FRAME_WAIT_S = 3.0


#: the messages :meth:`MavlinkLink._handle` reads (every other one it ignores)
HANDLED_IDS = frozenset(getattr(mavlink2, f"MAVLINK_MSG_ID_{n}") for n in (
    "HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE", "OBSTACLE_DISTANCE", "COMMAND_ACK", "GLOBAL_POSITION_INT",
    "GPS_GLOBAL_ORIGIN", "HOME_POSITION", "SYSTEM_TIME", "EXTENDED_SYS_STATE", "STATUSTEXT"))


class LinkError(RuntimeError):
    """A command was refused or timed out; the message says which and why."""


class LinkCommandRefused(LinkError, CommandRefused):
    """A command the vehicle answered with a result other than MAV_RESULT_ACCEPTED."""


@dataclass(frozen=True)
class Telemetry:
    """Latest LOCAL_POSITION_NED + ATTITUDE (+ HEARTBEAT) snapshot."""

    time_boot_ms: int  # of the LOCAL_POSITION_NED sample (lockstep step stamp)
    pos_ned_m: tuple[float, float]
    down_m: float  # LOCAL_POSITION_NED.z (negative = up)
    vel_ned_m_s: tuple[float, float]
    heading_rad: float  # ATTITUDE.yaw mapped to [0, 2π)
    speed_m_s: float  # |(vx, vy)|
    armed: bool
    mode: str


@dataclass(frozen=True)
class ObstacleScan:
    """One OBSTACLE_DISTANCE."""

    time_usec: int
    distances_cm: np.ndarray  # (72,) uint16
    increment_deg: float
    angle_offset_deg: float
    min_distance_cm: int
    max_distance_cm: int
    frame: int


def _clean_text(text) -> str | None:
    """STATUSTEXT text up to its NUL padding; None when it is not printable text (binary
    garbage: pymavlink shows undecodable bytes as U+FFFD)."""
    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).split(b"\0", 1)[0].decode("utf-8")
        except UnicodeDecodeError:
            return None
    text = str(text).split("\0", 1)[0]
    if "\ufffd" in text or not text.isprintable():
        return None
    return text


URL_FORMS = "udpin:HOST:PORT, udpout:HOST:PORT or tcp:HOST:PORT"


def parse_url(url: str) -> tuple[str, str, int]:
    """("in"|"out"|"tcp", host, port) of ``udpin:H:P`` (listen) / ``udpout:H:P`` or
    ``udp:H:P`` (send to) / ``tcp:H:P`` or ``tcpout:H:P`` (connect to a TCP server, e.g.
    ArduPilot SITL's ``tcp:127.0.0.1:5760``). MAVSDK-style ``udpin://H:P`` is accepted."""
    try:
        scheme, rest = url.split(":", 1)
        rest = rest[2:] if rest.startswith("//") else rest
        host, port_s = rest.rsplit(":", 1)
        port = int(port_s)
    except ValueError:
        raise ValueError(f"bad MAVLink URL {url!r} (expected {URL_FORMS})") from None
    if scheme not in ("udpin", "udpout", "udp", "tcp", "tcpout") or not host or not 0 <= port <= 65535:
        raise ValueError(f"bad MAVLink URL {url!r} (expected {URL_FORMS})")
    return {"udpin": "in", "tcp": "tcp", "tcpout": "tcp"}.get(scheme, "out"), host, port


class _StreamProtocol(asyncio.Protocol):
    """A TCP connection to the vehicle: chunks of one byte stream (frames may span them)."""

    def __init__(self, link: "MavlinkLink") -> None:
        self.link = link
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        self.link._on_datagram(data, self.link._remote)

    def connection_lost(self, exc) -> None:
        self.link._stream_lost()


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, link: "MavlinkLink") -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        self.link._on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable etc.
        self.link._stats["tx_errors"] += 1


class MavlinkLink:
    """Asyncio MAVLink link to one vehicle. Build with :meth:`open`."""

    def __init__(self, *, source_system: int, source_component: int, target_system: int | None,
                 signing_key: bytes | None, stream_hz: float, stale_s: float, link_timeout_s: float) -> None:
        self.source_system = source_system
        self.source_component = source_component
        self.target_system = target_system
        self.target_component = 1
        self.stream_hz = stream_hz
        self.stale_s = stale_s
        self.link_timeout_s = link_timeout_s
        self.autopilot: str = P.PX4
        self.latest: Telemetry | None = None
        self.latest_scan: ObstacleScan | None = None
        self.armed = False
        self.mode = "unknown"
        self.system_status = 0
        self.amsl_offset_m: float | None = None  # GLOBAL_POSITION_INT alt - relative_alt
        #: the vehicle's EKF origin (GPS_GLOBAL_ORIGIN), None until announced
        self.gps_origin: GeoPoint | None = None
        #: HOME_POSITION: (its geodetic point, its local x, y, z), None until announced
        self.home: tuple[GeoPoint, tuple[float, float, float]] | None = None
        #: latest SYSTEM_TIME with a UTC: (time_unix_usec, time_boot_ms), None until then
        self.system_time: tuple[int, int] | None = None
        self.landed_state = 0
        #: (monotonic s, MAV_SEVERITY, text) of STATUSTEXT from the target, oldest first
        self.status_texts: deque[tuple[float, int, str]] = deque(maxlen=STATUS_TEXTS_MAXLEN)
        #: monotonic time of the last valid message from the target system (None: none yet)
        self.last_rx_mono: float | None = None
        self.tap: Callable[[bytes, bool], None] | None = None
        self._silent_until = 0.0
        self._rx = P.RxCounters()
        self._stats = {"tx_packets": 0, "tx_errors": 0, "reconnects": 0, "link_lost": 0, "stream_closed": 0,
                       "setpoints_sent": 0, "watchdog_holds": 0, "acks": 0, "silenced_rx": 0,
                       "silenced_tx": 0, "tap_errors": 0, "rx_foreign_heartbeats": 0, "rx_unknown_mode": 0,
                       "rx_other_system": 0}
        self._mode_dir = "out"
        self._stream = False  # TCP: one byte stream (parse_stream), not datagrams
        self._remote: tuple[str, int] | None = None
        self._transport: asyncio.DatagramTransport | None = None
        self._mav = P.new_codec(self._send_bytes, source_system, source_component)
        if signing_key is not None:
            # a signed link rejects unsigned input, as the vehicle does
            P.setup_signing(self._mav, signing_key, sign_outgoing=True)
        self._hb_event = asyncio.Event()
        self._tel_event = asyncio.Event()
        self._tel_seq = 0
        self._yaw = 0.0
        self._acks: dict[int, asyncio.Future] = {}
        self._last_hb_mono = 0.0
        self._lost = False
        self._sp: tuple[float, float, float, int] | None = None  # vn, ve, yaw_rate, stamp
        self._sp_mono = 0.0
        self._sp_watchdog = False
        self._stream_on = asyncio.Event()  # the streamer sleeps on it while streaming is off
        self.stream_enabled = True
        self._tasks: list[asyncio.Task] = []
        self._closed = False
        self._boot_mono = time.monotonic()
        self._frame_asked = False
        self._frame_asked_mono: float | None = None
        #: the message ids decoded once the target is known (what _handle reads); None:
        #: every message (a caller that taps _handle for others, e.g. sim_sitl.bench)
        self.decoded_ids: frozenset[int] | None = HANDLED_IDS

    @property
    def stream_enabled(self) -> bool:
        """Lockstep: the agent answers every step itself (send_velocity_setpoint); the
        streamer then sends nothing (a re-send could answer a step it was not made for)
        and does not wake up either."""
        return self._stream_enabled

    @stream_enabled.setter
    def stream_enabled(self, on: bool) -> None:
        self._stream_enabled = bool(on)
        if on:
            self._stream_on.set()
        else:
            self._stream_on.clear()

    # ------------------------------------------------------------------ lifecycle
    @classmethod
    async def open(cls, url: str, *, source_system: int = 245, source_component: int = 191,
                   target_system: int | None = None, signing_key: bytes | None = None,
                   stream_hz: float = 20.0, stale_s: float = 0.5, link_timeout_s: float = 3.0,
                   tap: Callable[[bytes, bool], None] | None = None) -> "MavlinkLink":
        """``tap(raw, outbound)`` is called for every datagram received from (False) or
        sent to (True) the vehicle, on the event loop; its exceptions are logged and
        counted (``stats["tap_errors"]``), never raised."""
        direction, host, port = parse_url(url)
        self = cls(source_system=source_system, source_component=source_component, target_system=target_system,
                   signing_key=signing_key, stream_hz=stream_hz, stale_s=stale_s, link_timeout_s=link_timeout_s)
        self.tap = tap
        self._mode_dir = direction
        loop = asyncio.get_running_loop()
        if direction == "in":
            transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), local_addr=(host, port))
        elif direction == "tcp":
            try:
                transport, _ = await loop.create_connection(lambda: _StreamProtocol(self), host, port)
            except OSError as exc:
                raise LinkError(f"{url}: cannot connect ({exc.strerror or exc})") from None
            self._remote = (host, port)
            self._stream = True
        else:
            transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), local_addr=("127.0.0.1" if host in ("127.0.0.1", "localhost") else "0.0.0.0", 0))
            self._remote = (host, port)
        self._transport = transport  # type: ignore[assignment]
        self._tasks = [asyncio.create_task(self._gcs_heartbeat(), name="link-heartbeat"),
                       asyncio.create_task(self._streamer(), name="link-setpoint-streamer"),
                       asyncio.create_task(self._liveness(), name="link-liveness")]
        return self

    @property
    def local_port(self) -> int:
        assert self._transport is not None
        return self._transport.get_extra_info("sockname")[1]

    async def close(self) -> None:
        """Stop the tasks (reverse order of start), then the socket. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for t in reversed(self._tasks):
            t.cancel()
        for t in reversed(self._tasks):
            try:
                await t
            except asyncio.CancelledError:
                pass
        for fut in self._acks.values():
            if not fut.done():
                fut.cancel()
        if self._transport is not None:
            self._transport.close()
            await asyncio.sleep(0)  # let the loop release the socket before we return
        self._tel_event.set()

    async def __aenter__(self) -> "MavlinkLink":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    @property
    def stats(self) -> dict[str, int]:
        s = self._rx.as_dict()
        s.update(self._stats)
        return s

    # ------------------------------------------------------------------ outage
    def silence(self, duration_s: float) -> None:
        """Drop every inbound and outbound datagram for ``duration_s`` wall seconds from
        now (a radio/cable outage; ``stats["silenced_rx"]``/``["silenced_tx"]``). A later
        call replaces the end time; ``silence(0)`` ends an outage now."""
        d = float(duration_s)
        if not math.isfinite(d) or d < 0:
            raise ValueError(f"silence duration must be a finite number of seconds >= 0, got {duration_s!r}")
        self._silent_until = time.monotonic() + d
        if d > 0:
            log.info("link to system %s silenced for %.2f s", self.target_system, d)

    @property
    def silenced(self) -> bool:
        return time.monotonic() < self._silent_until

    def _tap(self, data: bytes, outbound: bool) -> None:
        if self.tap is None:
            return
        try:
            self.tap(data, outbound)
        except Exception:  # a log writer must never take the link down
            self._stats["tap_errors"] += 1
            if self._stats["tap_errors"] == 1:
                log.exception("link tap failed (further failures only counted)")

    # ------------------------------------------------------------------ I/O
    def _send_bytes(self, buf: bytes) -> None:
        if self._transport is None or self._remote is None or self._closed:
            return
        if self.silenced:
            self._stats["silenced_tx"] += 1
            return
        if self._stream:
            if self._transport.is_closing():
                return
            self._transport.write(buf)
        else:
            self._transport.sendto(buf, self._remote)
        self._stats["tx_packets"] += 1
        self._tap(buf, True)

    def _on_datagram(self, data: bytes, addr) -> None:
        if self.silenced:
            self._stats["silenced_rx"] += 1
            return
        self._tap(data, False)
        before = self._rx.rx_packets
        tgt = self.target_system
        ids = self.decoded_ids
        pairs = None
        if not self._stream and tgt is not None and ids is not None:
            # only what _handle reads is decoded: the target's frames of the ids it uses
            # (PX4 instances >= 10 share an API port: the others' streams arrive here too)
            pairs = P.parse_datagram_selected(self._mav, data, self._rx,
                                              lambda f: f[5] == tgt and P.frame_msgid(f) in ids)
        if pairs is None:
            msgs = (P.parse_stream if self._stream else P.parse_datagram)(self._mav, data, self._rx)
            pairs = [(m.get_srcSystem(), m) for m in msgs]
        if not pairs:
            return
        if tgt is not None:
            other = sum(1 for src, _m in pairs if src != tgt)
            self._stats["rx_other_system"] += other
            ours = other < len(pairs)
        else:
            ours = True  # the first HEARTBEAT picks the system
        if self._mode_dir == "in" and self._rx.rx_packets > before and ours:
            if self._remote != tuple(addr[:2]):
                if self._remote is not None:
                    self._stats["reconnects"] += 1
                self._remote = tuple(addr[:2])  # type: ignore[assignment]
        for src, m in pairs:
            if m is None:  # not decoded: from another system, or a message _handle ignores
                if src == tgt:
                    self.last_rx_mono = time.monotonic()
                continue
            try:
                ok = self._handle(m)
            except Exception:  # a hostile value must never kill the receive path
                self._rx.rx_bad_values += 1
                log.debug("dropped %s", m.get_type(), exc_info=True)
                continue
            if ok and self.target_system is not None and src == self.target_system:
                self.last_rx_mono = time.monotonic()

    def _stream_lost(self) -> None:
        """The TCP connection closed (the vehicle went away): nothing more is sent; the
        liveness check reports the link lost when its heartbeats stop."""
        if not self._closed:
            self._stats["stream_closed"] += 1
            log.warning("TCP connection to %s closed", self._remote)

    def _bad(self) -> bool:
        self._rx.rx_bad_values += 1
        return False

    def _handle(self, m) -> bool:
        """Apply one decoded message; False when it was ignored or dropped (no state
        changed)."""
        t = m.get_type()
        src = m.get_srcSystem()
        if self.target_system is not None and src != self.target_system:
            return False
        if t == "HEARTBEAT":
            if m.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                return False  # another GCS
            ap = P.personality_of(m.autopilot)
            comp = m.get_srcComponent()
            if ap is None or (self._last_hb_mono and comp != self.target_component):
                # a camera, gimbal or companion of that system, or something pretending:
                # only the autopilot's HEARTBEAT says armed/mode/status
                self._stats["rx_foreign_heartbeats"] += 1
                return False
            if m.system_status > mavlink2.MAV_STATE_FLIGHT_TERMINATION:
                return self._bad()
            mode = P.mode_name(ap, m.custom_mode)
            if mode.startswith("unknown"):
                self._stats["rx_unknown_mode"] += 1  # a mode this bridge does not fly (not offboard)
            if self.target_system is None:
                self.target_system = src
            self.target_component = comp
            if not self._frame_asked:
                self._ask_frame()
            self.autopilot = ap
            self.armed = bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            self.mode = mode
            self.system_status = m.system_status
            self._last_hb_mono = time.monotonic()
            if self._lost:
                self._lost = False
                self._stats["reconnects"] += 1
                log.info("link to system %s back", src)
            self._hb_event.set()
        elif t == "LOCAL_POSITION_NED":
            if not (P.finite(m.x, m.y, m.z, m.vx, m.vy, m.vz) and max(abs(m.x), abs(m.y), abs(m.z)) <= MAX_ABS_POS_M
                    and max(abs(m.vx), abs(m.vy), abs(m.vz)) <= MAX_ABS_VEL_M_S):
                return self._bad()
            yaw = self._yaw
            self.latest = Telemetry(
                time_boot_ms=int(m.time_boot_ms), pos_ned_m=(float(m.x), float(m.y)), down_m=float(m.z),
                vel_ned_m_s=(float(m.vx), float(m.vy)), heading_rad=yaw, speed_m_s=math.hypot(m.vx, m.vy),
                armed=self.armed, mode=self.mode)
            self._tel_seq += 1
            ev, self._tel_event = self._tel_event, asyncio.Event()
            ev.set()
        elif t == "ATTITUDE":
            vals = (m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed, m.yawspeed)
            if not P.finite(*vals) or max(abs(v) for v in vals) > MAX_ABS_ANGLE_RAD:
                return self._bad()
            self._yaw = float(m.yaw) % (2 * math.pi)
        elif t == "OBSTACLE_DISTANCE":
            inc = float(m.increment_f) if m.increment_f else float(m.increment)
            if (not P.finite(inc, m.angle_offset) or not 0.0 < inc <= 360.0 or abs(m.angle_offset) > 360.0
                    or m.min_distance > m.max_distance or int(m.frame) not in OBSTACLE_FRAMES
                    or len(m.distances) != 72):
                return self._bad()
            self.latest_scan = ObstacleScan(
                time_usec=int(m.time_usec), distances_cm=np.asarray(m.distances, dtype=np.uint16),
                increment_deg=inc, angle_offset_deg=float(m.angle_offset),
                min_distance_cm=int(m.min_distance), max_distance_cm=int(m.max_distance), frame=int(m.frame))
        elif t == "COMMAND_ACK":
            if m.target_system not in (0, self.source_system):
                return False  # an answer to another client of that vehicle
            self._stats["acks"] += 1
            fut = self._acks.get(m.command)
            if fut is not None and not fut.done():
                if m.result == mavlink2.MAV_RESULT_IN_PROGRESS:
                    return True
                fut.set_result(m.result)
        elif t == "GLOBAL_POSITION_INT":
            offset_m = (m.alt - m.relative_alt) / 1000.0
            lo, hi = AMSL_OFFSET_RANGE_M
            if not (abs(m.lat) <= 900_000_000 and abs(m.lon) <= 1_800_000_000 and lo <= offset_m <= hi
                    and abs(m.relative_alt) <= 1000 * MAX_ABS_POS_M):
                return self._bad()
            self.amsl_offset_m = offset_m
        elif t == "GPS_GLOBAL_ORIGIN":
            try:
                self.gps_origin = from_e7(int(m.latitude), int(m.longitude), int(m.altitude))
            except GeodesyError:
                return self._bad()
        elif t == "HOME_POSITION":
            if not (P.finite(m.x, m.y, m.z) and max(abs(m.x), abs(m.y), abs(m.z)) <= MAX_ABS_POS_M):
                return self._bad()
            try:
                self.home = (from_e7(int(m.latitude), int(m.longitude), int(m.altitude)),
                             (float(m.x), float(m.y), float(m.z)))
            except GeodesyError:
                return self._bad()
        elif t == "SYSTEM_TIME":
            if m.time_unix_usec:  # 0: the vehicle has no UTC (no GPS time yet)
                self.system_time = (int(m.time_unix_usec), int(m.time_boot_ms))
        elif t == "EXTENDED_SYS_STATE":
            if m.landed_state > mavlink2.MAV_LANDED_STATE_LANDING:
                return self._bad()
            self.landed_state = m.landed_state
        elif t == "STATUSTEXT":
            text = _clean_text(m.text)
            if m.severity > mavlink2.MAV_SEVERITY_DEBUG or text is None:
                return self._bad()
            self.status_texts.append((time.monotonic(), int(m.severity), text))
        return True


    def _ask_frame(self) -> None:
        """Once, at the first HEARTBEAT: ask for the vehicle's EKF origin and clock
        (MAV_CMD_REQUEST_MESSAGE, not awaited: the messages themselves are the answer), so a
        link opened mid-flight need not wait for their next periodic send."""
        self._frame_asked = True
        self._frame_asked_mono = time.monotonic()
        for msg_id in (mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, mavlink2.MAVLINK_MSG_ID_SYSTEM_TIME):
            self._mav.command_long_send(self.target_system, self.target_component, mavlink2.MAV_CMD_REQUEST_MESSAGE,
                                        0, float(msg_id), 0, 0, 0, 0, 0, 0)

    # ------------------------------------------------------------------ background tasks
    async def _gcs_heartbeat(self) -> None:
        """1 Hz GCS heartbeat (vehicles use it for their own GCS-link-loss checks)."""
        while True:
            self._mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                     mavlink2.MAV_STATE_ACTIVE)
            await asyncio.sleep(1.0)

    async def _liveness(self) -> None:
        while True:
            await asyncio.sleep(0.25)
            if self._last_hb_mono and not self._lost and time.monotonic() - self._last_hb_mono > self.link_timeout_s:
                self._lost = True
                self._hb_event.clear()
                self._stats["link_lost"] += 1
                log.warning("link to system %s lost (no HEARTBEAT for %.1f s)", self.target_system, self.link_timeout_s)

    async def _streamer(self) -> None:
        period = 1.0 / self.stream_hz
        while True:
            if not self._stream_enabled:
                await self._stream_on.wait()
            await asyncio.sleep(period)
            if self._sp is None or not self._stream_enabled:
                continue
            vn, ve, wr, stamp = self._sp
            if time.monotonic() - self._sp_mono > self.stale_s:
                if not self._sp_watchdog:
                    self._sp_watchdog = True
                    self._stats["watchdog_holds"] += 1
                    log.warning("setpoint stale for %.2f s: streaming a zero-velocity hold", self.stale_s)
                vn, ve, wr = 0.0, 0.0, 0.0
            self._send_setpoint(vn, ve, wr, stamp)

    # ------------------------------------------------------------------ setpoints
    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._boot_mono) * 1000) & 0xFFFFFFFF

    def _send_setpoint(self, vn: float, ve: float, yaw_rate: float, stamp_ms: int) -> None:
        if self.target_system is None:
            return
        P.send_frame(  # = set_position_target_local_ned_send, without its message object
            self._mav, mavlink2.MAVLink_set_position_target_local_ned_message, stamp_ms & 0xFFFFFFFF,
            self.target_system, self.target_component, mavlink2.MAV_FRAME_LOCAL_NED, P.TYPEMASK_VELOCITY_YAW_RATE,
            0.0, 0.0, 0.0, vn, ve, 0.0, 0.0, 0.0, 0.0, 0.0, yaw_rate)
        self._stats["setpoints_sent"] += 1

    def set_velocity_setpoint(self, vel_ned_m_s: tuple[float, float], yaw_rate_rad_s: float,
                              time_boot_ms: int | None = None) -> None:
        """Latest wins; the streamer re-sends it at ``stream_hz``."""
        vn, ve = float(vel_ned_m_s[0]), float(vel_ned_m_s[1])
        wr = float(yaw_rate_rad_s)
        if not P.finite(vn, ve, wr):
            raise ValueError(f"non-finite setpoint {vel_ned_m_s}, {yaw_rate_rad_s}")
        stamp = self._time_boot_ms() if time_boot_ms is None else int(time_boot_ms)
        self._sp = (vn, ve, wr, stamp)
        self._sp_mono = time.monotonic()
        if self._sp_watchdog:
            self._sp_watchdog = False
            log.info("setpoints fresh again")

    async def send_velocity_setpoint(self, vel_ned_m_s, yaw_rate_rad_s, time_boot_ms: int) -> None:
        """Send NOW, stamped with the telemetry ``time_boot_ms`` it answers (lockstep)."""
        self.set_velocity_setpoint(vel_ned_m_s, yaw_rate_rad_s, time_boot_ms)
        vn, ve, wr, stamp = self._sp  # type: ignore[misc]
        self._send_setpoint(vn, ve, wr, stamp)

    def clear_setpoint(self) -> None:
        """Stop streaming setpoints (the vehicle's own failsafe takes over)."""
        self._sp = None

    # ------------------------------------------------------------------ commands
    @property
    def frame_pending(self) -> bool:
        """The vehicle's clock (a SYSTEM_TIME with UTC) or EKF origin (GPS_GLOBAL_ORIGIN /
        HOME_POSITION) is not known yet, and the first HEARTBEAT's request for them is less
        than :data:`FRAME_WAIT_S` old (or not sent: no HEARTBEAT yet). A stream whose
        first positions come before them (ArduPilot's TCP port, a link opened mid-stream)
        would otherwise be used on the vehicle's own clock and frame; after the wait, the
        frame module's fallbacks apply (a vehicle without GPS time or origin)."""
        if self.system_time is not None and (self.gps_origin is not None or self.home is not None):
            return False
        asked = self._frame_asked_mono
        return asked is None or time.monotonic() - asked < FRAME_WAIT_S

    async def wait_heartbeat(self, timeout_s: float = 10.0) -> int:
        try:
            async with asyncio.timeout(timeout_s):
                await self._hb_event.wait()
        except TimeoutError:
            raise LinkError(f"no HEARTBEAT within {timeout_s} s") from None
        assert self.target_system is not None
        return self.target_system

    async def command_long(self, command: int, params: tuple[float, ...] = (), *, timeout_s: float = 5.0,
                           retry_s: float = 0.5) -> int:
        """COMMAND_LONG with retransmission until a final COMMAND_ACK; returns MAV_RESULT."""
        if self.target_system is None:
            await self.wait_heartbeat(timeout_s)
        p = (list(params) + [0.0] * 7)[:7]
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._acks[command] = fut
        try:
            return await P.command_until_ack(
                lambda c: self._mav.command_long_send(self.target_system, self.target_component, command, c, *p),
                fut, timeout_s, retry_s,
                lambda: LinkError(f"no COMMAND_ACK for command {command} within {timeout_s} s"))
        finally:
            if self._acks.get(command) is fut:
                del self._acks[command]

    async def _command_ok(self, command: int, params: tuple[float, ...], what: str, timeout_s: float) -> None:
        res = await self.command_long(command, params, timeout_s=timeout_s)
        if res != mavlink2.MAV_RESULT_ACCEPTED:
            name = mavlink2.enums["MAV_RESULT"][res].name if res in mavlink2.enums["MAV_RESULT"] else str(res)
            raise LinkCommandRefused(f"{what} refused: {name}")

    async def _wait_for(self, pred, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                raise LinkError(f"timed out after {timeout_s} s waiting for {what}")
            await asyncio.sleep(0.02)

    async def request_rates(self, rates_hz: dict[int, float]) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL per message id (rate 0 = stop)."""
        for msg_id, hz in rates_hz.items():
            interval_us = -1.0 if hz <= 0 else 1e6 / hz
            await self._command_ok(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), interval_us),
                                   f"SET_MESSAGE_INTERVAL({msg_id})", 5.0)

    async def set_mode(self, name: str, timeout_s: float = 5.0) -> None:
        """MAV_CMD_DO_SET_MODE to a named mode of this personality; waits for HEARTBEAT."""
        table = P.MODES[self.autopilot]
        if name not in table:
            raise LinkError(f"mode {name!r} unknown to {self.autopilot}")
        cm = table[name]
        if self.autopilot == P.PX4:
            params = (float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float((cm >> 16) & 0xFF), float((cm >> 24) & 0xFF))
        else:
            params = (float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(cm))
        await self._command_ok(mavlink2.MAV_CMD_DO_SET_MODE, params, f"mode {name}", timeout_s)
        await self._wait_for(lambda: self.mode == name, timeout_s, f"mode {name}")

    async def arm(self, timeout_s: float = 5.0) -> None:
        """Arm; ArduPilot: in GUIDED, switched to first (ArduCopter's own sequence for a
        companion computer: mode GUIDED, arm, MAV_CMD_NAV_TAKEOFF; a copter armed in
        STABILIZE with no pilot throttle idles toward its auto-disarm meanwhile)."""
        if self.autopilot == P.ARDUPILOT and self.mode != "guided":
            await self.set_mode("guided", timeout_s)
        await self._command_ok(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), "arming", timeout_s)
        await self._wait_for(lambda: self.armed, timeout_s, "armed")

    async def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None:
        await self._command_ok(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 21196.0 if force else 0.0),
                               "disarming", timeout_s)
        await self._wait_for(lambda: not self.armed, timeout_s, "disarmed")

    def _altitude_m(self) -> float:
        return -self.latest.down_m if self.latest is not None else 0.0

    async def takeoff_command(self, alt_m: float, timeout_s: float = 30.0) -> None:
        """The take-off command only (mode GUIDED first on ArduPilot), accepted; the climb
        is the caller's to wait for (lockstep: on the vehicle clock)."""
        if self.autopilot == P.ARDUPILOT:
            if self.mode != "guided":
                await self.set_mode("guided")
            param7 = float(alt_m)  # ArduCopter: relative altitude
        else:
            if self.amsl_offset_m is None:
                await self._wait_for(lambda: self.amsl_offset_m is not None, 5.0, "GLOBAL_POSITION_INT")
            param7 = float(alt_m) + float(self.amsl_offset_m)  # PX4: AMSL
        await self._command_ok(mavlink2.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, param7),
                               "takeoff", min(timeout_s, 5.0))

    async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None:
        """Climb to ``alt_m`` above home; returns when within 0.3 m of it."""
        await self.takeoff_command(alt_m, timeout_s)
        await self._wait_for(lambda: self.reached_altitude(alt_m), timeout_s, f"altitude {alt_m} m")

    def reached_altitude(self, alt_m: float) -> bool:
        """Within 0.3 m of ``alt_m`` above home (the take-off is over)."""
        return self._altitude_m() >= alt_m - 0.3

    async def start_offboard(self, timeout_s: float = 5.0) -> None:
        """PX4: stream the current setpoint first (PX4 refuses OFFBOARD otherwise), then
        OFFBOARD. ArduPilot: GUIDED (setpoints are only accepted there). With the streamer
        off (lockstep: the agent answered every step, so the stream is alive on the
        vehicle clock) only the mode change."""
        if not self.stream_enabled:
            await self.set_mode(P.OFFBOARD_MODE[self.autopilot], timeout_s)
            return
        if self._sp is None:
            self.set_velocity_setpoint((0.0, 0.0), 0.0)
        elif time.monotonic() - self._sp_mono > self.stale_s:
            self._sp_mono = time.monotonic()  # starting offboard refreshes an idle hold setpoint
        if self.autopilot == P.PX4:
            vn, ve, wr, stamp = self._sp  # type: ignore[misc]
            for _ in range(3):
                self._send_setpoint(vn, ve, wr, stamp)
                await asyncio.sleep(1.0 / self.stream_hz)
        await self.set_mode(P.OFFBOARD_MODE[self.autopilot], timeout_s)

    async def hold(self) -> None:
        """PX4 Hold / ArduPilot BRAKE; the setpoint stream stops."""
        self.clear_setpoint()
        await self.set_mode(P.HOLD_MODE[self.autopilot])

    async def land(self, timeout_s: float = 60.0) -> None:
        """MAV_CMD_NAV_LAND; returns when landed and disarmed."""
        await self.land_command(timeout_s)
        await self._wait_for(lambda: not self.armed, timeout_s, "landed and disarmed")

    async def land_command(self, timeout_s: float = 60.0) -> None:
        """MAV_CMD_NAV_LAND, accepted (the descent and disarm are the caller's to wait for)."""
        self.clear_setpoint()
        await self._command_ok(mavlink2.MAV_CMD_NAV_LAND, (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan),
                               "land", min(timeout_s, 5.0))

    # ------------------------------------------------------------------ telemetry
    async def _wait_new(self, seq: int, timeout_s: float) -> None:
        """Wait until a LOCAL_POSITION_NED newer than sample number ``seq`` arrived."""
        deadline = time.monotonic() + timeout_s
        while self._tel_seq <= seq and not self._closed:
            ev = self._tel_event
            left = deadline - time.monotonic()
            if left <= 0:
                raise LinkError(f"no new LOCAL_POSITION_NED within {timeout_s} s")
            try:
                if left > 1e8:  # the telemetry stream (no deadline): no timer per sample
                    await ev.wait()
                    continue
                async with asyncio.timeout(left):  # (3.11's wait_for can swallow a cancel)
                    await ev.wait()
            except TimeoutError:
                raise LinkError(f"no new LOCAL_POSITION_NED within {timeout_s} s") from None
        if self._closed:
            raise LinkError("link closed")

    async def next_telemetry(self, newer_than_ms: int | None = None, timeout_s: float = 5.0) -> Telemetry:
        """The next LOCAL_POSITION_NED sample; with ``newer_than_ms``, the first (possibly
        already received) sample stamped after it."""
        deadline = time.monotonic() + timeout_s
        if newer_than_ms is not None and self.latest is not None and self.latest.time_boot_ms > newer_than_ms:
            return self.latest
        while True:
            await self._wait_new(self._tel_seq, max(0.0, deadline - time.monotonic()))
            t = self.latest
            assert t is not None
            if newer_than_ms is None or t.time_boot_ms > newer_than_ms:
                return t

    async def telemetry_stream(self) -> AsyncIterator[Telemetry]:
        """Every new LOCAL_POSITION_NED (a slow consumer sees the latest; none twice).
        Ends when the link closes."""
        seq = self._tel_seq
        while not self._closed:
            try:
                await self._wait_new(seq, 1e9)
            except LinkError:
                return
            seq = self._tel_seq
            assert self.latest is not None
            yield self.latest
