"""The Zenoh bus of a swarm: one session, scoped in one async context manager.

Key expressions (``<swarm>`` is the swarm name, ``<id>`` the UAV / MAVLink system id):

* ``uavbridge/<swarm>/uav/<id>/state`` — a vehicle's state, :mod:`uavbridge.runtime.wire`
  format, published by its agent on every LOCAL_POSITION_NED (keep-latest);
* ``uavbridge/<swarm>/alive/<id>`` — liveliness token held by the agent while it runs;
  a subscriber with history sees who is present, and sees an agent leave (DELETE) when
  it undeclares its token or its session dies.

Defaults: peer mode, multicast scouting OFF, listening on ``tcp/127.0.0.1:0`` (nothing
leaves the machine). ``--zenoh-config FILE`` replaces all of it with Zenoh's own JSON5
configuration (connect/listen endpoints, a ``zenohd`` router in client mode, TLS/mTLS,
access control).

zenoh-python has no asyncio API and forbids Zenoh calls inside callbacks, so callbacks
only store the payload (latest per key wins) and hand the batch to the event loop with
``loop.call_soon_threadsafe``; decoding and everything else happens on the loop.
Everything declared is undeclared, in reverse order, before the session closes.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import zenoh

from uavbridge.runtime.wire import StateSample, WireError, decode, encode

log = logging.getLogger(__name__)

ROOT = "uavbridge"


def state_key(swarm: str, uav_id: int | str) -> str:
    return f"{ROOT}/{swarm}/uav/{uav_id}/state"


def alive_key(swarm: str, uav_id: int | str) -> str:
    return f"{ROOT}/{swarm}/alive/{uav_id}"


def _id_from_key(key: str, swarm: str, kind: str) -> int | None:
    parts = key.split("/")
    try:
        if kind == "state" and len(parts) == 5 and parts[:3] == [ROOT, swarm, "uav"] and parts[4] == "state":
            return int(parts[3])
        if kind == "alive" and len(parts) == 4 and parts[:3] == [ROOT, swarm, "alive"]:
            return int(parts[3])
    except ValueError:
        return None
    return None


class BusError(RuntimeError):
    """The Zenoh configuration is unusable or the session cannot open (one line)."""


@dataclass(frozen=True)
class BusConfig:
    swarm: str = "default"
    #: Zenoh JSON5 file; when given, listen/connect below are ignored
    zenoh_config_file: str | None = None
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    connect: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.swarm or any(c in self.swarm for c in "/*$?#"):
            raise ValueError(f"bad swarm name {self.swarm!r} (no / * $ ? #)")


def zenoh_config(bc: BusConfig) -> zenoh.Config:
    if bc.zenoh_config_file:
        path = Path(bc.zenoh_config_file)
        try:
            return zenoh.Config.from_json5(path.read_text())
        except OSError as exc:
            raise BusError(f"--zenoh-config {path}: {exc.strerror}") from None
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise BusError(f"--zenoh-config {path}: {str(exc).splitlines()[0] if str(exc) else 'invalid'}") from None
    conf = {"mode": "peer", "scouting": {"multicast": {"enabled": False}},
            "listen": {"endpoints": list(bc.listen)}}
    if bc.connect:
        conf["connect"] = {"endpoints": list(bc.connect)}
    return zenoh.Config.from_json5(json.dumps(conf))


StateListener = Callable[[StateSample, int], None]  # (sample, receive time ns)
PresenceListener = Callable[[int, bool], None]  # (uav id, present)


@dataclass
class VehiclePublisher:
    """One vehicle's state publisher and liveliness token."""

    bus: "Bus"
    uav_id: int
    publisher: object
    token: object
    seq: int = 0
    closed: bool = False

    def put(self, sample: StateSample) -> None:
        if not self.closed:
            self.publisher.put(encode(sample))

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def close(self) -> None:
        """Undeclare (others see this vehicle leave)."""
        if not self.closed:
            self.closed = True
            self.bus._undeclare(self.token)
            self.bus._undeclare(self.publisher)


class Bus:
    """``async with Bus(cfg) as bus:`` one Zenoh session for one process."""

    def __init__(self, cfg: BusConfig = BusConfig()):
        self.cfg = cfg
        self.session: zenoh.Session | None = None
        self.drops: collections.Counter[str] = collections.Counter()
        self.received = 0
        self.present: set[int] = set()
        self._state_listeners: list[StateListener] = []
        self._presence_listeners: list[PresenceListener] = []
        self._declared: list[object] = []
        self._pending: dict[str, tuple[bytes, int]] = {}
        self._lock = threading.Lock()
        self._scheduled = False
        self._loop: asyncio.AbstractEventLoop | None = None
        self._closing = False

    # -- lifecycle ---------------------------------------------------------------
    async def __aenter__(self) -> "Bus":
        self._loop = asyncio.get_running_loop()
        conf = zenoh_config(self.cfg)
        try:
            self.session = await asyncio.to_thread(zenoh.open, conf)
        except Exception as exc:
            raise BusError(f"cannot open the Zenoh session: {str(exc).splitlines()[0] if str(exc) else exc!r}") from None
        try:
            self._declared.append(self.session.declare_subscriber(state_key(self.cfg.swarm, "*"), self._on_sample))
            self._declared.append(self.session.liveliness().declare_subscriber(
                alive_key(self.cfg.swarm, "*"), self._on_alive, history=True))
        except BaseException:
            await self._close()
            raise
        return self

    async def __aexit__(self, *exc) -> None:
        await self._close()

    async def _close(self) -> None:
        self._closing = True
        for ent in reversed(self._declared):
            try:
                ent.undeclare()
            except Exception as e:  # already undeclared by its owner
                log.debug("undeclare: %s", e)
        self._declared.clear()
        if self.session is not None:
            await asyncio.to_thread(self.session.close)
            self.session = None

    def _undeclare(self, ent: object) -> None:
        if ent in self._declared:
            self._declared.remove(ent)
            ent.undeclare()

    # -- declarations --------------------------------------------------------------
    def declare_vehicle(self, uav_id: int) -> VehiclePublisher:
        assert self.session is not None, "bus not open"
        pub = self.session.declare_publisher(state_key(self.cfg.swarm, uav_id))
        self._declared.append(pub)
        tok = self.session.liveliness().declare_token(alive_key(self.cfg.swarm, uav_id))
        self._declared.append(tok)
        return VehiclePublisher(self, uav_id, pub, tok)

    def add_state_listener(self, fn: StateListener) -> None:
        self._state_listeners.append(fn)

    def remove_state_listener(self, fn: StateListener) -> None:
        if fn in self._state_listeners:
            self._state_listeners.remove(fn)

    def add_presence_listener(self, fn: PresenceListener) -> None:
        self._presence_listeners.append(fn)

    def remove_presence_listener(self, fn: PresenceListener) -> None:
        if fn in self._presence_listeners:
            self._presence_listeners.remove(fn)

    # -- Zenoh threads: hand off only ---------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        if self._closing:
            return
        item = (sample.payload.to_bytes(), time.time_ns())
        key = str(sample.key_expr)
        with self._lock:
            self._pending[key] = item  # keep-latest per key
            if self._scheduled:
                return
            self._scheduled = True
        self._hand_off(self._drain)

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if self._closing:
            return
        self._hand_off(self._presence, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _hand_off(self, fn, *args) -> None:
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:  # loop closed between the check and the call
            pass

    # -- event loop ---------------------------------------------------------------------
    def _drain(self) -> None:
        with self._lock:
            batch, self._pending = self._pending, {}
            self._scheduled = False
        for key, (payload, recv_ns) in batch.items():
            self.received += 1
            try:
                s = decode(payload)
            except WireError as exc:
                self.drops[exc.reason] += 1
                continue
            if _id_from_key(key, self.cfg.swarm, "state") != s.sender_id:
                self.drops["malformed"] += 1  # the key and the sender disagree
                continue
            for fn in list(self._state_listeners):
                fn(s, recv_ns)

    def _presence(self, key: str, present: bool) -> None:
        uid = _id_from_key(key, self.cfg.swarm, "alive")
        if uid is None:
            return
        if present:
            if uid in self.present:
                return
            self.present.add(uid)
        else:
            self.present.discard(uid)
        log.debug("uav %d %s", uid, "joined" if present else "left")
        for fn in list(self._presence_listeners):
            fn(uid, present)

    def put_raw(self, uav_id: int, payload: bytes) -> None:
        """Publish arbitrary bytes on a vehicle's state key (tests, fault demos)."""
        assert self.session is not None
        self.session.put(state_key(self.cfg.swarm, uav_id), payload)
