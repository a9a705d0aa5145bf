"""The vehicle link an :class:`~uavbridge.runtime.agents.Agent` flies through.

:class:`Link` lists every attribute and method the agent uses of
:class:`uavbridge.mavlink.link.MavlinkLink`, and nothing else: the agent never probes its
link (no ``getattr`` / ``hasattr``), so a link, real or fake, must provide all of it.
``tests/unit/uavbridge/runtime/test_link_api.py`` checks that MavlinkLink and the tests' one fake do.
"""

from __future__ import annotations

import inspect
from collections.abc import AsyncIterator, Mapping, Sequence
from typing import Protocol, runtime_checkable


class TelemetryView(Protocol):
    """What the agent reads of a ``uavbridge.mavlink.link.Telemetry``."""

    @property
    def time_boot_ms(self) -> int: ...
    @property
    def pos_ned_m(self) -> tuple[float, float]: ...
    @property
    def down_m(self) -> float: ...
    @property
    def vel_ned_m_s(self) -> tuple[float, float]: ...
    @property
    def heading_rad(self) -> float: ...
    @property
    def speed_m_s(self) -> float: ...
    @property
    def armed(self) -> bool: ...
    @property
    def mode(self) -> str: ...


class CommandRefused(RuntimeError):
    """A command the vehicle answered with a COMMAND_ACK result other than ACCEPTED (a link
    raises it, or a subclass of it, for such an answer: :meth:`Agent._take_off` retries on it)."""


@runtime_checkable
class Link(Protocol):
    """The part of ``MavlinkLink`` an agent uses: state from the vehicle, then commands."""

    #: latest LOCAL_POSITION_NED + ATTITUDE snapshot (None before the first)
    latest: TelemetryView | None
    #: latest OBSTACLE_DISTANCE (``distances_cm``, ``increment_deg``, ``angle_offset_deg``)
    latest_scan: object | None
    #: from the latest HEARTBEAT
    armed: bool
    mode: str
    system_status: int  # MAV_STATE
    #: recent STATUSTEXTs, oldest first: (monotonic receive time s, severity, text)
    status_texts: Sequence[tuple[float, int, str]]
    #: the link's own setpoint streamer (off in lockstep: the agent answers every step)
    stream_enabled: bool
    #: the vehicle's frame and clock (None until heard): GPS_GLOBAL_ORIGIN (a GeoPoint),
    #: HOME_POSITION (GeoPoint, local (x, y, z)), SYSTEM_TIME (time_unix_usec, time_boot_ms)
    gps_origin: object | None
    home: object | None
    system_time: tuple[int, int] | None
    #: monotonic time of the last valid message from the vehicle (None: none yet)
    last_rx_mono: float | None
    #: real time: telemetry is not used while True (the vehicle's clock and EKF origin are
    #: still being asked for, bounded; MavlinkLink.frame_pending)
    frame_pending: bool

    @property
    def stats(self) -> Mapping[str, int]: ...

    async def wait_heartbeat(self, timeout_s: float = 10.0) -> int: ...
    async def command_long(self, command: int, params: tuple[float, ...] = (), *, timeout_s: float = 5.0,
                           retry_s: float = 0.5) -> int: ...
    async def arm(self, timeout_s: float = 5.0) -> None: ...
    async def disarm(self, force: bool = False, timeout_s: float = 5.0) -> None: ...
    async def takeoff(self, alt_m: float, timeout_s: float = 30.0) -> None: ...
    async def takeoff_command(self, alt_m: float, timeout_s: float = 30.0) -> None: ...
    def reached_altitude(self, alt_m: float) -> bool: ...
    async def start_offboard(self, timeout_s: float = 5.0) -> None: ...
    async def hold(self) -> None: ...
    async def land(self, timeout_s: float = 60.0) -> None: ...
    async def land_command(self, timeout_s: float = 60.0) -> None: ...
    def set_velocity_setpoint(self, vel_ned_m_s: tuple[float, float], yaw_rate_rad_s: float,
                              time_boot_ms: int | None = None) -> None: ...
    async def send_velocity_setpoint(self, vel_ned_m_s: tuple[float, float], yaw_rate_rad_s: float,
                                     time_boot_ms: int) -> None: ...
    def telemetry_stream(self) -> AsyncIterator[TelemetryView]: ...
    async def close(self) -> None: ...


def link_members() -> dict[str, str]:
    """Every member of :class:`Link`: name -> ``"attribute"`` or ``"method"``."""
    out = {name: "attribute" for name in Link.__annotations__}
    for name, value in vars(Link).items():
        if name.startswith("_"):
            continue
        if isinstance(value, property):
            out[name] = "attribute"
        elif inspect.isfunction(value):
            out[name] = "method"
    return out


def missing_members(link: object) -> list[str]:
    """The members of :class:`Link` that ``link`` (an instance) lacks, or whose kind or
    call signature differs (a method's parameter names and defaults); [] when it is one."""
    bad = []
    for name, kind in sorted(link_members().items()):
        if not hasattr(link, name):
            bad.append(f"{name}: missing")
            continue
        if kind != "method":
            continue
        have = getattr(link, name)
        if not callable(have):
            bad.append(f"{name}: not a method")
            continue
        want = inspect.signature(getattr(Link, name))
        want_params = [(p.name, p.kind, p.default) for p in list(want.parameters.values())[1:]]
        got_params = [(p.name, p.kind, p.default) for p in inspect.signature(have).parameters.values()]
        if want_params != got_params:
            bad.append(f"{name}: signature {inspect.signature(have)} is not {want}")
        elif inspect.iscoroutinefunction(getattr(Link, name)) != inspect.iscoroutinefunction(have):
            bad.append(f"{name}: async mismatch")
    return bad
