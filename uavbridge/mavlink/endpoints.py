"""Where each simulated vehicle's MAVLink endpoints are: the port plan of a personality.

The one source of truth for the SITL (what it binds and sends to), ``uavbridge fly``
(where each agent connects), the benchmarks and the tests. Pure: no sockets here (the
free-port search is :func:`uavbridge.mavlink.ports.free_port_plan`).

Instance ``k = sysid - 1`` (PX4's ``px4_instance``, ArduPilot's ``-I``), as the stacks'
SITL documents them (PX4 ``ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink``, the PX4
multi-vehicle simulation guide; ArduPilot ``sim_vehicle.py`` / SITL ``--instance``):

======================  ==============================  ==================================
endpoint                PX4                             ArduPilot
======================  ==============================  ==================================
API stream, sent to     UDP 14540+k (k < 10), 14549     UDP 14551+10k (sim_vehicle.py's
                        for every k >= 10 (shared:      second MAVProxy output)
                        the receiver routes by sysid)
GCS stream, sent to     UDP 14550 (all vehicles)        UDP 14550 (all vehicles)
API socket, bound       UDP 14580+k                     ephemeral
GCS socket, bound       UDP 18570+k                     ephemeral
MAVLink server          none                            TCP 5760+10k (SERIAL0)
======================  ==============================  ==================================

A client can listen on the stream port (``udpin``), or, where the socket is bound to a
fixed port, connect out to it (``udpout``): its first datagram makes it a destination of
that link too. Every base can be moved (tests and parallel flights use free ports); the
strides (1 or 10 per instance) and PX4's 10 API slots stay.
"""

from __future__ import annotations

from dataclasses import dataclass

PX4, ARDUPILOT = "px4", "ardupilot"  # = uavbridge.mavlink.protocol.PX4 / ARDUPILOT

#: the GCS stream's remote port (QGroundControl / MAVProxy listen there), both stacks
GCS_PORT = 14550
#: PX4: API ("offboard"/onboard) stream of instance 0, remote; instances >= PX4_API_SLOTS
#: all send to PX4_API_PORT + PX4_API_SLOTS - 1 (14549)
PX4_API_PORT = 14540
PX4_API_SLOTS = 10
#: PX4: the ports each instance's links are bound to (+k): API 14580+k, GCS 18570+k
PX4_API_LOCAL_PORT = 14580
PX4_GCS_LOCAL_PORT = 18570
#: ArduPilot: SITL instance k adds 10k to every port
ARDUPILOT_STRIDE = 10
#: ArduPilot: SERIAL0's TCP server of instance 0 (``tcp:127.0.0.1:5760``)
ARDUPILOT_TCP_PORT = 5760
#: ArduPilot: API stream of instance 0 (sim_vehicle.py's ``--out 127.0.0.1:14551``)
ARDUPILOT_API_PORT = 14551

MAX_VEHICLES = 250
#: the ``SitlConfig`` / CLI value "this personality's default port" (None = off/ephemeral)
AUTO = -1


class PortPlanError(ValueError):
    """A plan that cannot work (a port out of range, two endpoints on one port)."""


@dataclass(frozen=True)
class Endpoint:
    """One vehicle's endpoints (None: that endpoint is off, or its port is ephemeral)."""

    sysid: int
    instance: int
    api_port: int  # the API stream's remote port (a client listens there)
    api_local_port: int | None  # the vehicle's bound API socket (a client may send there)
    gcs_port: int | None
    gcs_local_port: int | None
    tcp_port: int | None  # MAVLink TCP server (ArduPilot SERIAL0)
    api_shared: bool  # other vehicles send their API stream to api_port too


@dataclass(frozen=True)
class PortPlan:
    """The endpoints of ``n_vehicles`` vehicles (sysid 1..n) of one personality on ``host``.

    ``api_port_base``: the API stream's remote port of instance 0; ``gcs_port``: the
    shared GCS port (None: no GCS stream); ``api_local_port_base`` /
    ``gcs_local_port_base``: the bound ports of instance 0 (None: ephemeral);
    ``tcp_port_base``: the MAVLink TCP server of instance 0 (None: none). Build with
    :meth:`default` (the stack's own ports) or :meth:`of`; invalid plans raise
    :class:`PortPlanError` at construction."""

    autopilot: str
    n_vehicles: int
    api_port_base: int
    gcs_port: int | None
    api_local_port_base: int | None
    gcs_local_port_base: int | None
    tcp_port_base: int | None
    host: str = "127.0.0.1"

    @staticmethod
    def defaults(autopilot: str) -> dict[str, int | None]:
        """The stack's own base ports (the keyword arguments of :meth:`of`)."""
        if autopilot == PX4:
            return {"api_port_base": PX4_API_PORT, "gcs_port": GCS_PORT, "api_local_port_base": PX4_API_LOCAL_PORT,
                    "gcs_local_port_base": PX4_GCS_LOCAL_PORT, "tcp_port_base": None}
        if autopilot == ARDUPILOT:
            return {"api_port_base": ARDUPILOT_API_PORT, "gcs_port": GCS_PORT, "api_local_port_base": None,
                    "gcs_local_port_base": None, "tcp_port_base": ARDUPILOT_TCP_PORT}
        raise PortPlanError(f"autopilot must be {PX4} or {ARDUPILOT}, got {autopilot!r}")

    @classmethod
    def default(cls, autopilot: str, n_vehicles: int, host: str = "127.0.0.1") -> "PortPlan":
        return cls.of(autopilot, n_vehicles, host=host)

    @classmethod
    def of(cls, autopilot: str, n_vehicles: int, host: str = "127.0.0.1", **bases: int | None) -> "PortPlan":
        """A plan with the given bases; a base left out or :data:`AUTO` is the
        personality's default, None (or 0) turns that endpoint off / makes it ephemeral
        (the API stream cannot be off)."""
        unknown = set(bases) - set(cls.defaults(PX4))
        if unknown:
            raise TypeError(f"unknown port bases {sorted(unknown)}")
        vals = cls.defaults(autopilot)
        for k, v in bases.items():
            if v is None or v == 0:
                vals[k] = None
            elif v != AUTO:
                vals[k] = v
        if vals["api_port_base"] is None:
            raise PortPlanError("api_port_base: the API stream needs a port")
        return cls(autopilot, n_vehicles, host=host, **vals)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        if self.autopilot not in (PX4, ARDUPILOT):
            raise PortPlanError(f"autopilot must be {PX4} or {ARDUPILOT}, got {self.autopilot!r}")
        if not 1 <= self.n_vehicles <= MAX_VEHICLES:
            raise PortPlanError(f"n_vehicles must be in 1..{MAX_VEHICLES}")
        # each range: every port this base gives must be a valid port
        for name, ports in (("api_port_base", self._api_ports()), ("gcs_port", [self.gcs_port]),
                            ("api_local_port_base", [e.api_local_port for e in self.endpoints()]),
                            ("gcs_local_port_base", [e.gcs_local_port for e in self.endpoints()]),
                            ("tcp_port_base", [e.tcp_port for e in self.endpoints()])):
            if any(p is not None and not 1 <= p <= 65535 for p in ports):
                raise PortPlanError(f"{name} out of range: its ports must lie in 1..65535 for {self.n_vehicles} "
                                    f"vehicle(s)")
        # every UDP port here is bound by someone on this host (the vehicles' sockets, the
        # clients listening on the stream ports): no two endpoints may share one
        seen: dict[int, str] = {}
        for name, port in self._udp_named():
            if port in seen and seen[port] != name:
                raise PortPlanError(f"UDP port {port} is both the {seen[port]} and the {name}")
            seen[port] = name

    # ------------------------------------------------------------------ per vehicle
    @property
    def api_stride(self) -> int:
        return 1 if self.autopilot == PX4 else ARDUPILOT_STRIDE

    @property
    def api_slots(self) -> int | None:
        """How many API remote ports there are (PX4: 10; None: one per vehicle)."""
        return PX4_API_SLOTS if self.autopilot == PX4 else None

    def instance(self, sysid: int) -> int:
        if not 1 <= sysid <= self.n_vehicles:
            raise PortPlanError(f"sysid {sysid} not in 1..{self.n_vehicles}")
        return sysid - 1

    def api_port(self, sysid: int) -> int:
        """The remote port vehicle ``sysid`` sends its API stream to."""
        k = self.instance(sysid)
        slots = self.api_slots
        if slots is not None:
            k = min(k, slots - 1)
        return self.api_port_base + k * self.api_stride

    def api_shared(self, sysid: int) -> bool:
        """Another vehicle of this plan sends its API stream to ``api_port(sysid)`` too."""
        slots = self.api_slots
        return slots is not None and self.n_vehicles > slots and self.instance(sysid) >= slots - 1

    def _local(self, base: int | None, sysid: int) -> int | None:
        return None if base is None else base + self.instance(sysid)

    def api_local_port(self, sysid: int) -> int | None:
        return self._local(self.api_local_port_base, sysid)

    def gcs_local_port(self, sysid: int) -> int | None:
        return None if self.gcs_port is None else self._local(self.gcs_local_port_base, sysid)

    def tcp_port(self, sysid: int) -> int | None:
        if self.tcp_port_base is None:
            return None
        return self.tcp_port_base + ARDUPILOT_STRIDE * self.instance(sysid)

    def endpoint(self, sysid: int) -> Endpoint:
        return Endpoint(sysid, self.instance(sysid), self.api_port(sysid), self.api_local_port(sysid),
                        self.gcs_port, self.gcs_local_port(sysid), self.tcp_port(sysid), self.api_shared(sysid))

    def endpoints(self) -> list[Endpoint]:
        return [self.endpoint(i) for i in range(1, self.n_vehicles + 1)]

    def agent_url(self, sysid: int) -> str:
        """The :class:`~uavbridge.mavlink.link.MavlinkLink` URL of vehicle ``sysid``'s own
        agent: listen on its API port while no other vehicle streams there (the
        agent of the first vehicle on a shared port listens too, and routes by sysid),
        else connect out to the vehicle's bound API socket (PX4 instance >= 10)."""
        port = self.api_port(sysid)
        slots = self.api_slots
        if slots is None or self.instance(sysid) < slots:  # the first vehicle on its port
            return f"udpin:{self.host}:{port}"
        local = self.api_local_port(sysid)
        if local is None:
            raise PortPlanError(f"vehicle {sysid} shares API port {port} and has no fixed API socket to connect to")
        return f"udpout:{self.host}:{local}"

    # ------------------------------------------------------------------ all ports
    def _api_ports(self) -> list[int]:
        return sorted({self.api_port(i) for i in range(1, self.n_vehicles + 1)})

    def _udp_named(self) -> list[tuple[str, int]]:
        out = [("API stream port", p) for p in self._api_ports()]
        if self.gcs_port is not None:
            out.append(("GCS port", self.gcs_port))
        for e in self.endpoints():
            if e.api_local_port is not None:
                out.append((f"API socket of vehicle {e.sysid}", e.api_local_port))
            if e.gcs_local_port is not None:
                out.append((f"GCS socket of vehicle {e.sysid}", e.gcs_local_port))
        return out

    def udp_ports(self) -> list[int]:
        """Every fixed UDP port of the plan (bound by the SITL or by its clients)."""
        return sorted(p for _, p in self._udp_named())

    def tcp_ports(self) -> list[int]:
        return [e.tcp_port for e in self.endpoints() if e.tcp_port is not None]

    def bases(self) -> dict[str, int | None]:
        return {"api_port_base": self.api_port_base, "gcs_port": self.gcs_port,
                "api_local_port_base": self.api_local_port_base, "gcs_local_port_base": self.gcs_local_port_base,
                "tcp_port_base": self.tcp_port_base}

    def shifted(self, offset: int) -> "PortPlan":
        """Every fixed port moved by ``offset`` (the same layout elsewhere)."""
        moved = {k: (None if v is None else v + offset) for k, v in self.bases().items()}
        return PortPlan(self.autopilot, self.n_vehicles, host=self.host, **moved)  # type: ignore[arg-type]

    def to_argv(self) -> list[str]:
        """The port flags of ``uavbridge sitl`` / ``python -m sim_sitl`` for this plan (0 =
        off / ephemeral); ``--autopilot``, ``-n`` and ``--host`` are the caller's."""
        out: list[str] = []
        for k, v in self.bases().items():
            out += ["--" + k.replace("_", "-"), str(v or 0)]
        return out

    def to_json(self) -> dict:
        return {"autopilot": self.autopilot, "host": self.host, **self.bases(),
                "vehicles": [e.__dict__.copy() for e in self.endpoints()]}
