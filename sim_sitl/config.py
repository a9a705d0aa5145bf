"""SITL configuration: one frozen dataclass, built once at the entry point."""

from __future__ import annotations

from dataclasses import dataclass, field

from uavbridge.config import Config, ConfigError
from uavbridge.mavlink.endpoints import AUTO, GCS_PORT, PortPlan, PortPlanError
from uavbridge.mavlink.protocol import ARDUPILOT, PX4
from uavbridge.models.geodesy import DEFAULT_ORIGIN
from uavbridge.runtime.frames import DEFAULT_EPOCH_UNIX_MS

#: clock modes
REALTIME, LOCKSTEP = "realtime", "lockstep"

#: Default stream rates, Hz, per link kind (``api``: the onboard/API link a companion
#: computer uses, like PX4's "onboard" MAVLink mode; ``gcs``: the ground-station link).
#: Rates are in *simulated* time and served at most once per world step (Δt = 0.1 s, so
#: 10 Hz is the ceiling). In lockstep the step-synchronous trio OBSTACLE_DISTANCE,
#: ATTITUDE, LOCAL_POSITION_NED goes to the API link at every step whatever its rate.
DEFAULT_RATES_HZ: dict[str, dict[str, float]] = {
    "api": {"OBSTACLE_DISTANCE": 10.0, "ATTITUDE": 10.0, "LOCAL_POSITION_NED": 10.0,
            "GLOBAL_POSITION_INT": 10.0, "POSITION_TARGET_LOCAL_NED": 10.0, "SYS_STATUS": 2.0,
            "EXTENDED_SYS_STATE": 2.0, "BATTERY_STATUS": 1.0, "HOME_POSITION": 0.5, "MISSION_CURRENT": 1.0,
            "FENCE_STATUS": 1.0, "SYSTEM_TIME": 10.0, "GPS_GLOBAL_ORIGIN": 1.0},
    "gcs": {"OBSTACLE_DISTANCE": 2.0, "ATTITUDE": 5.0, "LOCAL_POSITION_NED": 5.0,
            "GLOBAL_POSITION_INT": 5.0, "POSITION_TARGET_LOCAL_NED": 2.0, "SYS_STATUS": 1.0,
            "EXTENDED_SYS_STATE": 1.0, "BATTERY_STATUS": 0.5, "HOME_POSITION": 0.2, "MISSION_CURRENT": 1.0,
            "FENCE_STATUS": 1.0, "SYSTEM_TIME": 1.0, "GPS_GLOBAL_ORIGIN": 0.2},
}
#: ``stagger_boot``: vehicle i (1-based) has been powered for this long at the world's step 0
#: (deterministic, different per vehicle, not a multiple of the step)
def boot_offset_ms(sysid: int) -> int:
    return 4000 + 1733 * sysid


@dataclass(frozen=True)
class SitlConfig:
    """Everything one SITL process needs. Ports: :attr:`ports`, the personality's port
    plan (:mod:`uavbridge.mavlink.endpoints`) with these bases of instance 0: a base left
    :data:`AUTO` is the stack's own port, None turns that endpoint off (GCS stream, TCP
    server) or makes its socket ephemeral (bound API/GCS sockets)."""

    n_vehicles: int = 6
    autopilot: str = PX4
    host: str = "127.0.0.1"
    api_port_base: int = AUTO  # API stream of instance 0 (PX4 14540, ArduPilot 14551)
    gcs_port: int | None = GCS_PORT  # the shared GCS port (None: no GCS stream)
    api_local_port_base: int | None = AUTO  # bound API socket of instance 0 (PX4 14580; ArduPilot ephemeral)
    gcs_local_port_base: int | None = AUTO  # bound GCS socket of instance 0 (PX4 18570; ArduPilot ephemeral)
    tcp_port_base: int | None = AUTO  # MAVLink TCP server of instance 0 (ArduPilot 5760; PX4 none)
    clock: str = REALTIME
    speed: float = 1.0  # sim seconds per wall second (realtime; lockstep outside setpoint control)
    #: lockstep watchdog: a step that waits this long (wall clock) for an attached vehicle's
    #: answer reports an error and detaches that vehicle (a hung agent); not a pacing grace
    lockstep_grace_s: float = 30.0
    #: lockstep: vehicles 1..lockstep_expect are attached from power-on: the world does not
    #: take step 0 -> 1 until each of their agents answered step 0 (0: a vehicle attaches
    #: with its first stamped setpoint, whenever it comes)
    lockstep_expect: int = 0
    home_lat_deg: float = DEFAULT_ORIGIN[0]  # the world's NED origin (PX4 SITL's default home, Zurich)
    home_lon_deg: float = DEFAULT_ORIGIN[1]
    home_alt_m: float = DEFAULT_ORIGIN[2]
    #: every vehicle's LOCAL_POSITION_NED about its own EKF origin (its spawn point, as
    #: GPS_GLOBAL_ORIGIN announces it); False: about the world's origin (home) for all
    separate_origins: bool = False
    #: every vehicle its own boot time (time_boot_ms = boot_offset_ms(sysid) + sim time,
    #: restarting at 0 on a reboot); False: one clock, time_boot_ms = sim time for all
    stagger_boot: bool = False
    #: simulated UTC at step 0 (SYSTEM_TIME.time_unix_usec = this + sim time, common to all)
    utc_start_unix_ms: int = DEFAULT_EPOCH_UNIX_MS
    climb_rate_m_s: float = 3.0  # vertical channel (not in the paper's 2-D model)
    descent_rate_m_s: float = 1.5
    signing_key: bytes | None = field(default=None, repr=False)
    model: Config = field(default_factory=Config)
    rates_hz: dict = field(default_factory=lambda: {k: dict(v) for k, v in DEFAULT_RATES_HZ.items()}, compare=False)

    def __post_init__(self) -> None:
        if not 1 <= self.n_vehicles <= 250:
            raise ConfigError("n_vehicles must be in 1..250")
        if self.autopilot not in (PX4, ARDUPILOT):
            raise ConfigError(f"autopilot must be {PX4} or {ARDUPILOT}")
        if self.clock not in (REALTIME, LOCKSTEP):
            raise ConfigError(f"clock must be {REALTIME} or {LOCKSTEP}")
        if not 0 < self.speed <= 1000:
            raise ConfigError("speed must be in (0, 1000]")
        if not 0 < self.lockstep_grace_s <= 600:
            raise ConfigError("lockstep_grace_s must be in (0, 600]")
        if not 0 <= self.lockstep_expect <= self.n_vehicles:
            raise ConfigError("lockstep_expect must be in 0..n_vehicles")
        try:
            self.ports
        except PortPlanError as exc:
            raise ConfigError(str(exc)) from None
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ConfigError("signing key must be 32 bytes")
        if self.climb_rate_m_s <= 0 or self.descent_rate_m_s <= 0:
            raise ConfigError("climb/descent rates must be > 0")

    @property
    def ports(self) -> PortPlan:
        """Where every vehicle's endpoints are (the one port plan)."""
        return PortPlan.of(self.autopilot, self.n_vehicles, host=self.host, api_port_base=self.api_port_base,
                           gcs_port=self.gcs_port, api_local_port_base=self.api_local_port_base,
                           gcs_local_port_base=self.gcs_local_port_base, tcp_port_base=self.tcp_port_base)
