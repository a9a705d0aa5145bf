"""What a flight is, checked and built before anything starts: :class:`FlightPlan`."""

from __future__ import annotations

import os
import random
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

from uavbridge.config import Config
from uavbridge.errors import UserError
from uavbridge.flight.chaos import ChaosEvent, parse_chaos
from uavbridge.flight.sitl import LOCKSTEP_FREE_SPEED
from uavbridge.leader import LeaderController
from uavbridge.mavlink import protocol as P
from uavbridge.runtime.bus import BusConfig
from uavbridge.runtime.cores import Mission
from uavbridge.runtime.faults import FaultConfig
from uavbridge.scenario import Scenario

DEFAULT_SCENARIO = "symmetric-trap"
AUTOPILOTS = ("px4", "ardupilot")
#: what a flight flies: the bundled SITL (started and stopped as a child process), or
#: vehicles something else started (``connect``: a PX4/ArduPilot SITL swarm, real vehicles)
TARGETS = ("sitl", "connect")


@dataclass(frozen=True)
class ControllerSpec:
    """The leader controller as plain values: how an agent process (``--processes``, a
    ``--chaos`` restart) builds the same controller again."""

    name: str
    policy: str | None = None
    k_att: float | None = None
    k_rep: float | None = None

    def to_argv(self) -> list[str]:
        """The `uavbridge agent` flags of this controller."""
        cmd = ["--controller", self.name]
        for flag, val in (("--policy", self.policy), ("--k-att", self.k_att), ("--k-rep", self.k_rep)):
            if val is not None:
                cmd += [flag, str(val)]
        return cmd


@dataclass
class FlightPlan:
    """Everything a flight needs; build it with :func:`plan_flight`."""

    cfg: Config
    sc: Scenario
    mission: Mission
    controller: LeaderController  # the leader's, when it flies in this process
    controller_spec: ControllerSpec
    faults: FaultConfig
    out_dir: Path
    bus_cfg: BusConfig
    lockstep: bool = True
    speed: float = 1.0  # real time x speed; lockstep: the speed of takeoff/landing
    use_kf: bool = True
    processes: bool = False  # one `uavbridge agent` process per vehicle
    autopilot: str = "px4"
    status: bool = True  # the live status line on stderr
    plot: Path | None = None  # the flight PNG (None: none)
    signing_key: bytes | None = None
    signing_key_file: str | None = None
    chaos: list[ChaosEvent] = field(default_factory=list)
    target: str = "sitl"
    #: target ``connect``: vehicle i's MAVLink URL is ``connect[i - 1]``
    connect: tuple[str, ...] = ()
    #: target ``connect``: the UDP port this process listens on as the swarm's ground
    #: station (the final landing of vehicles still armed), None: no ground station
    gcs_port: int | None = None

    @property
    def deployment(self) -> str:
        return "processes" if self.processes else "one-process"


#: ``--vehicles N``: the wedge's spacing, m (mission frame: x along start->goal, y right)
WEDGE_SPACING_M = 12.0


def wedge_formation(n: int, spacing_m: float = WEDGE_SPACING_M) -> dict:
    """A scenario ``formation`` of ``n`` vehicles (2..250): leader 1 at the apex; rank r
    behind it holds 2r+1 followers across, filled in order (so the wedge stays compact at
    48); every follower observes the leader; follower edges chain 2-3-...-n."""
    if not 2 <= n <= 250:
        raise UserError("--vehicles must be in 2..250 (MAVLink system ids)")
    offsets = [[0.0, 0.0]]
    r = 1
    while len(offsets) < n:
        for j in sorted(range(-r, r + 1), key=lambda j: (abs(j), j)):
            if len(offsets) < n:
                offsets.append([-spacing_m * r, spacing_m * j])
        r += 1
    return {"offsets": offsets, "leader_id": 1, "observes_leader": list(range(2, n + 1)),
            "edges": [[i, i + 1] for i in range(2, n)], "offsets_frame": "mission"}


def with_vehicles(sc: Scenario, n: int | None) -> Scenario:
    """``sc`` flown by a :func:`wedge_formation` of ``n`` vehicles (None: as it is)."""
    if n is None:
        return sc
    return replace(sc, formation=wedge_formation(n))


def fresh_swarm_name() -> str:
    """A swarm name no other flight on this machine uses."""
    return f"fly{os.getpid()}x{random.randrange(1 << 30)}"


def plan_flight(sc: Scenario, controller: LeaderController, controller_spec: ControllerSpec, *,
                cfg: Config | None = None, faults: FaultConfig | None = None, use_kf: bool = True,
                lockstep: bool | None = None, speed: float | None = None, log_dir: str | Path | None = None,
                processes: bool = False, autopilot: str = "px4", status: bool = True, plot: bool | str | Path = True,
                signing_key_file: str | None = None, chaos: str | None = None,
                bus_cfg: BusConfig | None = None, target: str = "sitl", connect: tuple[str, ...] | list[str] = (),
                gcs_port: int | None = None) -> FlightPlan:
    """A checked :class:`FlightPlan`; a bad value is a one-line :class:`UserError`.

    ``lockstep`` None: lockstep unless a ``speed`` is given (then real time x speed);
    with lockstep, ``speed`` is the speed of takeoff/landing. ``log_dir`` None:
    ``flight-logs/<UTC time>`` (created here, after every check). ``plot``: True for
    LOG/flight.png, False for none, or a path. ``chaos``: the ``--chaos`` drill text.
    ``bus_cfg`` None: loopback Zenoh, a fresh swarm name. ``target``: one of :data:`TARGETS`;
    ``connect``: with target ``connect``, one MAVLink URL per vehicle in system-id order
    (real time unless ``lockstep`` is asked for: the far end must then run the bundled
    SITL's lockstep protocol, ``uavbridge sitl --lockstep --lockstep-expect N``)."""
    cfg = cfg or Config()
    if speed is not None and not (0 < speed <= 1000):
        raise UserError("--speed must be in (0, 1000]")
    if target not in TARGETS:
        raise UserError(f"target {target!r}: one of {', '.join(TARGETS)}")
    if autopilot not in AUTOPILOTS:
        raise UserError(f"--autopilot {autopilot!r}: one of {', '.join(AUTOPILOTS)}")
    mission = Mission.from_scenario(sc, cfg)
    connect = tuple(connect)
    if target == "connect":
        connect = check_connect_urls(connect, mission.consensus.n_uav)
        if chaos:
            raise UserError("--chaos needs the bundled SITL (--sitl)")
        # vehicles started elsewhere keep their own clock: real time unless asked
        lockstep = bool(lockstep)
        speed = speed if speed is not None else 1.0
    elif connect or gcs_port is not None:
        raise UserError("MAVLink URLs and --gcs-port are for --connect only (--sitl picks its own ports)")
    if gcs_port is not None and not 1 <= gcs_port <= 65535:
        raise UserError(f"--gcs-port {gcs_port}: not a UDP port")
    lockstep = bool(lockstep) or speed is None
    resolved_speed = speed if speed is not None else (LOCKSTEP_FREE_SPEED if lockstep else 1.0)
    key = P.signing_key_from_flag(signing_key_file, "--signing-key") if signing_key_file else None
    events = parse_chaos(chaos, mission.consensus.n_uav, processes)
    if bus_cfg is None:
        # the ground station's {id} identity in --processes; one process hosts every
        # agent, which no per-vehicle identity describes
        bus_cfg = BusConfig(swarm=fresh_swarm_name(), identity="monitor" if processes else None)
    # every value is checked: only now is anything written
    out_dir = Path(log_dir) if log_dir else Path("flight-logs") / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--log {out_dir}: {exc.strerror}") from None
    png = None if plot is False else (out_dir / "flight.png" if plot is True else Path(plot))
    return FlightPlan(cfg, sc, mission, controller, controller_spec, faults or FaultConfig(), out_dir, bus_cfg,
                      lockstep=lockstep, speed=resolved_speed, use_kf=use_kf, processes=processes,
                      autopilot=autopilot, status=status, plot=png, signing_key=key,
                      signing_key_file=signing_key_file, chaos=events, target=target, connect=connect,
                      gcs_port=gcs_port)


def check_connect_urls(urls: tuple[str, ...], n: int) -> tuple[str, ...]:
    """``--connect``'s URLs, checked: one per vehicle of the mission (vehicle i = system
    id i is the i-th URL), each a MAVLink URL the link can open, no two the same."""
    from uavbridge.mavlink.link import parse_url

    urls = tuple(u.strip() for u in urls if u.strip())
    if len(urls) != n:
        raise UserError(f"--connect: {len(urls)} URL(s) for a mission of {n} vehicles (one per vehicle, "
                        "system ids 1..N in order)")
    for u in urls:
        try:
            parse_url(u)
        except ValueError as exc:
            raise UserError(f"--connect: {exc}") from None
    if len(set(urls)) != len(urls):
        raise UserError("--connect: the same URL twice (each vehicle needs its own link)")
    return urls
