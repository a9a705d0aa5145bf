"""The SITL swarm process: one shared world, N vehicles, MAVLink endpoints and the clock.

Ports: the personality's port plan (:mod:`uavbridge.mavlink.endpoints`, ``cfg.ports``),
as PX4's and ArduPilot's SITL do it. Vehicle sysid i = instance k + 1 (component 1) owns
an API and a GCS UDP socket; the API socket sends to the plan's API port (PX4 14540+k,
14549 for every k >= 10; ArduPilot 14551+10k), the GCS socket to the GCS port 14550
(QGroundControl / MAVProxy see the whole swarm there). PX4 binds them to the fixed ports
14580+k / 18570+k, ArduPilot to ephemeral ones; ArduPilot also serves MAVLink on TCP
5760+10k (:mod:`sim_sitl.tcp_link`, a transport of the GCS link). A client that sends to
a socket from another address becomes a destination of that link too. Replies and
commands come back to the socket they were addressed to; on the GCS port a message naming
another vehicle's sysid is routed to that vehicle.

Per world step k (Δt = 0.1 s, simulated time t = k·Δt) the offline simulator's order is kept (:func:`uavbridge.sim.run_episodes`):
    scan(state_k, world_k) -> [sent: OBSTACLE_DISTANCE, ATTITUDE, LOCAL_POSITION_NED]
    -> setpoint_to_command(state_k, setpoint) -> kinematics.step -> step_obstacles
    -> collisions(state_{k+1}, world_{k+1}).

Frames and clocks (:mod:`sim_sitl.frames`): vehicle i's step-k stamp is ITS
``time_boot_ms`` (``k·100`` with one shared clock; ``boot_offset_ms(i) + k·100``, restarting
at a reboot, with ``stagger_boot``), and its LOCAL_POSITION_NED is about its own origin with
``separate_origins`` (GPS_GLOBAL_ORIGIN); SYSTEM_TIME carries the common simulated UTC.

Clock: ``realtime`` advances one step every Δt/speed wall seconds. ``lockstep`` is an
attach/answer protocol, from power-on to disarm:

* every vehicle is ``free``, ``expected``, ``attached`` or ``blocked``. Vehicles
  1..``lockstep_expect`` start ``expected`` (the flight starts that many agents); the
  others ``free``.
* An agent answers step k's telemetry (LOCAL_POSITION_NED stamped with its vehicle's
  ``time_boot_ms`` of step k) with one SET_POSITION_TARGET_LOCAL_NED stamped the same: the decided setpoint in
  flight, a zero-velocity one otherwise (outside OFFBOARD/GUIDED it is ignored for flight,
  as on PX4/ArduPilot, and only counts as the answer). It sends any lifecycle command for
  step k (arm, takeoff, mode, land) BEFORE that answer; datagrams are handled in arrival
  order (one loopback socket keeps it), so the command is applied before step k+1.
* The world advances k -> k+1 only when every ``expected`` or ``attached`` vehicle
  answered step k with its own stamp of step k. A ``free`` vehicle's answer for the current step
  attaches it. Within a step the first answer is the one flown; re-sends only refresh
  liveness.
* Detached (no longer waited for): on disarm (landed, disarm command, auto-disarm:
  ``blocked`` until armed again, so the answers of an agent that is about to leave do not
  attach it again), on a crash (``free``: an agent still answering attaches again at
  once), on a reboot (``blocked``, as on disarm: the vehicle is disarmed on the ground and
  its agent's last answers must not attach it again; otherwise the world waits the whole
  watchdog for an agent that has left), and on the explicit :data:`MAV_CMD_LOCKSTEP` (``MAV_CMD_USER_1``)
  COMMAND_LONG, param1 0 = the agent is gone (``blocked``), 1 = an agent is coming for
  this vehicle (``expected``: the world waits for its first answer), sent by the flight's
  ground station (GCS link) when it sees an agent process exit or restarts one.
* A link outage on the vehicle clock (the ``silence`` drill): :data:`MAV_CMD_LOCKSTEP`
  param1 2, param2 = first step K, param3 = N steps (only for a step still to come, K >
  the current one: else FAILED). For steps K..K+N-1 the vehicle's API link is silent in
  both directions (nothing sent, every datagram received dropped: ``stats()
  ["silenced_tx"]`` / ``["silenced_rx"]``) and the world does not wait for that vehicle;
  at step K+N its telemetry goes out again and the world waits for its answer as before
  (its attachment is kept), so the outage, the flight stack's setpoint-loss failsafe it
  causes and the agent's re-engage are all on the vehicle clock: reproducible.
* A hold on the vehicle clock (the ``--chaos`` drills that act on a process or a vehicle
  at a step: kill, restart, reboot): :data:`MAV_CMD_LOCKSTEP` param1 3, param2 = step K (>
  the current one, else FAILED) is answered COMMAND_ACK IN_PROGRESS (the MAVLink
  long-running command protocol; a retransmission gets the same); when the world has
  stepped to K, before step K's telemetry goes out, it holds and sends the final ACK
  (ACCEPTED) to who asked: every agent has answered step K-1 and none has step K. What the
  ground station does now (kill an agent and detach its vehicle, expect a new one, reboot a
  vehicle) is at step K whatever the machine's load. param1 4, param2 K ends the hold at K
  (or cancels it before it is reached). A hold reached while nobody is expected or attached
  (the world runs free) does not hold (final ACK FAILED); the watchdog ends a hold too.
* Liveness is this knowledge, not a grace: the only wall clock is a long watchdog
  (``lockstep_grace_s``, 30 s by default) after which the vehicles that did not answer are
  reported (never one still ``expected`` that has not answered since: its agent is starting,
  however long that takes; the ground station detaches it if its process exits) (log error, ``stats()["lockstep_timeouts"]`` per stalled step and
  ``["lockstep_stragglers"]`` per vehicle) and detached (``free``); their flight stack then
  runs its own setpoint-loss failsafe on the vehicle clock. While a step waits, its
  telemetry (and a HEARTBEAT) is re-sent to the vehicles that have not answered (an agent
  that started after the step was sent, a lost datagram), backing off from :data:`REEMIT_S`
  (``stats()["lockstep_resends"]``).
* With nobody expected or attached (before the first agent, after the last landing) the
  world runs free at ``speed``.

A legacy client that only answers under setpoint control (``lockstep_expect == 0``) keeps
the swarm start: once a vehicle is under setpoint control no step is taken until every
other armed, airborne vehicle is under setpoint control too, checked right before the
step (a vehicle that entered OFFBOARD while the step waited for answers flies nothing
alone). A vehicle leaves that wait only by what is known of it (disarm, crash, landing,
:data:`MAV_CMD_LOCKSTEP` param1 0 for it); the watchdog (``lockstep_grace_s``) reports and
starts without the others. HEARTBEAT comes from its own 1 Hz wall-clock timer in every
mode, plus one right after an arming or mode change, sent BEFORE that step's telemetry (so a
client never reads a step's LOCAL_POSITION_NED with an older mode). In lockstep the movers
start with the first step at which a vehicle flies a non-zero setpoint (velocity or yaw
rate): arming, takeoff and the zero-velocity answers do not move the world, so the swarm's
first controlled step sees the offline simulator's world at step 0.

Faults: a collision stops the vehicle (HEARTBEAT system_status MAV_STATE_CRITICAL,
STATUSTEXT "Collision with ..."). MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN (param1 = 1; refused
while armed unless param6 = 20190226) or :meth:`SitlServer.restart_vehicle` reboots one
vehicle: disarmed on the ground under where it was, default mode, MAV_STATE_BOOT for 1 s of
sim time, STATUSTEXT "Rebooting". Signing (``SitlConfig.signing_key``): only HEARTBEAT may
come unsigned; refusals are counted by cause (unsigned / bad signature / replay).
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import time
from typing import Callable

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl import auto, command_int, ftp, geodesy
from sim_sitl.config import LOCKSTEP, SitlConfig
from sim_sitl.dedupe import Deduper
from sim_sitl.fence import in_breach
from sim_sitl.mission import RETRY_S as MISSION_RETRY_S
from sim_sitl.mission import Out
from sim_sitl.frames import SitlFrames
from sim_sitl.physics import Physics
from sim_sitl.setpoints import Pose, decode_global, decode_local
from sim_sitl.tcp_link import TcpServer
from sim_sitl.vehicle import ACCEPTED, AIR, DENIED, FAILED, FORCE_MAGIC, REBOOT_FORCE_MAGIC, UNSUPPORTED, Vehicle
from uavbridge.config import UINT16_MAX
from uavbridge.mavlink import protocol as P
from uavbridge.models.world import World
from uavbridge.scenario import Scenario

log = logging.getLogger(__name__)

#: messages a client may stream with SET_MESSAGE_INTERVAL, in send order within a step
#: (the clock and the frame first: an agent has them when the step's position arrives)
STREAM_ORDER = ("SYSTEM_TIME", "GPS_GLOBAL_ORIGIN", "OBSTACLE_DISTANCE", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT",
                "POSITION_TARGET_LOCAL_NED", "SYS_STATUS", "EXTENDED_SYS_STATE", "BATTERY_STATUS",
                "HOME_POSITION", "MISSION_CURRENT", "FENCE_STATUS")
STREAM_IDS = {getattr(mavlink2, f"MAVLINK_MSG_ID_{n}"): n for n in STREAM_ORDER}
LOCKSTEP_TRIO = ("OBSTACLE_DISTANCE", "ATTITUDE", "LOCAL_POSITION_NED")
#: SYS_STATUS sensor bits this SITL reports present, enabled and healthy
SENSORS = (mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mavlink2.MAV_SYS_STATUS_SENSOR_GPS | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
           | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
           | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY | mavlink2.MAV_SYS_STATUS_SENSOR_PROXIMITY)
#: the arena is a geofence (sim_sitl.fence): always present and enabled, healthy unless in breach
GEOFENCE = mavlink2.MAV_SYS_STATUS_GEOFENCE
#: BATTERY_STATUS.voltages: four 4.05 V cells, the other six slots unused (UINT16_MAX)
BATTERY_CELLS_MV = (4050,) * 4 + (UINT16_MAX,) * 6
PREARM = mavlink2.MAV_SYS_STATUS_PREARM_CHECK
CAPABILITIES = (mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
#: capabilities this SITL does not have (never announced): FTP (answered with a NAK,
#: sim_sitl.ftp), fence and rally missions (sim_sitl.mission), terrain, parameter unions
NOT_CAPABLE = (mavlink2.MAV_PROTOCOL_CAPABILITY_FTP | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
               | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY | mavlink2.MAV_PROTOCOL_CAPABILITY_TERRAIN
               | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)
assert not CAPABILITIES & NOT_CAPABLE
MISSION_MESSAGES = ("MISSION_REQUEST_LIST", "MISSION_COUNT", "MISSION_REQUEST_INT", "MISSION_REQUEST",
                    "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT")
#: MAVLink 2 message ids are 24 bits
MAX_MSG_ID = 0xFFFFFF
#: longest SET_MESSAGE_INTERVAL accepted (about 2.8 h); beyond is malformed
MAX_INTERVAL_US = 1e10
#: lockstep attachment command (COMMAND_LONG, any link): param1 0 = the vehicle's agent is
#: gone (detach, blocked until armed again or expected), 1 = expect an agent (the world
#: waits for its first answer), 2 = silence its API link for param3 steps from step param2,
#: 3 = hold the world at step param2 (IN_PROGRESS, then ACCEPTED once held), 4 = end the
#: hold at step param2
MAV_CMD_LOCKSTEP = mavlink2.MAV_CMD_USER_1
LOCK_FREE, LOCK_EXPECTED, LOCK_ATTACHED, LOCK_BLOCKED = "free", "expected", "attached", "blocked"
LOCK_GONE, LOCK_EXPECT, LOCK_SILENCE, LOCK_HOLD, LOCK_RESUME = 0, 1, 2, 3, 4  # MAV_CMD_LOCKSTEP param1
#: the longest scheduled API-link outage, steps
MAX_SILENCE_STEPS = 10_000
#: lockstep: a waiting step's telemetry is first re-sent after this long (wall s) to who has
#: not answered, or after twice what the last step waited for its answers if that is longer
#: (a swarm slower than 1/REEMIT_S steps a second is not re-sent every step); each further
#: re-send of that step waits twice as long as the one before, up to REEMIT_MAX_S
REEMIT_S = 0.25
REEMIT_MAX_S = 2.0
#: a link's due streams are kept per step residue while the streams' common period (steps)
#: is at most this (the default rates: 20 API, 50 GCS); a longer one is computed every step
DUE_PERIOD_MAX = 1000


def _f(x: float) -> float | None:
    return float(x) if isinstance(x, (int, float)) and math.isfinite(x) else None


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, link: "VehicleLink") -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        self.link.on_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        self.link.tx_errors += 1  # nobody listening (ICMP port unreachable): fine


class VehicleLink:
    """One UDP MAVLink link of one vehicle (kind ``api`` or ``gcs``). ``dest``: where its
    stream goes (None: only to who sent to it); ``peers``: more transports of this link
    (a TCP server: everything sent is written to them too)."""

    def __init__(self, server: "SitlServer", vehicle: Vehicle, kind: str, dest: tuple[str, int] | None) -> None:
        self.server = server
        self.vehicle = vehicle
        self.kind = kind
        self.dest = dest
        self.transport: asyncio.DatagramTransport | None = None
        self.rx = P.RxCounters()
        self.tx_packets = 0
        self.tx_errors = 0
        self.reply_to: tuple[str, int] | None = None
        self.peers: list = []
        self._burst: list[bytes] | None = None
        self.mission_tick: asyncio.TimerHandle | None = None  # a mission transfer's retry timer
        self.mav = P.new_codec(self._write, vehicle.sysid, 1)
        key = server.cfg.signing_key
        if key is not None:
            P.setup_signing(self.mav, key, allow_unsigned=lambda mid: mid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
                            link_id=1 if kind == "api" else 2)
        dt = server.cfg.model.kin.dt_s
        self.every_steps: dict[str, int] = {}
        self._due: dict[tuple[int, bool], tuple[str, ...]] = {}  # (k mod _period, lockstep) -> due()
        self._period = 0
        for name, hz in server.cfg.rates_hz[kind].items():
            self.set_rate(name, hz, dt)

    def set_rate(self, name: str, hz: float, dt_s: float) -> None:
        """0 Hz (or less) disables; faster than 1/Δt is served once per step."""
        self.every_steps[name] = 0 if hz <= 0 else max(1, int(round(1.0 / (hz * dt_s))))
        self._due.clear()

    def due(self, k: int, lock: bool) -> tuple[str, ...]:
        """The streams this link sends at step ``k``, in :data:`STREAM_ORDER`: a stream every
        ``every_steps`` steps (at k % every == 0), and in lockstep the API link's
        :data:`LOCKSTEP_TRIO` every step. Kept per residue of ``k`` modulo the streams'
        common period (while that is short); a rate change forgets them."""
        key = (k % self._period if self._period else k, lock)
        names = self._due.get(key)
        if names is None:
            if not self._due:
                period = math.lcm(*(e for e in self.every_steps.values() if e > 0), 1)
                self._period = period if period <= DUE_PERIOD_MAX else 0
                key = (k % self._period if self._period else k, lock)
            forced = lock and self.kind == "api"
            names = tuple(name for name in STREAM_ORDER
                          if (forced and name in LOCKSTEP_TRIO) or ((e := self.every_steps.get(name, 0)) and k % e == 0))
            if self._period:
                self._due[key] = names
        return names

    async def start(self, host: str, port: int = 0) -> None:
        """Bind to ``host:port`` (0: an ephemeral port)."""
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), local_addr=(host, port))

    @property
    def local_port(self) -> int:
        assert self.transport is not None
        return self.transport.get_extra_info("sockname")[1]

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()

    # ------------------------------------------------------------------ tx
    def _write(self, buf: bytes) -> None:
        if self._burst is not None:
            self._burst.append(bytes(buf))
        else:
            self._sendto(bytes(buf))

    def _sendto(self, data: bytes) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        if self.kind == "api" and self.server.silenced(self.vehicle.sysid):
            self.server.silenced_tx += 1
            return
        if self.dest is not None:
            self.transport.sendto(data, self.dest)
        self.tx_packets += 1
        if self.reply_to is not None and self.reply_to != self.dest:
            self.transport.sendto(data, self.reply_to)
        for peer in self.peers:
            peer.write(data)

    def begin_burst(self) -> None:
        self._burst = []

    def flush(self) -> None:
        """Send the burst's frames in order, packed into datagrams of at most ~1400 bytes."""
        frames, self._burst = self._burst or [], None
        chunk = b""
        for fr in frames:
            if chunk and len(chunk) + len(fr) > 1400:
                self._sendto(chunk)
                chunk = b""
            chunk += fr
        if chunk:
            self._sendto(chunk)

    # ------------------------------------------------------------------ rx
    def reset_rates(self) -> None:
        """The configured stream rates (a reboot forgets SET_MESSAGE_INTERVAL)."""
        dt = self.server.cfg.model.kin.dt_s
        self.every_steps = {}
        self._due.clear()
        for name, hz in self.server.cfg.rates_hz[self.kind].items():
            self.set_rate(name, hz, dt)

    def on_datagram(self, data: bytes, addr) -> None:
        if self.kind == "api" and self.server.silenced(self.vehicle.sysid):
            self.server.silenced_rx += 1
            return
        msgs = P.parse_datagram(self.mav, data, self.rx)
        if msgs and tuple(addr[:2]) != self.dest and (self.mav.signing.secret_key is None
                                                      or any(m.get_signed() for m in msgs)):
            # a client that does not listen on the convention port; with signing on only an
            # authenticated one (an unsigned HEARTBEAT must not redirect the telemetry)
            self.reply_to = tuple(addr[:2])
        self.deliver(msgs)

    def deliver(self, msgs: list) -> None:
        """Handle decoded messages that came in on this link (any of its transports)."""
        for m in msgs:
            try:
                self.server.handle(self, m)
            except Exception:  # a hostile field must never take the SITL down
                self.rx.rx_bad_values += 1
                log.debug("vehicle %d dropped %s", self.vehicle.sysid, m.get_type(), exc_info=True)


class SitlServer:
    """N vehicles in one world. ``await start()``, then ``await run()`` (until ``stop()``)."""

    def __init__(self, cfg: SitlConfig, scenario: Scenario) -> None:
        self.cfg = cfg
        self.scenario = scenario
        kin = cfg.model.kin
        self.kin = kin
        n = cfg.n_vehicles
        self.physics = Physics(scenario, n, cfg.model, hold_movers=cfg.clock == LOCKSTEP)
        self.vehicles = [Vehicle(i + 1, cfg.autopilot, (float(self.state[i, 0]), float(self.state[i, 1])))
                         for i in range(n)]
        for v in self.vehicles:
            v.lockstep = cfg.clock == LOCKSTEP
        #: each vehicle's own origin and clock (sim_sitl.frames)
        self.frames = SitlFrames(cfg, [v.home_xy_m for v in self.vehicles])
        self.links: list[tuple[VehicleLink, VehicleLink | None]] = []
        #: where every vehicle's endpoints are (:mod:`uavbridge.mavlink.endpoints`)
        self.plan = cfg.ports
        self.tcp_servers: list[TcpServer] = []
        self.step_index = 0
        self._stop = asyncio.Event()
        self._setpoint_event = asyncio.Event()
        self._last_wait_s = 0.0  # how long the last lockstep step waited for its answers (wall)
        self._tasks: list[asyncio.Task] = []
        self._hb_state: dict[int, tuple] = {}
        #: lockstep attachment per sysid (see the module docstring)
        self.attachment: dict[int, str] = {v.sysid: LOCK_EXPECTED if v.sysid <= cfg.lockstep_expect else LOCK_FREE
                                           for v in self.vehicles}
        self._answered: dict[int, int] = {}
        self._active_at_emit: set[int] = set()  # legacy gating (lockstep_expect == 0)
        #: detached by the watchdog, not gated as a legacy active vehicle until it answers again
        self._straggling: set[int] = set()  # sysid -> stamp of its latest answer for the current step
        self._was_armed: dict[int, bool] = {v.sysid: False for v in self.vehicles}
        self._was_crashed: dict[int, bool] = {v.sysid: False for v in self.vehicles}
        self._swarm_started = False
        self._values_step = -1
        self._values: list[tuple] = []
        self._world_xy: list[tuple[float, float]] = []
        self._geo_values: dict[int, tuple[int, float, tuple[int, int, int, int]]] = {}  # row -> (step, down, _geo)
        self._scan_lists: list[list[int]] = []  # lockstep: vehicles active when this step's telemetry went out
        self.steps_done = 0
        self.heartbeats_sent = 0  # by the 1 Hz timer
        self.lockstep_timeouts = 0  # steps that waited a whole watchdog period
        self.lockstep_resends = 0  # re-sends of a waiting step's telemetry (REEMIT_S)
        self.lockstep_stragglers = 0  # vehicles detached by the watchdog
        self.lockstep_detaches = 0  # vehicles detached by disarm / crash / reboot / command
        #: scheduled API-link outages: sysid -> (first step, first step after)
        self.silences: dict[int, tuple[int, int]] = {}
        self.silenced_tx = 0  # datagrams not sent on a silenced API link
        self.silenced_rx = 0  # datagrams dropped from a silenced API link
        #: scheduled holds: step -> who asked (link, sysid, compid: the final COMMAND_ACK's target)
        self.holds: dict[int, list[tuple[VehicleLink, int, int]]] = {}
        self.held_at: int | None = None  # the step the world holds at now
        self.lockstep_holds = 0  # holds carried out
        self.started_wall = time.monotonic()
        self._gcs_copies = Deduper()  # a broadcasting ground station's copies (sim_sitl.dedupe)
        self.on_step: Callable[[int], None] | None = None  # test/bench hook, called after each step

    # ------------------------------------------------------------------ physics (sim_sitl.physics)
    @property
    def state(self) -> np.ndarray:
        """(N, 4) true vehicle states [x_north, y_east, heading, speed]."""
        return self.physics.state

    @property
    def world(self) -> World:
        return self.physics.world

    @property
    def scan(self) -> np.ndarray:
        return self.physics.scan

    @property
    def now_s(self) -> float:
        return self.step_index * self.kin.dt_s

    @property
    def time_boot_ms(self) -> int:
        """Simulated time of this step, ms (every vehicle's time_boot_ms with one shared clock)."""
        return self.step_index * int(round(self.kin.dt_s * 1000))

    def vehicle_ms(self, sysid: int) -> int:
        """Vehicle ``sysid``'s own time_boot_ms at this step (its lockstep stamp)."""
        return self.frames.time_boot_ms(sysid - 1, self.time_boot_ms)

    def api_port(self, sysid: int) -> int:
        """The remote port vehicle ``sysid``'s API stream goes to."""
        return self.plan.api_port(sysid)

    async def start(self) -> None:
        host, plan = self.cfg.host, self.plan
        for v in self.vehicles:
            e = plan.endpoint(v.sysid)
            api = VehicleLink(self, v, "api", (host, e.api_port))
            gcs = None
            if e.gcs_port is not None or e.tcp_port is not None:  # the TCP server is a GCS transport
                gcs = VehicleLink(self, v, "gcs", None if e.gcs_port is None else (host, e.gcs_port))
            self.links.append((api, gcs))
            await self._bind(api.start(host, e.api_local_port or 0), f"UDP {host}:{e.api_local_port or 0}",
                             f"vehicle {v.sysid}'s API socket")
            if gcs is not None:
                await self._bind(gcs.start(host, e.gcs_local_port or 0), f"UDP {host}:{e.gcs_local_port or 0}",
                                 f"vehicle {v.sysid}'s GCS socket")
            if gcs is not None and e.tcp_port is not None:
                tcp = TcpServer(gcs)
                self.tcp_servers.append(tcp)
                await self._bind(tcp.start(host, e.tcp_port), f"TCP {host}:{e.tcp_port}",
                                 f"vehicle {v.sysid}'s MAVLink TCP server")
        self._tasks = [asyncio.create_task(self._heartbeat_loop(), name="sitl-heartbeat"),
                       asyncio.create_task(self._physics_loop(), name="sitl-physics")]
        log.info("SITL up: %d %s vehicles, %s clock, API ports %d.., GCS port %s, TCP ports %s", len(self.vehicles),
                 self.cfg.autopilot, self.cfg.clock, self.api_port(1), plan.gcs_port, plan.tcp_port(1))

    async def _bind(self, aw, where: str, what: str) -> None:
        """Await a socket's bind; on failure close what is open and say which port."""
        try:
            await aw
        except OSError as exc:
            await self.close()
            reason = os.strerror(exc.errno) if exc.errno else str(exc)
            raise OSError(exc.errno, f"{what} on {where}: {reason}") from None

    async def run(self) -> None:
        """Until :meth:`stop` (or a task fails: its exception propagates)."""
        stop = asyncio.create_task(self._stop.wait())
        done, _ = await asyncio.wait([stop, *self._tasks], return_when=asyncio.FIRST_COMPLETED)
        for t in done:
            if t is not stop and t.exception() is not None:
                await self.close()
                raise t.exception()  # type: ignore[misc]
        stop.cancel()
        await self.close()

    def stop(self) -> None:
        self._stop.set()

    async def close(self) -> None:
        for t in reversed(self._tasks):
            t.cancel()
        for t in reversed(self._tasks):
            try:
                await t
            except (asyncio.CancelledError, Exception):
                pass
        self._tasks = []
        for tcp in reversed(self.tcp_servers):
            tcp.close()
        self.tcp_servers = []
        for api, gcs in reversed(self.links):
            if gcs is not None:
                gcs.close()
            api.close()
        await asyncio.sleep(0)  # the loop releases the sockets

    async def __aenter__(self) -> "SitlServer":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    def all_links(self):
        for api, gcs in self.links:
            yield api
            if gcs is not None:
                yield gcs

    def stats(self) -> dict:
        """Robustness and activity counters, summed over vehicles and links."""
        out: dict[str, int | float] = {}
        for link in self.all_links():
            for k, val in link.rx.as_dict().items():
                out[k] = out.get(k, 0) + val
            out["tx_packets"] = out.get("tx_packets", 0) + link.tx_packets
        for v in self.vehicles:
            for k, val in (*v.counters.items(), *v.mission.counters.items()):
                out[k] = out.get(k, 0) + val
            out["fence_breaches"] = out.get("fence_breaches", 0) + v.fence.count
        out["steps"] = self.step_index
        out["lockstep_timeouts"] = self.lockstep_timeouts
        out["lockstep_stragglers"] = self.lockstep_stragglers
        out["lockstep_detaches"] = self.lockstep_detaches
        out["lockstep_holds"] = self.lockstep_holds
        out["lockstep_resends"] = self.lockstep_resends
        out["silenced_tx"] = self.silenced_tx
        out["silenced_rx"] = self.silenced_rx
        out["sim_time_s"] = round(self.now_s, 3)
        return out

    # ------------------------------------------------------------------ clock
    async def _heartbeat_loop(self) -> None:
        """1 Hz on its own wall-clock timer: never waits for physics or clients."""
        nxt = time.monotonic()
        while True:
            for api, gcs in self.links:
                for link in (api, gcs):
                    if link is not None:
                        self._send_heartbeat(link)
                        self.heartbeats_sent += 1
            nxt += 1.0
            delay = nxt - time.monotonic()
            if delay < -1.0:
                nxt = time.monotonic() + 1.0
                delay = 1.0
            await asyncio.sleep(max(0.0, delay))

    def _active(self) -> list[Vehicle]:
        return [v for v in self.vehicles if v.under_setpoint_control(self.now_s)]

    def gated(self) -> list[int]:
        """Lockstep: the sysids the world waits for (expected or attached; without
        ``lockstep_expect``, also a legacy client's vehicle that was under setpoint control
        when this step's telemetry went out and still is)."""
        silences = self.silences  # (no outage scheduled: none to look up)
        out = [i for i, st in self.attachment.items() if (st == LOCK_ATTACHED or st == LOCK_EXPECTED)
               and not (silences and self.silenced(i))]
        if self.cfg.lockstep_expect == 0 and self._active_at_emit:
            now = self.now_s
            out += [v.sysid for v in self.vehicles if v.sysid in self._active_at_emit and v.sysid not in out
                    and v.sysid not in self._straggling and self.attachment[v.sysid] == LOCK_FREE
                    and v.under_setpoint_control(now)]
        return out

    def silenced(self, sysid: int) -> bool:
        """Vehicle ``sysid``'s API link is in a scheduled outage at this step."""
        span = self.silences.get(sysid)
        return span is not None and span[0] <= self.step_index < span[1]

    def _missing(self) -> list[int]:
        """The gated vehicles whose answer to this step (their :meth:`vehicle_ms` stamp) is
        not in yet (recomputed at each wake of a waiting step: N entries)."""
        answered, stamp, sim_ms = self._answered, self.frames.time_boot_ms, self.time_boot_ms
        return [i for i in self.gated() if answered.get(i) != stamp(i - 1, sim_ms)]

    def _set_attachment(self, sysid: int, state: str, why: str) -> None:
        old = self.attachment.get(sysid)
        if old == state:
            return
        self.attachment[sysid] = state
        if old in (LOCK_EXPECTED, LOCK_ATTACHED) and state not in (LOCK_EXPECTED, LOCK_ATTACHED):
            self.lockstep_detaches += 1
        if self.cfg.clock == LOCKSTEP:
            log.info("lockstep: vehicle %d %s -> %s at step %d (%s)", sysid, old, state, self.step_index, why)
        self._wake_lockstep()

    def _update_attachment(self) -> None:
        """Detach on disarm (blocked until armed again) and on a crash (free)."""
        for v in self.vehicles:
            st = self.attachment[v.sysid]
            if self._was_armed[v.sysid] and not v.armed and st in (LOCK_EXPECTED, LOCK_ATTACHED):
                self._set_attachment(v.sysid, LOCK_BLOCKED, "disarmed")
            elif st == LOCK_BLOCKED and v.armed and not self._was_armed[v.sysid]:
                self._set_attachment(v.sysid, LOCK_FREE, "armed again")
            if v.crashed and not self._was_crashed[v.sysid] and st == LOCK_ATTACHED:
                self._set_attachment(v.sysid, LOCK_FREE, "crashed")
            self._was_armed[v.sysid] = v.armed
            self._was_crashed[v.sysid] = v.crashed

    async def _physics_loop(self) -> None:
        cfg = self.cfg
        period = self.kin.dt_s / cfg.speed
        self._emit_step()
        next_wall = time.monotonic() + period
        while True:
            if cfg.clock == LOCKSTEP and self.gated():
                await self._wait_answers()
                next_wall = time.monotonic() + period
            else:
                delay = next_wall - time.monotonic()
                if delay < -0.5:  # fell far behind (loaded machine): do not burst-catch-up
                    next_wall = time.monotonic()
                    delay = 0.0
                await asyncio.sleep(max(0.0, delay))
                next_wall += period
            if (cfg.clock == LOCKSTEP and cfg.lockstep_expect == 0 and not self._swarm_started
                    and self._active()):
                await self._swarm_barrier()  # right before the step: nobody flies it alone
            self.step()
            self._update_attachment()
            if self.step_index in self.holds:
                await self._hold()
            self._emit_step()
            if self.on_step is not None:
                self.on_step(self.step_index)

    async def _wait_answers(self) -> None:
        """Lockstep: until every expected or attached vehicle answered this step; the
        step's telemetry is re-sent to who has not every REEMIT_S; after the watchdog
        (``lockstep_grace_s``) the silent ones are reported and detached."""
        t0 = time.monotonic()
        await asyncio.sleep(0)
        every = min(REEMIT_MAX_S, max(REEMIT_S, 2.0 * self._last_wait_s))
        while True:
            missing = self._missing()
            if not missing:
                self._last_wait_s = time.monotonic() - t0
                return
            waited = time.monotonic() - t0
            # an expected vehicle that never answered has an agent still starting (24
            # processes importing on a loaded machine take long): its liveness is what the
            # ground station says (param1 0 when the process is gone), not this watchdog
            hung = [i for i in missing if not self._starting(i)]
            if waited >= self.cfg.lockstep_grace_s and hung:
                self.lockstep_timeouts += 1
                for sysid in hung:
                    self.lockstep_stragglers += 1
                    log.error("lockstep: vehicle %d did not answer step %d within %.0f s (watchdog): detached; its "
                              "setpoint-loss failsafe takes over", sysid, self.step_index, self.cfg.lockstep_grace_s)
                    self._set_attachment(sysid, LOCK_FREE, "watchdog")
                    self._straggling.add(sysid)
                return
            self._setpoint_event.clear()
            try:
                left = self.cfg.lockstep_grace_s - waited
                async with asyncio.timeout(min(every, left) if left > 0 else every):
                    await self._setpoint_event.wait()
            except TimeoutError:
                self._emit_step(resend=set(missing))
                self.lockstep_resends += 1
                every = min(REEMIT_MAX_S, 2.0 * every)

    async def _hold(self) -> None:
        """Lockstep: the world holds at this step (before its telemetry) until the hold is
        ended (MAV_CMD_LOCKSTEP param1 4) or the watchdog; the final COMMAND_ACK tells who
        asked that the world is there."""
        k = self.step_index
        waiters = self.holds.pop(k)
        holding = self.cfg.clock == LOCKSTEP and bool(self.gated())
        for link, sysid, compid in waiters:
            link.mav.command_ack_send(MAV_CMD_LOCKSTEP, ACCEPTED if holding else FAILED, 0, 0, sysid, compid)
        if not holding:
            log.warning("lockstep: hold at step %d not kept: nobody is expected or attached", k)
            return
        self.held_at = k
        self.lockstep_holds += 1
        log.info("lockstep: holding at step %d", k)
        if not await self._wait_until(lambda: self.held_at != k):
            log.error("lockstep: hold at step %d not ended within %.0f s (watchdog): going on", k,
                      self.cfg.lockstep_grace_s)
        self.held_at = None

    async def _wait_until(self, done: Callable[[], bool]) -> bool:
        """Wait until ``done()`` holds, checked whenever a datagram or command may have
        changed it (``_setpoint_event``); False when the watchdog (``lockstep_grace_s``, the
        only wall clock) ran out first."""
        t0 = time.monotonic()
        while not done():
            left = self.cfg.lockstep_grace_s - (time.monotonic() - t0)
            if left <= 0:
                return False
            self._setpoint_event.clear()
            try:
                async with asyncio.timeout(left):
                    await self._setpoint_event.wait()
            except TimeoutError:
                pass
        return True

    def _hold_command(self, link: VehicleLink, action: int, step: float | None, src: tuple[int, int]) -> int:
        """MAV_CMD_LOCKSTEP param1 3 (hold at step ``step``) / 4 (end that hold)."""
        k = P.integral(step, 0, 2**31 - 1)
        if k is None:
            return DENIED
        if action == LOCK_RESUME:
            self.holds.pop(k, None)
            if self.held_at == k:
                self.held_at = None
                log.info("lockstep: hold at step %d ended", k)
            return ACCEPTED
        if self.cfg.clock != LOCKSTEP:
            return DENIED
        if self.held_at == k:
            return ACCEPTED  # a retransmission: the world is there
        if k <= self.step_index:
            log.warning("lockstep: hold at step %d refused at step %d (too late)", k, self.step_index)
            return FAILED
        waiters = self.holds.setdefault(k, [])
        if not any(w[0] is link and w[1:] == src for w in waiters):
            waiters.append((link, *src))
        return mavlink2.MAV_RESULT_IN_PROGRESS

    def _starting(self, sysid: int) -> bool:
        """Expected and no answer since (power-on, or MAV_CMD_LOCKSTEP param1 1): its agent
        is starting."""
        return self.attachment[sysid] == LOCK_EXPECTED and sysid not in self._answered

    def _hovering(self) -> list[Vehicle]:
        """Armed, airborne vehicles not (yet) under setpoint control, whose client is not
        known to be gone (MAV_CMD_LOCKSTEP param1 0: blocked)."""
        return [v for v in self.vehicles if v.armed and v.airborne and not v.crashed and v.mode != "land"
                and self.attachment[v.sysid] != LOCK_BLOCKED and not v.under_setpoint_control(self.now_s)]

    async def _swarm_barrier(self) -> None:
        """Lockstep without ``lockstep_expect`` (legacy clients that answer only under
        setpoint control): once a vehicle is under setpoint control, the world waits (no
        step) until every other armed, airborne vehicle is under setpoint control too or
        known to be out (:meth:`_hovering`), so a swarm starts its controlled flight at one
        step; the watchdog (``lockstep_grace_s``) is the only wall clock."""
        if not await self._wait_until(lambda: not self._hovering()):
            self.lockstep_timeouts += 1
            log.error("lockstep: vehicle(s) %s not under setpoint control within %.0f s (watchdog); "
                      "starting without them", [v.sysid for v in self._hovering()], self.cfg.lockstep_grace_s)
        self._swarm_started = True

    # ------------------------------------------------------------------ world step
    def step(self) -> None:
        """Advance the world one Δt: the flight stacks' checks, then the physics (the shared
        pipeline's vehicle side), the vertical channel, and the contacts."""
        kin = self.kin
        now = self.now_s
        n = len(self.vehicles)
        for v in self.vehicles:
            v.check_boot(now)
            v.check_failsafe(now)
            v.check_auto_disarm(now)
        vel = np.zeros((n, 2))
        rate = np.zeros(n)
        has_rate = np.zeros(n, bool)
        flying = np.zeros(n, bool)
        vz: list[float | None] = [None] * n
        for i, v in enumerate(self.vehicles):
            outs = auto.mission_step(v, self._pose(i), self._to_local(i), self.cfg.home_alt_m)
            for link in self.links[i] if outs and i < len(self.links) else ():
                if link is not None:
                    self._send_out(link, outs)
        for i, v in enumerate(self.vehicles):
            vv, wr, vz[i] = v.flown(self._pose(i))
            vel[i] = vv
            if wr is not None:
                rate[i] = wr
                has_rate[i] = True
            flying[i] = v.phase == AIR and not v.crashed
        self.physics.step(vel, rate, has_rate, flying)
        for i, v in enumerate(self.vehicles):
            v.vertical_step(kin.dt_s, self.cfg.climb_rate_m_s, self.cfg.descent_rate_m_s, now + kin.dt_s, vz[i])
        self.step_index += 1
        self.steps_done += 1
        self._collisions()
        self._fence_check()

    def _to_local(self, i: int):
        """(lat, lon) degrees -> (north, east) in vehicle row i's own local frame."""
        cfg = self.cfg
        return lambda lat, lon: self.frames.local_xy(i, *geodesy.geo_to_ned(lat, lon, cfg.home_lat_deg,
                                                                            cfg.home_lon_deg))

    def _pose(self, i: int) -> Pose:
        """What vehicle row i's flight stack knows of itself now (true state: no estimator)."""
        st = self.state[i]
        n, e = self.frames.local_xy(i, float(st[0]), float(st[1]))  # its own LOCAL_NED frame (its EKF origin)
        return Pose(n, e, self.vehicles[i].down_m, float(st[2]))

    def _fence_check(self) -> None:
        """The arena as geofence (:mod:`sim_sitl.fence`): breach state per vehicle, a
        STATUSTEXT at each new breach of an airborne vehicle."""
        lo, hi = self.world.arena_min_m[0], self.world.arena_max_m[0]
        lo, hi = (float(lo[0]), float(lo[1])), (float(hi[0]), float(hi[1]))
        for i, v in enumerate(self.vehicles):
            x, y = float(self.state[i, 0]), float(self.state[i, 1])
            if v.fence.update(v.airborne and in_breach(x, y, lo, hi), self.time_boot_ms):
                v.text(mavlink2.MAV_SEVERITY_WARNING, "Geofence breach: stopped at the arena edge")

    def _collisions(self) -> None:
        airborne = np.array([v.airborne for v in self.vehicles])
        alive = np.array([v.airborne and not v.crashed for v in self.vehicles])
        hit, new_touch = self.physics.contacts(airborne, alive)
        for i, v in enumerate(self.vehicles):
            if not alive[i]:
                continue
            if hit[i]:
                self._crash(i, "obstacle")
            elif new_touch[i]:
                self._crash(i, f"vehicle {new_touch[i][0]}")

    def _crash(self, i: int, what: str) -> None:
        v = self.vehicles[i]
        v.crashed = True
        v.counters["collisions"] += 1
        v.setpoint = None
        self.physics.stop(i)
        v.mode = P.HOLD_MODE[v.personality] if v.mode == v.offboard_mode else v.mode
        v.text(mavlink2.MAV_SEVERITY_CRITICAL, f"Collision with {what}: stopped")
        log.warning("vehicle %d collided with %s at step %d", v.sysid, what, self.step_index)

    # ------------------------------------------------------------------ telemetry
    def _emit_step(self, resend: set[int] | None = None) -> None:
        """This step's telemetry; ``resend``: again, to these vehicles' API links only
        (with a HEARTBEAT first), for a lockstep step still waiting for their answers."""
        k = self.step_index
        lock = self.cfg.clock == LOCKSTEP
        if resend is None and lock and self.cfg.lockstep_expect == 0:
            self._active_at_emit = {v.sysid for v in self._active()}
        for i, (api, gcs) in enumerate(self.links):
            if resend is not None:
                if self.vehicles[i].sysid not in resend:
                    continue
                if self.attachment[self.vehicles[i].sysid] == LOCK_EXPECTED:
                    self._send_heartbeat(api)  # an agent starting: it waits for one
            else:
                sysid = self.vehicles[i].sysid
                if self.silences.get(sysid, (0, -1))[1] == k:
                    self._hb_state.pop(sysid, None)  # the outage is over: the state now, first
                self._heartbeat_if_changed(self.vehicles[i])  # before this step's telemetry
            values = ms = None  # what every stream of vehicle i needs this step, computed once
            for link in (api, gcs):
                if link is None or (resend is not None and link.kind != "api"):
                    continue
                link.begin_burst()
                v = link.vehicle
                for name in link.due(k, lock):
                    if name == "POSITION_TARGET_LOCAL_NED" and not v.under_setpoint_control(self.now_s):
                        continue
                    if ms is None:
                        values, ms = self._step_values()[i], self.vehicle_ms(v.sysid) & 0xFFFFFFFF
                    self._send_stream(link, i, name, values, ms)
                if resend is None:
                    self._flush_text(link, v)
                link.flush()
            if resend is None:
                self.vehicles[i].statustext.clear()

    def _heartbeat_if_changed(self, v: Vehicle) -> None:
        """An extra HEARTBEAT right after an arming or mode change (the 1 Hz timer runs
        regardless), so clients see the new state without waiting up to a second."""
        key = (v.armed, v.mode, v.system_status())
        if self._hb_state.get(v.sysid) != key:
            self._hb_state[v.sysid] = key
            for link in self.links[v.sysid - 1]:
                if link is not None:
                    self._send_heartbeat(link)

    def _flush_text(self, link: VehicleLink, v: Vehicle) -> None:
        for sev, text in v.statustext:
            link.mav.statustext_send(sev, text.encode("ascii", "replace"))

    def _geo(self, i: int) -> tuple[int, int, int, int]:
        """(lat e7, lon e7, alt AMSL mm, relative alt mm) of vehicle row i (kept for the
        step's other links while its altitude is the same)."""
        self._step_values()
        down = self.vehicles[i].down_m
        got = self._geo_values.get(i)
        if got is not None and got[0] == self._values_step and got[1] == down:
            return got[2]
        x, y = self._world_xy[i]
        geo = self.frames.global_int(x, y, down)
        self._geo_values[i] = (self._values_step, down, geo)
        return geo

    def _step_values(self) -> list[tuple]:
        """Per vehicle, the floats every stream of this step needs (computed once per step):
        (x, y, heading, vn, ve, yaw_wrapped, yaw_rate), x and y in the vehicle's own local
        frame (sim_sitl.frames; the world's with shared origins)."""
        if self._values_step != self.step_index:
            vals = self.physics.telemetry_values()
            self._world_xy = [(x, y) for x, y, *_ in vals]
            if self.frames.separate:
                vals = [(*self.frames.local_xy(i, x, y), *rest) for i, (x, y, *rest) in enumerate(vals)]
            self._values = vals
            self._scan_lists = self.scan.tolist()
            self._values_step = self.step_index
        return self._values

    def _send_stream(self, link: VehicleLink, i: int, name: str, values: tuple | None = None,
                     ms: int | None = None) -> None:
        """One stream message of vehicle row i; ``values``, ``ms``: its :meth:`_step_values`
        row and time_boot_ms of this step, when the caller has them."""
        v = self.vehicles[i]
        mav = link.mav
        send, M = P.send_frame, mavlink2  # the step's streams: pymavlink's frames, without its message objects
        x, y, hdg, vn, ve, yaw, rate = self._step_values()[i] if values is None else values
        if ms is None:
            ms = self.vehicle_ms(v.sysid) & 0xFFFFFFFF
        if name == "SYSTEM_TIME":
            send(mav, M.MAVLink_system_time_message, self.frames.unix_us(self.time_boot_ms), ms)
        elif name == "GPS_GLOBAL_ORIGIN":
            lat, lon, alt = self.frames.origin_int(i)
            send(mav, M.MAVLink_gps_global_origin_message, lat, lon, alt, (ms * 1000) & 0xFFFFFFFFFFFFFFFF)
        elif name == "OBSTACLE_DISTANCE":
            sensor = self.cfg.model.sensor
            send(mav, M.MAVLink_obstacle_distance_message, ms * 1000, mavlink2.MAV_DISTANCE_SENSOR_LASER,
                 self._scan_lists[i], 0, sensor.min_distance_cm, sensor.max_distance_cm, float(sensor.increment_deg),
                 0.0, mavlink2.MAV_FRAME_LOCAL_NED)
        elif name == "ATTITUDE":
            send(mav, M.MAVLink_attitude_message, ms, 0.0, 0.0, yaw, 0.0, 0.0, rate)
        elif name == "LOCAL_POSITION_NED":
            send(mav, M.MAVLink_local_position_ned_message, ms, x, y, v.down_m, vn, ve, v.vz_flown_m_s)
        elif name == "GLOBAL_POSITION_INT":
            lat, lon, alt, rel = self._geo(i)
            send(mav, M.MAVLink_global_position_int_message, ms, lat, lon, alt, rel, int(round(vn * 100)),
                 int(round(ve * 100)), int(round(v.vz_flown_m_s * 100)), int(round(math.degrees(hdg) * 100)) % 36000)
        elif name == "POSITION_TARGET_LOCAL_NED":
            vv, wr, vz = v.flown(self._pose(i))
            mask = P.TYPEMASK_VELOCITY_YAW_RATE if wr is not None else P.TYPEMASK_VELOCITY
            send(mav, M.MAVLink_position_target_local_ned_message, ms, mavlink2.MAV_FRAME_LOCAL_NED, mask, 0.0, 0.0,
                 0.0, float(vv[0]), float(vv[1]), float(vz or 0.0), 0.0, 0.0, 0.0, 0.0, float(wr or 0.0))
        elif name == "SYS_STATUS":
            # every field given, the extensions at pymavlink's defaults (0): the frame of sys_status_send
            health = SENSORS | (PREARM if v.prearm_ok() or v.armed else 0) | (0 if v.fence.breached else GEOFENCE)
            send(mav, M.MAVLink_sys_status_message, SENSORS | PREARM | GEOFENCE, SENSORS | PREARM | GEOFENCE, health,
                 100, 16200, 500, 90, 0, 0, 0, 0, 0, 0, 0, 0, 0)
        elif name == "MISSION_CURRENT":
            self._send_out(link, [v.mission.current_message()])
        elif name == "FENCE_STATUS":
            f = v.fence.status_fields()
            send(mav, M.MAVLink_fence_status_message, f["breach_status"], f["breach_count"], f["breach_type"],
                 f["breach_time"], f["breach_mitigation"])
        elif name == "EXTENDED_SYS_STATE":
            send(mav, M.MAVLink_extended_sys_state_message, mavlink2.MAV_VTOL_STATE_UNDEFINED, v.landed_state())
        elif name == "BATTERY_STATUS":
            send(mav, M.MAVLink_battery_status_message, 0, mavlink2.MAV_BATTERY_FUNCTION_ALL,
                 mavlink2.MAV_BATTERY_TYPE_LIPO, 2500, BATTERY_CELLS_MV, 500, -1, -1, 90, 0, 0, (0, 0, 0, 0), 0, 0)
        elif name == "HOME_POSITION":
            self._send_home(link, i)

    def _send_home(self, link: VehicleLink, i: int) -> None:
        v = self.vehicles[i]
        lat, lon, alt, hx, hy, hz = self.frames.home_fields(i, v.home_xy_m)
        link.mav.home_position_send(lat, lon, alt, float(hx), float(hy), hz, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                    (self.vehicle_ms(v.sysid) * 1000) & 0xFFFFFFFFFFFFFFFF)

    def _send_heartbeat(self, link: VehicleLink) -> None:
        v = link.vehicle
        link.mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, P.MAV_AUTOPILOT[v.personality], v.base_mode(),
                                v.custom_mode(), v.system_status())

    # ------------------------------------------------------------------ rx handling
    def handle(self, link: VehicleLink, m, routed: bool = False) -> None:
        t = m.get_type()
        v = link.vehicle
        tgt = getattr(m, "target_system", 0)
        named = isinstance(tgt, int) and 1 <= tgt <= len(self.vehicles)
        if link.kind == "gcs" and not routed and self._gcs_copies.is_copy(tgt if named else v.sysid,
                                                                          bytes(m.get_msgbuf()), time.monotonic()):
            return  # the copy a broadcasting ground station sent to another vehicle's socket (sim_sitl.dedupe)
        if link.kind == "gcs" and named and tgt != v.sysid:
            # a ground station on one port answers whichever vehicle spoke last: route its
            # message to the vehicle it names (like a MAVLink router)
            other = self.links[tgt - 1][1]
            if other is not None:
                self.handle(other, m, routed=True)
            return
        if t == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(link, v, m)
        elif t == "SET_POSITION_TARGET_GLOBAL_INT":
            self._on_setpoint(link, v, m, global_int=True)
        elif t in MISSION_MESSAGES:
            if m.target_system == v.sysid:
                self._send_out(link, v.mission.on_message(m, time.monotonic()))
                self._mission_timer(link)
        elif t == "FILE_TRANSFER_PROTOCOL":
            if m.target_system in (0, v.sysid):
                payload = ftp.nak(m.payload)
                if payload is not None:
                    link.mav.file_transfer_protocol_send(0, m.get_srcSystem(), m.get_srcComponent(), payload)
        elif t == "COMMAND_LONG":
            if m.target_system not in (0, v.sysid):
                return
            res = self._command(link, v, m.command, (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7),
                                (m.get_srcSystem(), m.get_srcComponent()))
            self._ack(link, m, res)
        elif t == "COMMAND_INT":
            if m.target_system not in (0, v.sysid):
                return
            res = self._command(link, v, m.command, command_int.params_of(m), (m.get_srcSystem(), m.get_srcComponent()),
                                frame=int(m.frame))
            self._ack(link, m, res)
        elif t == "SET_MODE":
            if m.target_system != v.sysid:
                return
            cm = int(m.custom_mode)
            if v.personality == P.PX4:
                res = v.set_mode_custom(m.base_mode, (cm >> 16) & 0xFF, (cm >> 24) & 0xFF, self.now_s)
            else:
                res = v.set_mode_custom(m.base_mode, cm, 0, self.now_s)
            link.mav.command_ack_send(mavlink2.MAVLINK_MSG_ID_SET_MODE, res, 0, 0, m.get_srcSystem(), m.get_srcComponent())
            self._heartbeat_if_changed(v)
            self._wake_lockstep()
        elif t == "PARAM_REQUEST_LIST":
            if m.target_system in (0, v.sysid):
                names = v.param_names()
                for idx, name in enumerate(names):
                    self._param_value(link, v, name, idx)
        elif t == "PARAM_REQUEST_READ":
            if m.target_system in (0, v.sysid):
                names = v.param_names()
                pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
                if m.param_index >= 0:
                    if m.param_index < len(names):
                        self._param_value(link, v, names[m.param_index], m.param_index)
                elif pid in v.params:
                    self._param_value(link, v, pid, names.index(pid))
        elif t == "PARAM_SET":
            if m.target_system in (0, v.sysid):
                pid = m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")
                if pid in v.params:
                    v.set_param(pid, float(m.param_value))
                    self._param_value(link, v, pid, v.param_names().index(pid))
        elif t == "TIMESYNC":
            if m.tc1 == 0:
                now_ns = int(time.monotonic() * 1e9)
                link.mav.timesync_send(now_ns, m.ts1)
        elif t == "PING":
            if m.target_system == 0:
                link.mav.ping_send(m.time_usec, m.seq, m.get_srcSystem(), m.get_srcComponent())

    def _param_value(self, link: VehicleLink, v: Vehicle, name: str, idx: int) -> None:
        link.mav.param_value_send(name.encode("ascii"), float(v.params[name]), mavlink2.MAV_PARAM_TYPE_REAL32,
                                  len(v.params), idx)

    def _send_out(self, link: VehicleLink, outs: list[Out]) -> None:
        """Send the messages a pure protocol module returned (:class:`sim_sitl.mission.Out`)."""
        for o in outs:
            getattr(link.mav, o.name.lower() + "_send")(**o.fields)

    def _mission_timer(self, link: VehicleLink) -> None:
        """While a mission transfer is in progress, its retries and timeout every
        MISSION_RETRY_S (wall clock, on the link the transfer came from)."""
        v = link.vehicle
        if not v.mission.busy or link.mission_tick is not None:
            return

        def tick() -> None:
            link.mission_tick = None
            if link.transport is None or link.transport.is_closing():
                return
            self._send_out(link, v.mission.tick(time.monotonic()))
            self._mission_timer(link)

        link.mission_tick = asyncio.get_running_loop().call_later(MISSION_RETRY_S, tick)

    def _ack(self, link: VehicleLink, m, res: int) -> None:
        link.mav.command_ack_send(m.command, res, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        v = link.vehicle
        self._flush_text(link, v)
        v.statustext.clear()
        self._heartbeat_if_changed(v)
        self._update_attachment()
        self._wake_lockstep()

    def _wake_lockstep(self) -> None:
        self._setpoint_event.set()

    def _command(self, link: VehicleLink, v: Vehicle, cmd: int, p: tuple[float, ...],
                 src: tuple[int, int] = (0, 0), frame: int | None = None) -> int:
        """MAV_RESULT of command ``cmd`` with params ``p`` from ``src`` (sysid, compid) to
        ``v``; ``frame``: a COMMAND_INT's (None: COMMAND_LONG)."""
        v.counters["commands"] += 1
        now = self.now_s
        fin = [_f(x) for x in p]
        if cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            action = P.integral(fin[0], 0, 1)  # 0 disarm, 1 arm; anything else is malformed
            if action is None:
                return DENIED
            force = fin[1] is not None and abs(fin[1] - FORCE_MAGIC) < 0.5
            return v.arm(action == 1, force, now)
        if cmd == mavlink2.MAV_CMD_DO_SET_MODE:
            return v.set_mode_custom(p[0], p[1], 0.0 if isinstance(p[2], float) and math.isnan(p[2]) else p[2], now)
        if cmd == mavlink2.MAV_CMD_NAV_TAKEOFF:
            if fin[6] is None and not math.isnan(p[6]):
                return DENIED  # ±inf: NaN alone means "default altitude"
            alt = p[6] if fin[6] is not None else math.nan
            return v.takeoff(alt, now, self.cfg.home_alt_m, amsl=v.personality == P.PX4)
        if cmd == mavlink2.MAV_CMD_NAV_LAND:
            return v.land()
        if cmd == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = P.integral(fin[0], 0, MAX_MSG_ID)
            us = fin[1]
            # interval µs: -1 disables, 0 = default rate, else (0, MAX_INTERVAL_US]
            if msg_id is None or us is None or not (us in (-1.0, 0.0) or 0.0 < us <= MAX_INTERVAL_US):
                return DENIED
            name = STREAM_IDS.get(msg_id)
            if name is None:
                return DENIED if msg_id != mavlink2.MAVLINK_MSG_ID_HEARTBEAT else ACCEPTED
            if us == 0:
                hz = self.cfg.rates_hz[link.kind].get(name, 0.0)
            elif us < 0:
                hz = 0.0
            else:
                hz = 1e6 / us
            link.set_rate(name, hz, self.kin.dt_s)
            return ACCEPTED
        if cmd == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            msg_id = P.integral(fin[0], 0, MAX_MSG_ID)
            if msg_id is None:
                return DENIED
            return self._request_message(link, msg_id)
        if cmd == mavlink2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            return self._reboot_command(v, fin)
        if cmd == MAV_CMD_LOCKSTEP:
            action = P.integral(fin[0], 0, 4)
            if action is None:
                return DENIED
            if action in (LOCK_HOLD, LOCK_RESUME):
                return self._hold_command(link, action, fin[1], src)
            if action == LOCK_SILENCE:
                first = P.integral(fin[1], 0, 2**31 - 1)
                n = P.integral(fin[2], 1, MAX_SILENCE_STEPS)
                if first is None or n is None:
                    return DENIED
                if first <= self.step_index:
                    # its telemetry is already out: the outage would not start where asked
                    log.warning("lockstep: silence of vehicle %d from step %d refused at step %d (too late)",
                                v.sysid, first, self.step_index)
                    return FAILED
                self.silences[v.sysid] = (first, first + n)
                log.info("lockstep: vehicle %d API link silent for steps %d..%d", v.sysid, first, first + n - 1)
                return ACCEPTED
            if action == LOCK_GONE:
                self._set_attachment(v.sysid, LOCK_BLOCKED, "agent gone")
            else:
                self._answered.pop(v.sysid, None)
                self._set_attachment(v.sysid, LOCK_EXPECTED, "agent expected")
            return ACCEPTED
        if cmd == mavlink2.MAV_CMD_DO_SET_MISSION_CURRENT:
            seq = P.integral(fin[0], -1, 0xFFFF)
            if seq is None or (seq >= 0 and not v.mission.set_current(seq)):
                return DENIED  # -1 (keep the current item) is accepted as is
            self._send_out(link, [v.mission.current_message()])
            return ACCEPTED
        if cmd in auto.COMMANDS:
            i = v.sysid - 1
            return auto.command(v, cmd, fin, frame, self._pose(i), self._to_local(i), self.cfg.home_alt_m, now)
        if cmd == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(link, mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        v.counters["commands_unsupported"] += 1
        return UNSUPPORTED

    def _reboot_command(self, v: Vehicle, fin: list[float | None]) -> int:
        """MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN: param1 0 = nothing for the autopilot, 1 =
        reboot (2 shutdown, 3 bootloader: unsupported here). Refused while armed unless
        param6 = REBOOT_SHUTDOWN_CONDITIONS_FORCE (PX4: DENIED, ArduPilot: FAILED)."""
        action = fin[0]
        if action is None or action != int(action):
            return DENIED
        if action == 0:
            return ACCEPTED
        if action != 1:
            v.counters["commands_unsupported"] += 1
            return UNSUPPORTED
        if v.armed and fin[5] != REBOOT_FORCE_MAGIC:
            v.text(mavlink2.MAV_SEVERITY_WARNING, "Reboot denied: armed (param6 forces)")
            return DENIED if v.personality == P.PX4 else FAILED
        self.restart_vehicle(v.sysid)
        return ACCEPTED

    def restart_vehicle(self, sysid: int) -> None:
        """Reboot vehicle ``sysid`` now: its flight stack restarts (see
        :meth:`Vehicle.reboot`), its body is put on the ground under its current
        horizontal position, its stream rates return to the configured ones, and
        lockstep no longer waits for it."""
        if not 1 <= sysid <= len(self.vehicles):
            raise ValueError(f"no vehicle {sysid} (1..{len(self.vehicles)})")
        i = sysid - 1
        v = self.vehicles[i]
        was = "airborne" if v.airborne else "on the ground"
        v.reboot(self.now_s)
        self.frames.reboot(i, self.time_boot_ms)
        self.physics.stop(i)
        if self.attachment.get(sysid) == LOCK_ATTACHED:
            # disarmed on the ground: blocked until armed again (as on disarm), so an answer
            # its agent sends after the reboot does not attach it again
            self._set_attachment(sysid, LOCK_BLOCKED, "rebooted")
        self._was_armed[sysid] = False
        for link in self.links[i] if i < len(self.links) else ():
            if link is not None:
                link.reset_rates()
        log.warning("vehicle %d rebooted (%s) at step %d", sysid, was, self.step_index)
        self._wake_lockstep()

    def _request_message(self, link: VehicleLink, msg_id: int) -> int:
        i = link.vehicle.sysid - 1
        if msg_id == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            ver = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF  # 1.15.0 release
            link.mav.autopilot_version_send(CAPABILITIES, ver, ver, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x26AC, 0x0011,
                                            1000 + link.vehicle.sysid, [0] * 18)
            return ACCEPTED
        if msg_id == mavlink2.MAVLINK_MSG_ID_HOME_POSITION:
            self._send_home(link, i)
            return ACCEPTED
        name = STREAM_IDS.get(msg_id)
        if name is not None:
            link.begin_burst()
            self._send_stream(link, i, name)
            link.flush()
            return ACCEPTED
        if msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            self._send_heartbeat(link)
            return ACCEPTED
        return DENIED

    def _on_setpoint(self, link: VehicleLink, v: Vehicle, m, global_int: bool = False) -> None:
        if m.target_system != v.sysid:
            v.counters["setpoints_ignored"] += 1
            return
        cfg = self.cfg
        if global_int:
            sp = decode_global(m, self._to_local(v.sysid - 1), cfg.home_alt_m)
        else:
            sp = decode_local(m, self._pose(v.sysid - 1))
        if sp is None:
            v.counters["setpoints_rejected"] += 1
            return
        lock_ms = self.vehicle_ms(v.sysid) if self.cfg.clock == LOCKSTEP else None
        v.on_setpoint(sp, self.now_s, lock_ms)
        if lock_ms is not None and sp.stamp_ms == lock_ms and link.kind == "api":
            # the answer to this step (whatever the mode: outside OFFBOARD/GUIDED it is not flown)
            st = self.attachment[v.sysid]
            if st != LOCK_BLOCKED:
                self._straggling.discard(v.sysid)
                self._answered[v.sysid] = lock_ms
                if st != LOCK_ATTACHED:
                    self._set_attachment(v.sysid, LOCK_ATTACHED, f"answered step {self.step_index}")
                self._wake_lockstep()
