"""The Zenoh bus of a swarm: one session, scoped in one async context manager.

Key expressions (``<swarm>`` is the swarm name, ``<id>`` the UAV / MAVLink system id):

* ``uavbridge/<swarm>/uav/<id>/state`` — a vehicle's state, :mod:`uavbridge.runtime.wire`
  format, published by its agent on every LOCAL_POSITION_NED (keep-latest);
* ``uavbridge/<swarm>/alive/<id>`` — liveliness token held by the agent while it runs;
  a subscriber with history sees who is present, and sees an agent leave (DELETE) when
  it undeclares its token or its session dies.

Defaults: peer mode, multicast scouting OFF, listening on ``tcp/127.0.0.1:0`` (nothing
leaves the machine). ``--zenoh-config FILE`` replaces all of it with Zenoh's own JSON5
configuration (connect/listen endpoints, a router in client mode, TLS/mTLS, access
control). ``{id}`` in the file's name and in its text is replaced by the session's
identity (:attr:`BusConfig.identity`: the UAV id of an agent, ``monitor`` for the ground
station), so that one template serves every vehicle with its own certificate
(``deploy/zenoh/``).

Hostile input never reaches a listener: the bus subscribes to everything under
``uavbridge/<swarm>/`` and drops, counted in :attr:`Bus.drops` by the reasons of
:data:`uavbridge.runtime.wire.DROP_REASONS`, payloads over ``MAX_PAYLOAD_BYTES`` (by
size, in the Zenoh thread, before copying; Zenoh itself refuses to reassemble messages
over :data:`MAX_ZENOH_MESSAGE_BYTES` in the default configuration and the shipped ones), samples that do not decode or are
implausible, keys that are not a vehicle's state key ("bad_key": other paths, ids that are
not a plain integer 1..65535), samples whose sender is not the key's vehicle ("spoofed"),
samples sent more than :attr:`BusConfig.max_future_s` ahead of this machine's clock
("implausible") and replays (a sender's seq not increasing: "out_of_order"; a seq far
ahead: "implausible"; a sender's sequence restarts when it leaves). What needs the
vehicle clock (stale, stamped in the future) is the agents' :class:`SequenceGate`. Access control proper (who may
publish which key) is the router's job: see ``deploy/zenoh/README.md``.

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
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import zenoh

from uavbridge.runtime.wire import MAX_PAYLOAD_BYTES, ReplayGate, StateSample, WireError, decode, encode

log = logging.getLogger(__name__)

ROOT = "uavbridge"


def state_key(swarm: str, uav_id: int | str) -> str:
    return f"{ROOT}/{swarm}/uav/{uav_id}/state"


def alive_key(swarm: str, uav_id: int | str) -> str:
    return f"{ROOT}/{swarm}/alive/{uav_id}"


#: Zenoh itself discards (uncounted; the link stays up) messages longer than this before
#: reassembling them (its default is 1 GiB); shorter oversized payloads are counted here
MAX_ZENOH_MESSAGE_BYTES = 16 << 20
_ID = re.compile(r"[1-9][0-9]{0,4}")  # what state_key writes for a u16 sender id; no "03", "+3", "3_0"
IDENTITY = "{id}"


def _id_from_key(key: str, swarm: str, kind: str) -> int | None:
    """The UAV id of a state or alive key of this swarm; None for any other key."""
    parts = key.split("/")
    if kind == "state" and len(parts) == 5 and parts[:3] == [ROOT, swarm, "uav"] and parts[4] == "state":
        part = parts[3]
    elif kind == "alive" and len(parts) == 4 and parts[:3] == [ROOT, swarm, "alive"]:
        part = parts[3]
    else:
        return None
    if not _ID.fullmatch(part) or int(part) > 0xFFFF:
        return None
    return int(part)


class BusError(RuntimeError):
    """The Zenoh configuration is unusable or the session cannot open (one line)."""


_SOURCE_LOCATION = re.compile(r"\s+at /\S+?\.rs:\d+\.?")


def zenoh_error_line(exc: BaseException) -> str:
    """One readable line from a ZError: the JSON5 parser's position and expectation, or the
    first line of the message, without Rust source locations, debug wrappers or quotes."""
    text = str(exc) or repr(exc)
    m = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text)  # Json5Err(Message { msg: "..." ...})
    if m:
        text = m.group(1)
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if lines and lines[0].startswith("-->"):  # the JSON5 parser: " --> 2:1", ..., "= expected ..."
        expected = next((ln.lstrip("= ") for ln in lines if ln.startswith("=")), "syntax error")
        return f"line {lines[0][3:].strip()}: {expected}"
    return _SOURCE_LOCATION.sub("", lines[0] if lines else "invalid").strip(" '\"") or "invalid"


@dataclass(frozen=True)
class BusConfig:
    swarm: str = "default"
    #: Zenoh JSON5 file; when given, listen/connect below are ignored
    zenoh_config_file: str | None = None
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    connect: tuple[str, ...] = ()
    #: replaces ``{id}`` in ``zenoh_config_file``'s name and text: the agent's UAV id,
    #: ``monitor`` for a ground station (None: the file must not contain ``{id}``)
    identity: str | None = None
    #: samples sent (their ``sent_us``) further ahead of this machine's wall clock are
    #: implausible (the bus assumes clocks synchronised to well within this)
    max_future_s: float = 10.0

    def __post_init__(self) -> None:
        if not self.swarm or any(c in self.swarm for c in "/*$?#"):
            raise ValueError(f"bad swarm name {self.swarm!r} (no / * $ ? #)")
        if self.identity is not None and not re.fullmatch(r"[A-Za-z0-9_-]+", self.identity):
            raise ValueError(f"bad identity {self.identity!r} (letters, digits, - and _)")
        if not self.max_future_s > 0:
            raise ValueError("max_future_s must be > 0")

    def config_path(self) -> Path | None:
        """``zenoh_config_file`` with ``{id}`` expanded (BusError without an identity)."""
        if not self.zenoh_config_file:
            return None
        return Path(expand_identity(self.zenoh_config_file, self.identity, self.zenoh_config_file))


def expand_identity(text: str, identity: str | None, source: str) -> str:
    if IDENTITY not in text:
        return text
    if identity is None:
        raise BusError(f"--zenoh-config {source}: contains {IDENTITY} but this session has no identity "
                       "(one Zenoh session per agent: fly --processes)")
    return text.replace(IDENTITY, identity)


def zenoh_config(bc: BusConfig) -> zenoh.Config:
    if bc.zenoh_config_file:
        path = bc.config_path()
        try:
            text = expand_identity(path.read_text(), bc.identity, str(path))
        except OSError as exc:
            raise BusError(f"--zenoh-config {path}: {exc.strerror or exc}") from None
        except UnicodeDecodeError:
            raise BusError(f"--zenoh-config {path}: not a text file") from None
        try:
            return zenoh.Config.from_json5(text)
        except Exception as exc:  # zenoh raises ZError with the parser's message
            raise BusError(f"--zenoh-config {path}: {zenoh_error_line(exc)}") from None
    conf = {"mode": "peer", "scouting": {"multicast": {"enabled": False}},
            "listen": {"endpoints": list(bc.listen)},
            "transport": {"link": {"rx": {"max_message_size": MAX_ZENOH_MESSAGE_BYTES}}}}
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
        #: dropped samples per reason (:data:`uavbridge.runtime.wire.DROP_REASONS`)
        self.drops: collections.Counter[str] = collections.Counter()
        self.received = 0
        self.listener_errors = 0
        self._gate = ReplayGate()  # seq only: the bus has no vehicle clock
        self._oversized = 0  # counted in the Zenoh thread, folded into drops on the loop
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
            raise BusError(f"cannot open the Zenoh session: {zenoh_error_line(exc)}") from None
        try:
            # everything under the swarm, so that samples on keys outside the schema are
            # counted ("bad_key") rather than unseen
            self._declared.append(self.session.declare_subscriber(f"{ROOT}/{self.cfg.swarm}/**", self._on_sample))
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
        self._gate.forget(uav_id)  # a fresh sequence (a new flight on a reused bus)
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
        try:
            if len(sample.payload) > MAX_PAYLOAD_BYTES:  # by size, before copying a byte
                with self._lock:
                    self._oversized += 1
                    if self._scheduled:
                        return
                    self._scheduled = True
                self._hand_off(self._drain)
                return
            item = (sample.payload.to_bytes(), time.time_ns())
            key = str(sample.key_expr)
        except Exception:  # never raise into Zenoh's thread
            log.exception("bus: unreadable sample")
            return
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
            oversized, self._oversized = self._oversized, 0
            self._scheduled = False
        if oversized:
            self.received += oversized
            self.drops["oversized"] += oversized
        listeners = list(self._state_listeners)  # once a drain: N listeners x N samples in one process
        for key, (payload, recv_ns) in batch.items():
            self.received += 1
            try:
                s = self.check(key, payload, recv_ns)
            except WireError as exc:
                self.drops[exc.reason] += 1
                log.debug("bus: dropped %s: %s", key, exc)
                continue
            for fn in listeners:
                try:
                    fn(s, recv_ns)
                except Exception:  # one listener's bug must not starve the others
                    self.listener_errors += 1
                    log.exception("bus: state listener failed")

    def check(self, key: str, payload: bytes, recv_ns: int) -> StateSample:
        """The sample a payload received on ``key`` at ``recv_ns`` (wall clock) carries, or
        :class:`WireError` with the reason it is dropped. Accepting it advances the
        sender's replay gate."""
        uid = _id_from_key(key, self.cfg.swarm, "state")
        if uid is None:
            raise WireError("bad_key", key)
        s = decode(payload)
        if uid != s.sender_id:
            raise WireError("spoofed", f"uav {s.sender_id}'s sample on uav {uid}'s key")
        if s.sent_us * 1000 - recv_ns > self.cfg.max_future_s * 1e9:
            raise WireError("implausible", f"uav {uid} sent {(s.sent_us * 1000 - recv_ns) / 1e9:.0f} s in the future")
        self._gate.accept(s)
        return s

    def _presence(self, key: str, present: bool) -> None:
        uid = _id_from_key(key, self.cfg.swarm, "alive")
        if uid is None:
            self.drops["bad_key"] += 1
            return
        if present:
            if uid in self.present:
                return
            self.present.add(uid)
        else:
            self.present.discard(uid)
            # a sender that left may come back counting from 1. Only a leave resets the gate:
            # Zenoh orders a join against the sender's samples loosely, and a join that lands
            # after its first samples must not reopen the gate to a replay of them
            self._gate.forget(uid)
        log.debug("uav %d %s", uid, "joined" if present else "left")
        for fn in list(self._presence_listeners):
            fn(uid, present)

    def put_raw(self, uav_id: int, payload: bytes) -> None:
        """Publish arbitrary bytes on a vehicle's state key (tests, fault demos)."""
        assert self.session is not None
        self.session.put(state_key(self.cfg.swarm, uav_id), payload)
