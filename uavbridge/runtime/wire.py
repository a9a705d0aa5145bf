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
stamp_ms   u64     vehicle time of the state (LOCAL_POSITION_NED.time_boot_ms)
sent_us    u64     sender's wall clock at publication, µs since the epoch
pos_ned_m  2×f64   north, east (m)
vel_ned    2×f32   north, east velocity (m/s)
heading    f32     yaw, rad in [0, 2π)
speed      f32     |v| (m/s)
clearance  f32     sender's nearest obstacle surface minus its radius, m (inf: none)
=========  ======  =========================================================

:func:`decode` never raises anything but :class:`WireError`, whose ``reason`` is one of
:data:`DROP_REASONS` so that receivers can count drops per cause.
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

#: why a received sample was dropped (the keys of every drop counter)
DROP_REASONS = ("malformed", "unknown_version", "stale", "out_of_order", "own", "injected_loss")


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
    """Bytes -> sample; raises :class:`WireError` (malformed / unknown_version) otherwise."""
    if not isinstance(buf, (bytes, bytearray, memoryview)):
        raise WireError("malformed", "not bytes")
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
    return StateSample(sender, seq, stamp_ms, sent_us, (pn, pe), (vn, ve), hdg, spd, clr, Flags(flags))


class SequenceGate:
    """Per-sender acceptance: strictly increasing seq, not older than ``stale_ms``.

    ``accept(sample, now_ms)`` raises :class:`WireError` ("out_of_order" or "stale");
    ``now_ms`` is the receiver's vehicle time (same clock as ``stamp_ms``). ``forget(id)``
    resets a sender (it left; it may come back with a fresh sequence).
    """

    def __init__(self, stale_ms: int = 1000):
        self.stale_ms = stale_ms
        self._last: dict[int, tuple[int, int]] = {}

    def accept(self, s: StateSample, now_ms: int | None = None) -> None:
        last = self._last.get(s.sender_id)
        if last is not None and (s.seq <= last[0] or s.stamp_ms < last[1]):
            raise WireError("out_of_order", f"uav {s.sender_id} seq {s.seq} after {last[0]}")
        if now_ms is not None and now_ms - s.stamp_ms > self.stale_ms:
            raise WireError("stale", f"uav {s.sender_id} {now_ms - s.stamp_ms} ms old")
        self._last[s.sender_id] = (s.seq, s.stamp_ms)

    def forget(self, sender_id: int) -> None:
        self._last.pop(sender_id, None)
