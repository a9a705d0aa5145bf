"""Versioned compact binary format of a vehicle's state on the Zenoh bus.

One sample is 64 bytes, little-endian, ``struct`` format :data:`STATE_FORMAT`:

=========  ======  =========================================================
field      type    meaning
=========  ======  =========================================================
magic      2s      ``b"UB"``
version    u8      :data:`VERSION` (receivers drop other versions, counted)
flags      u8      :class:`Flags` bits (armed, offboard, leader, done, ...)
sender_id  u16     MAVLink system id = UAV id (1..N)
reserved   u16     0
seq        u32     per-sender sequence number, strictly increasing
stamp_ms   u64     swarm time of the state, ms since the mission epoch (the sender's
                   LOCAL_POSITION_NED.time_boot_ms mapped through its SYSTEM_TIME:
                   uavbridge.runtime.frames; one clock for every sender)
sent_us    u64     sender's wall clock at publication, µs since the epoch
pos_ned_m  2×f64   north, east (m) in the mission frame (about the mission origin)
vel_ned    2×f32   north, east velocity (m/s)
heading    f32     yaw, rad in [0, 2π)
speed      f32     |v| (m/s)
clearance  f32     sender's nearest obstacle surface minus its radius, m (inf: none)
=========  ======  =========================================================

:func:`decode` never raises anything but :class:`WireError`, whose ``reason`` is one of
:data:`DROP_REASONS` so that receivers can count drops per cause. It checks, in order:
size (more than :data:`MAX_PAYLOAD_BYTES`: "oversized", before reading anything), magic
("malformed"), version ("unknown_version"), exact size and finite values ("malformed"),
and physical plausibility ("implausible": a position beyond :data:`MAX_POS_M`, a speed
beyond :data:`MAX_SPEED_M_S`, a heading beyond ±:data:`MAX_HEADING_RAD`). A receiver's
clock is needed for the rest: :class:`SequenceGate` drops replays ("out_of_order"), old
samples ("stale") and samples stamped in the receiver's future ("implausible").
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

MAGIC = b"UB"
VERSION = 1
STATE_FORMAT = "<2sBBHHIQQddfffff"
STATE_SIZE = struct.calcsize(STATE_FORMAT)
_STRUCT = struct.Struct(STATE_FORMAT)

#: why a received sample was dropped (the keys of every drop counter; the one list):
#: malformed (not this format, wrong size, non-finite), unknown_version, oversized (longer
#: than any version may be: dropped by size before decoding), implausible (values or
#: stamps no vehicle can have), spoofed (the sample's sender is not its key's vehicle),
#: bad_key (a key under the swarm that is not a vehicle's state key, e.g. a non-integer
#: id), stale, out_of_order (replayed or reordered), own, injected_loss
DROP_REASONS = ("malformed", "unknown_version", "oversized", "implausible", "spoofed", "bad_key",
                "stale", "out_of_order", "own", "injected_loss")

#: longest payload a receiver reads (a later version may grow the sample up to this)
MAX_PAYLOAD_BYTES = 1024
#: plausibility limits (far beyond any arena or airframe)
MAX_POS_M = 1e6
MAX_SPEED_M_S = 1000.0
MAX_HEADING_RAD = 4 * math.pi
#: a sample stamped more than this ahead of the receiver's vehicle clock is implausible
MAX_FUTURE_MS = 5000
#: a sender's seq jumping further ahead than this is implausible (hours of samples lost)
MAX_SEQ_STEP = 100_000


class Flags(enum.IntFlag):
    ARMED = 1
    OFFBOARD = 2
    LEADER = 4
    DONE = 8  # the sender finished its mission (the leader: the swarm's flight is over)
    FAILED = 16  # the sender's mission failed (collision, timeout, out of bounds)
    READY = 32  # airborne and waiting for the swarm to start setpoint control


class WireError(ValueError):
    """A sample that cannot be accepted; ``reason`` is one of :data:`DROP_REASONS`."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True)
class StateSample:
    """One vehicle state as published on ``uavbridge/<swarm>/uav/<id>/state``."""

    sender_id: int
    seq: int
    stamp_ms: int
    sent_us: int
    pos_ned_m: tuple[float, float]
    vel_ned_m_s: tuple[float, float]
    heading_rad: float
    speed_m_s: float
    clearance_m: float = math.inf
    flags: Flags = Flags(0)

    @property
    def stamp_s(self) -> float:
        return self.stamp_ms / 1000.0


def encode(s: StateSample) -> bytes:
    return _STRUCT.pack(MAGIC, VERSION, int(s.flags) & 0xFF, s.sender_id, 0, s.seq & 0xFFFFFFFF,
                        s.stamp_ms, s.sent_us, s.pos_ned_m[0], s.pos_ned_m[1], s.vel_ned_m_s[0],
                        s.vel_ned_m_s[1], s.heading_rad, s.speed_m_s, s.clearance_m)


def decode(buf: bytes) -> StateSample:
    """Bytes -> sample; raises :class:`WireError` (see the module docstring) otherwise."""
    if not isinstance(buf, (bytes, bytearray, memoryview)):
        raise WireError("malformed", "not bytes")
    if len(buf) > MAX_PAYLOAD_BYTES:
        raise WireError("oversized", f"{len(buf)} bytes > {MAX_PAYLOAD_BYTES}")
    buf = bytes(buf)
    if len(buf) < 3 or buf[:2] != MAGIC:
        raise WireError("malformed", "bad magic")
    if buf[2] != VERSION:
        raise WireError("unknown_version", f"version {buf[2]}")
    if len(buf) != STATE_SIZE:
        raise WireError("malformed", f"{len(buf)} bytes, expected {STATE_SIZE}")
    (_m, _v, flags, sender, _r, seq, stamp_ms, sent_us, pn, pe, vn, ve, hdg, spd, clr) = _STRUCT.unpack(buf)
    finite = (pn, pe, vn, ve, hdg, spd)
    if sender == 0 or not all(math.isfinite(x) for x in finite) or math.isnan(clr):
        raise WireError("malformed", "bad sender id or non-finite value")
    if max(abs(pn), abs(pe)) > MAX_POS_M or max(abs(vn), abs(ve), abs(spd)) > MAX_SPEED_M_S \
            or abs(hdg) > MAX_HEADING_RAD or clr < -MAX_POS_M:
        raise WireError("implausible", f"uav {sender}: position, speed or heading out of range")
    return StateSample(sender, seq, stamp_ms, sent_us, (pn, pe), (vn, ve), hdg, spd, clr, Flags(flags))


class SequenceGate:
    """Per-sender acceptance: strictly increasing seq, not older than ``stale_ms``, not
    stamped more than ``future_ms`` ahead of the receiver.

    ``accept(sample, now_ms)`` raises :class:`WireError` ("out_of_order", "stale" or
    "implausible") and then leaves the gate unchanged (a forged future stamp cannot lock
    the sender's real samples out); ``now_ms`` is the receiver's swarm time (same clock
    as ``stamp_ms``; None: no age checks). ``forget(id)`` resets a sender (it left; it may
    come back with a fresh sequence).
    """

    def __init__(self, stale_ms: int = 1000, future_ms: int = MAX_FUTURE_MS):
        self.stale_ms = stale_ms
        self.future_ms = future_ms
        self._last: dict[int, tuple[int, int]] = {}

    def accept(self, s: StateSample, now_ms: int | None = None) -> None:
        last = self._last.get(s.sender_id)
        if last is not None and (s.seq <= last[0] or s.stamp_ms < last[1]):
            raise WireError("out_of_order", f"uav {s.sender_id} seq {s.seq} after {last[0]}")
        if now_ms is not None and now_ms - s.stamp_ms > self.stale_ms:
            raise WireError("stale", f"uav {s.sender_id} {now_ms - s.stamp_ms} ms old")
        if now_ms is not None and s.stamp_ms - now_ms > self.future_ms:
            raise WireError("implausible", f"uav {s.sender_id} stamped {s.stamp_ms - now_ms} ms ahead")
        self._last[s.sender_id] = (s.seq, s.stamp_ms)

    def forget(self, sender_id: int) -> None:
        self._last.pop(sender_id, None)


class ReplayGate:
    """Per-sender replay filter for a receiver without a vehicle clock (the bus): a sample
    whose seq is not above the sender's last accepted one is a replay or a duplicate
    ("out_of_order"); one more than :data:`MAX_SEQ_STEP` ahead is "implausible" and does
    not move the gate (a garbage seq cannot lock the sender's real samples out). Only the
    sequence is checked: stamps need the receiver's clock (:class:`SequenceGate`)."""

    def __init__(self, max_step: int = MAX_SEQ_STEP):
        self.max_step = max_step
        self._last: dict[int, int] = {}

    def accept(self, s: StateSample) -> None:
        last = self._last.get(s.sender_id)
        if last is not None:
            if s.seq <= last:
                raise WireError("out_of_order", f"uav {s.sender_id} seq {s.seq} after {last}")
            if s.seq - last > self.max_step:
                raise WireError("implausible", f"uav {s.sender_id} seq jumped {s.seq - last}")
        self._last[s.sender_id] = s.seq

    def forget(self, sender_id: int) -> None:
        self._last.pop(sender_id, None)
