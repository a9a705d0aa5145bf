"""MAVLink protocol constants and datagram codec helpers shared by the link and the SITL.

Pure protocol knowledge: named type-mask flags, the flight-mode encodings of the two
personalities (PX4 custom main/sub modes, ArduCopter mode numbers), and a datagram parser
that turns one UDP payload into decoded messages plus drop counters, never raising.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import math
import operator
import struct
import time
from dataclasses import dataclass
from typing import Callable

from pymavlink.dialects.v20 import common as mavlink2

try:  # pymavlink uses it too when installed (pyproject lists it)
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover - then every datagram takes the decoding path
    _mcrf4xx = None

# ----------------------------------------------------------------------------- type mask
# SET_POSITION_TARGET_LOCAL_NED.type_mask: a set bit means "ignore this field"
# (MAVLink common.xml POSITION_TARGET_TYPEMASK).
POSITION_TARGET_TYPEMASK_X_IGNORE = 1
POSITION_TARGET_TYPEMASK_Y_IGNORE = 2
POSITION_TARGET_TYPEMASK_Z_IGNORE = 4
POSITION_TARGET_TYPEMASK_VX_IGNORE = 8
POSITION_TARGET_TYPEMASK_VY_IGNORE = 16
POSITION_TARGET_TYPEMASK_VZ_IGNORE = 32
POSITION_TARGET_TYPEMASK_AX_IGNORE = 64
POSITION_TARGET_TYPEMASK_AY_IGNORE = 128
POSITION_TARGET_TYPEMASK_AZ_IGNORE = 256
POSITION_TARGET_TYPEMASK_FORCE_SET = 512
POSITION_TARGET_TYPEMASK_YAW_IGNORE = 1024
POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE = 2048

POSITION_IGNORE = (POSITION_TARGET_TYPEMASK_X_IGNORE | POSITION_TARGET_TYPEMASK_Y_IGNORE
                   | POSITION_TARGET_TYPEMASK_Z_IGNORE)
VELOCITY_IGNORE = (POSITION_TARGET_TYPEMASK_VX_IGNORE | POSITION_TARGET_TYPEMASK_VY_IGNORE
                   | POSITION_TARGET_TYPEMASK_VZ_IGNORE)
ACCEL_IGNORE = (POSITION_TARGET_TYPEMASK_AX_IGNORE | POSITION_TARGET_TYPEMASK_AY_IGNORE
                | POSITION_TARGET_TYPEMASK_AZ_IGNORE)

#: Velocity + yaw rate (ArduPilot "Copter guided mode commands": use velocity and yaw
#: rate, ignore position, acceleration and yaw) = 0x05C7.
TYPEMASK_VELOCITY_YAW_RATE = POSITION_IGNORE | ACCEL_IGNORE | POSITION_TARGET_TYPEMASK_YAW_IGNORE
#: Velocity only (yaw and yaw rate ignored) = 0x0DC7.
TYPEMASK_VELOCITY = TYPEMASK_VELOCITY_YAW_RATE | POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
#: Velocity + absolute yaw (MAVSDK's VelocityNedYaw) = 0x09C7.
TYPEMASK_VELOCITY_YAW = POSITION_IGNORE | ACCEL_IGNORE | POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE

# ----------------------------------------------------------------------------- personalities
PX4 = "px4"
ARDUPILOT = "ardupilot"

# PX4 custom mode: main mode in bits 16..23, sub mode in bits 24..31 (px4_custom_mode.h).
PX4_MAIN_MANUAL, PX4_MAIN_ALTCTL, PX4_MAIN_POSCTL, PX4_MAIN_AUTO = 1, 2, 3, 4
PX4_MAIN_ACRO, PX4_MAIN_OFFBOARD, PX4_MAIN_STABILIZED = 5, 6, 7
PX4_SUB_AUTO_READY, PX4_SUB_AUTO_TAKEOFF, PX4_SUB_AUTO_LOITER = 1, 2, 3
PX4_SUB_AUTO_MISSION, PX4_SUB_AUTO_RTL, PX4_SUB_AUTO_LAND = 4, 5, 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


#: mode name -> PX4 custom_mode
PX4_MODES: dict[str, int] = {
    "manual": px4_custom_mode(PX4_MAIN_MANUAL),
    "altctl": px4_custom_mode(PX4_MAIN_ALTCTL),
    "posctl": px4_custom_mode(PX4_MAIN_POSCTL),
    "offboard": px4_custom_mode(PX4_MAIN_OFFBOARD),
    "stabilized": px4_custom_mode(PX4_MAIN_STABILIZED),
    "acro": px4_custom_mode(PX4_MAIN_ACRO),
    "ready": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_READY),
    "takeoff": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF),
    "hold": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
    "mission": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION),
    "rtl": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
    "land": px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
}

#: mode name -> ArduCopter mode number (ArduCopter/mode.h)
ARDUPILOT_MODES: dict[str, int] = {
    "stabilize": 0, "acro": 1, "althold": 2, "auto": 3, "guided": 4, "loiter": 5,
    "rtl": 6, "land": 9, "poshold": 16, "brake": 17,
}

MODES: dict[str, dict[str, int]] = {PX4: PX4_MODES, ARDUPILOT: ARDUPILOT_MODES}
#: the mode a setpoint-controlled vehicle flies in, and where it holds
OFFBOARD_MODE = {PX4: "offboard", ARDUPILOT: "guided"}
HOLD_MODE = {PX4: "hold", ARDUPILOT: "brake"}

MAV_AUTOPILOT = {PX4: mavlink2.MAV_AUTOPILOT_PX4, ARDUPILOT: mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA}


def personality_of(autopilot_enum: int) -> str | None:
    for name, val in MAV_AUTOPILOT.items():
        if val == autopilot_enum:
            return name
    return None


def mode_name(personality: str, custom_mode: int) -> str:
    """Mode name of a HEARTBEAT custom_mode ("unknown(N)" if not in the table)."""
    table = MODES.get(personality, {})
    if personality == PX4:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        if main != PX4_MAIN_AUTO:
            custom_mode = px4_custom_mode(main)  # sub mode only matters for AUTO
        else:
            custom_mode = px4_custom_mode(main, sub)
    for name, val in table.items():
        if val == custom_mode:
            return name
    return f"unknown({custom_mode})"


# ----------------------------------------------------------------------------- plausibility
#: bounds beyond which a received value is malformed (a counted drop / refusal) on either
#: side of the link: positions within 1000 km of the origin, speeds below 1 km/s, angles
#: within two turns, turn rates below 100 rad/s
MAX_ABS_POS_M = 1e6
MAX_ABS_VEL_M_S = 1e3
MAX_ABS_ANGLE_RAD = 4 * math.pi
MAX_ABS_RATE_RAD_S = 100.0


def integral(x: float | None, lo: int, hi: int) -> int | None:
    """``x`` as an int if it is a finite whole number in [lo, hi], else None."""
    if x is None or not isinstance(x, (int, float)) or not math.isfinite(x) or x != int(x):
        return None
    return int(x) if lo <= x <= hi else None


# ----------------------------------------------------------------------------- codec helpers
class CallbackWriter:
    """File-like object for ``MAVLink(file=...)``: ``write(buf)`` calls ``send(bytes)``."""

    def __init__(self, send: Callable[[bytes], None]) -> None:
        self._send = send

    def write(self, buf: bytes) -> None:
        self._send(bytes(buf))


#: why a MAVLink 2 codec refused a frame's signature (keys of :attr:`Codec.sig_rejected`)
SIG_UNSIGNED, SIG_BAD_SIGNATURE, SIG_REPLAY = "unsigned", "bad_signature", "replay"
#: a stream not heard before may start at most this far (10 µs units = 60 s) behind our
#: own signing timestamp (MAVLink 2 signing spec; what pymavlink and the C library use)
SIGNING_NEW_STREAM_WINDOW = 6_000_000


class Codec(mavlink2.MAVLink):
    """pymavlink's generated codec whose MAVLink 2 signature check says WHY it refused a
    frame (``sig_rejected``: unsigned / bad signature / replay).

    pymavlink's own ``check_signature`` records a stream's timestamp *before* it verifies
    the signature, so one forged frame with a far-future timestamp would make every later
    genuine frame of that stream look like a replay (and unauthenticated frames grow its
    stream table). Here the HMAC is checked first; only an authentic frame advances the
    stream's timestamp. Replay rule as the spec: a known stream's timestamp must increase;
    a new stream may start at most one minute behind our own timestamp.
    """

    def __init__(self, file, srcSystem: int = 0, srcComponent: int = 0) -> None:
        super().__init__(file, srcSystem=srcSystem, srcComponent=srcComponent)
        self.allow_unsigned: Callable[[int], bool] | None = None
        self.sig_rejected: dict[str, int] = {SIG_UNSIGNED: 0, SIG_BAD_SIGNATURE: 0, SIG_REPLAY: 0}
        self._sig_failure: str | None = None  # reason of the signed frame being decoded

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:  # noqa: N803
        sign = self.signing
        assert sign.secret_key is not None
        link_id = msgbuf[-13]
        tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        stamp = tlow + (thigh << 32)
        digest = hashlib.sha256(bytes(sign.secret_key) + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            self._sig_failure = SIG_BAD_SIGNATURE
            return False
        key = (link_id, srcSystem, srcComponent)
        last = sign.stream_timestamps.get(key)
        if (last is not None and stamp <= last) or (last is None and stamp + SIGNING_NEW_STREAM_WINDOW < sign.timestamp):
            self._sig_failure = SIG_REPLAY
            return False
        sign.stream_timestamps[key] = stamp
        sign.timestamp = max(sign.timestamp, stamp)
        self._sig_failure = None
        return True

    def _accept_unsigned(self, _mav, msgid: int) -> bool:
        """pymavlink calls this for every unsigned frame and every signed frame whose
        signature failed (signing on); False drops the frame."""
        reason, self._sig_failure = self._sig_failure or SIG_UNSIGNED, None
        ok = bool(self.allow_unsigned is not None and self.allow_unsigned(msgid))
        if not ok:
            self.sig_rejected[reason] += 1
        return ok


def new_codec(send: Callable[[bytes], None], source_system: int, source_component: int) -> Codec:
    mav = Codec(CallbackWriter(send), srcSystem=source_system, srcComponent=source_component)
    mav.robust_parsing = True
    return mav


def setup_signing(mav: mavlink2.MAVLink, key: bytes, *, sign_outgoing: bool = True,
                  allow_unsigned: Callable[[int], bool] | None = None, link_id: int = 0,
                  timestamp_10us: int | None = None) -> None:
    """MAVLink 2 signing on a codec: 32-byte key; unsigned (or badly signed) messages
    accepted only where ``allow_unsigned(msgid)`` says so (default: none)."""
    if len(key) != 32:
        raise ValueError("a MAVLink 2 signing key is 32 bytes")
    mav.signing.secret_key = bytes(key)
    mav.signing.sign_outgoing = sign_outgoing
    mav.signing.link_id = link_id
    # signing timestamp: 10 µs units since 2015-01-01 (MAVLink signing spec)
    if timestamp_10us is None:
        timestamp_10us = int((time.time() - 1420070400) * 100_000)
    mav.signing.timestamp = timestamp_10us
    if isinstance(mav, Codec):
        mav.allow_unsigned = allow_unsigned
        mav.signing.allow_unsigned_callback = mav._accept_unsigned
    else:
        mav.signing.allow_unsigned_callback = (
            (lambda _m, msgid: bool(allow_unsigned(msgid))) if allow_unsigned else (lambda _m, _id: False))


def load_key_file(path: str) -> bytes:
    """A signing key file: 32 raw bytes, or 64 hex digits, or any text (SHA-256 of it,
    like MAVProxy's ``signing setup PASSPHRASE``)."""
    import hashlib
    from pathlib import Path

    data = Path(path).read_bytes()
    if len(data) == 32:
        return data
    text = data.strip()
    try:
        if len(text) == 64:
            return bytes.fromhex(text.decode("ascii"))
    except (ValueError, UnicodeDecodeError):
        pass
    if not text:
        raise ValueError(f"{path}: empty signing key file")
    return hashlib.sha256(text).digest()


def signing_key_from_flag(path: str, flag: str) -> bytes:
    """:func:`load_key_file` for a command-line flag: a bad file is one UserError line."""
    from uavbridge.errors import UserError

    try:
        return load_key_file(path)
    except (OSError, ValueError) as exc:
        raise UserError(f"{flag} {path}: {getattr(exc, 'strerror', None) or exc}") from None


async def command_until_ack(send: Callable[[int], None], ack: asyncio.Future, timeout_s: float, retry_s: float,
                            timeout_error: Callable[[], Exception]) -> int:
    """COMMAND_LONG retransmission as MAVLink specifies it: ``send(confirmation)`` with
    confirmation 0, 1, 2, ... every ``retry_s`` until ``ack`` (set by the receive path with
    the final COMMAND_ACK's MAV_RESULT) resolves; ``timeout_error()`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    confirmation = 0
    while True:
        send(confirmation)
        confirmation = min(confirmation + 1, 255)
        left = deadline - time.monotonic()
        if left <= 0:
            raise timeout_error()
        try:
            async with asyncio.timeout(min(retry_s, left)):
                return await asyncio.shield(ack)
        except TimeoutError:
            continue


@dataclass
class RxCounters:
    """Receive-side robustness counters of one codec (monotonic)."""

    rx_datagrams: int = 0
    rx_packets: int = 0
    rx_bad_crc: int = 0
    rx_bad_frames: int = 0  # bad length / incompat flags / undecodable
    rx_garbage_bytes: int = 0  # bytes skipped before a frame marker
    rx_truncated: int = 0  # datagrams ending inside a frame
    rx_oversized: int = 0  # datagrams longer than any MAVLink frame could be
    rx_unknown_msgid: int = 0
    rx_unsigned_rejected: int = 0  # signing on: unsigned frame of a message that must be signed
    rx_bad_signature_rejected: int = 0  # signed with another key (or corrupted signature)
    rx_replay_rejected: int = 0  # authentic signature, timestamp not newer than the stream's
    rx_bad_values: int = 0  # decoded frames whose fields were non-finite / out of range

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


#: largest MAVLink 2 frame: 10 header + 255 payload + 2 CRC + 13 signature
MAX_FRAME_BYTES = 280
#: largest datagram accepted (several frames may share one)
MAX_DATAGRAM_BYTES = 8192


#: the last datagram split and its frames: a received datagram is split by the link's
#: tlog tap and then by its parser (the same bytes object, one after the other)
_last_split: tuple[bytes | None, list[bytes] | None] = (None, None)


def split_clean_frames(data: bytes) -> list[bytes] | None:
    """The frames of a datagram made only of whole, unsigned MAVLink 2 frames of known
    messages with a good CRC (what the bundled SITL and this bridge send), without
    decoding a field; None for anything else (signed, MAVLink 1, garbage, a bad CRC, an
    unknown message, a cut frame, no fast CRC): :func:`parse_datagram` then decodes and
    counts it. A frame's bytes are what ``m.get_msgbuf()`` of its decoded message gives.
    The list is not to be modified: the same ``bytes`` object split again (the next
    caller of one received datagram) gets the same list."""
    global _last_split
    last, frames = _last_split
    if data is last and type(data) is bytes:
        return frames
    frames = _split_clean_frames(data)
    if type(data) is bytes:
        _last_split = (data, frames)
    return frames


def _split_clean_frames(data: bytes) -> list[bytes] | None:
    n = len(data)
    if _mcrf4xx is None or n > MAX_DATAGRAM_BYTES:
        return None
    out = []
    i = 0
    msgmap = mavlink2.mavlink_map
    while i < n:
        if i + 12 > n or data[i] != 0xFD or data[i + 2] != 0:
            return None
        end = i + 12 + data[i + 1]
        if end > n:
            return None
        cls = msgmap.get(data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16))
        if cls is None or data[i + 1] > cls.unpacker.size:
            return None
        if _mcrf4xx(bytes(data[i + 1:end - 2]) + bytes((cls.crc_extra,)), 0xFFFF) != data[end - 2] | (data[end - 1] << 8):
            return None
        out.append(bytes(data[i:end]))
        i = end
    return out


class _FramePlan:
    """What :func:`send_frame` and :func:`decode_frame` need of one message class, computed
    once from the class pymavlink generated (its wire order, array lengths, CRC extra)."""

    __slots__ = ("cls", "msgid", "unpacker", "csize", "extra", "wire", "arrays", "fields", "plain", "take", "nwire",
                 "id_lo", "id_hi")

    def __init__(self, cls) -> None:
        self.cls = cls
        self.msgid = cls.id
        self.unpacker = cls.unpacker
        self.csize = cls.unpacker.size
        self.extra = bytes((cls.crc_extra,))
        orders, lengths = cls.orders, cls.lengths
        xml_of_wire = sorted(range(len(orders)), key=lambda i: orders[i])  # wire slot -> argument index
        # packing (as the class's pack()): a numeric array is one argument, len items on the wire; a char array one item
        self.wire = tuple((i, lengths[orders[i]] if lengths[orders[i]] > 1 and cls.fieldtypes[i] != "char" else 0)
                          for i in xml_of_wire)
        self.arrays = any(n for _i, n in self.wire)
        self.nwire = len(self.wire)
        # the arguments in wire order at once (a C call; itemgetter of one index returns the item, not a tuple)
        order = [i for i, _n in self.wire]
        getter = operator.itemgetter(*order) if order else (lambda _f: ())
        self.take = getter if len(order) != 1 else (lambda f, _i=order[0]: (f[_i],))
        self.id_lo, self.id_hi = self.msgid & 0xFFFF, self.msgid >> 16
        # unpacking (as MAVLink.decode): per argument, its first item and item count
        self.fields = tuple((sum(lengths[:orders[i]]), lengths[orders[i]]) for i in range(len(orders)))
        self.plain = sum(lengths) == len(lengths)


_PLANS: dict[type, _FramePlan] = {}
_PLANS_BY_ID: dict[int, _FramePlan] = {}
_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_CRC16 = struct.Struct("<H")


def _plan(cls) -> _FramePlan:
    plan = _PLANS.get(cls)
    if plan is None:
        plan = _PLANS[cls] = _PLANS_BY_ID[cls.id] = _FramePlan(cls)
    return plan


def send_frame(mav: mavlink2.MAVLink, cls, *fields) -> None:
    """``mav.send(cls(*fields))`` (the generated ``<message>_send(*fields)``: the fields in
    the message definition's order) without building the message object: the same frame
    bytes, sequence number and counters for an unsigned MAVLink 2 codec (payload packed
    in wire order with the class's struct, trailing zeros cut, CRC with its CRC extra).
    A signing codec, one with a send callback, no fast CRC, or not every field given:
    pymavlink's own send."""
    plan = _PLANS.get(cls) or _plan(cls)
    if (_mcrf4xx is None or mav.signing.sign_outgoing or mav.send_callback is not None
            or len(fields) != plan.nwire):  # (the class fills in default extension fields, or says what is missing)
        mav.send(cls(*fields))
        return
    if plan.arrays:
        wire = []
        for i, n in plan.wire:
            if n:
                wire.extend(fields[i][:n])
            else:
                wire.append(fields[i])
    else:
        wire = plan.take(fields)
    payload = plan.unpacker.pack(*wire)
    payload = payload.rstrip(b"\x00") or payload[:1]  # MAVLink 2: trailing zeros cut, one byte at least
    buf = _HEADER_V2.pack(253, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, plan.id_lo,
                          plan.id_hi) + payload
    buf += _CRC16.pack(_mcrf4xx(buf[1:] + plan.extra, 0xFFFF))
    mav.file.write(buf)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)


def decode_frame(frame: bytes):
    """``mav.decode(bytearray(frame))`` of a frame :func:`split_clean_frames` returned (an
    unsigned MAVLink 2 frame of a known message, CRC checked, payload not longer than the
    message's): the same message object (fields, header, buffers), without checking
    again what the split checked."""
    plan = _PLANS_BY_ID.get(frame[7] | (frame[8] << 8) | (frame[9] << 16))
    if plan is None:
        plan = _plan(mavlink2.mavlink_map[frame[7] | (frame[8] << 8) | (frame[9] << 16)])
    msgbuf = bytearray(frame)
    mbuf = msgbuf[10:-2]
    if len(mbuf) < plan.csize:
        mbuf.extend(bytes(plan.csize - len(mbuf)))  # MAVLink 2: the cut trailing zeros
    t = plan.unpacker.unpack(mbuf)
    if plan.plain:
        tlist = [t[tip] for tip, _n in plan.fields]
    else:
        tlist = []
        for tip, n in plan.fields:
            v = t[tip]
            tlist.append(v if n == 1 or isinstance(v, bytes) else list(t[tip:tip + n]))
    for i, v in enumerate(tlist):
        if isinstance(v, bytes):
            tlist[i] = v.rstrip(b"\x00")
    m = plan.cls(*tlist)
    m._signed = False
    m._msgbuf = msgbuf
    m._payload = msgbuf[6:-2]  # sic: what MAVLink.decode keeps
    m._crc = frame[-2] | (frame[-1] << 8)
    m._header = mavlink2.MAVLink_header(plan.msgid, frame[2], frame[3], frame[1], frame[4], frame[5], frame[6])
    return m


def _decode_clean(mav: mavlink2.MAVLink, data: bytes) -> list | None:
    """The messages of a datagram of clean frames (:func:`split_clean_frames`), each
    decoded by the codec as its byte-by-byte parser would (same ``decode`` of the same
    frame bytes), without that parser's per-byte bookkeeping; None: not clean, or a frame
    the codec refuses (the caller's full parse then counts why)."""
    frames = split_clean_frames(data)
    if frames is None:
        return None
    try:
        out = [decode_frame(f) for f in frames]
    except Exception:  # noqa: BLE001 - the full parse says what it was
        return None
    mav.total_bytes_received += len(data)
    mav.total_packets_received += len(out)
    return out


def frame_msgid(frame: bytes) -> int:
    """The message id of a MAVLink 2 frame (header bytes 7-9, little-endian)."""
    return frame[7] | (frame[8] << 8) | (frame[9] << 16)


def parse_datagram_selected(mav: mavlink2.MAVLink, data: bytes, counters: RxCounters,
                            wanted: Callable[[bytes], bool]) -> list[tuple[int, object]] | None:
    """:func:`parse_datagram` for a reader that uses only some of the frames: per frame of
    a clean datagram (:func:`split_clean_frames`, no signing), ``(source system, message)``
    with the message decoded only where ``wanted(frame)`` (None where it is not: a frame
    nobody reads is not decoded). The counters count every frame, as
    :func:`parse_datagram` does. None: not a clean datagram, or a wanted frame the codec
    refuses (nothing counted: the caller's :func:`parse_datagram` then says why)."""
    if mav.signing.secret_key is not None:
        return None
    frames = split_clean_frames(data)
    if frames is None:
        return None
    try:
        out = [(f[5], decode_frame(f) if wanted(f) else None) for f in frames]
    except Exception:  # noqa: BLE001 - the full parse says what it was
        return None
    mav.total_bytes_received += len(data)
    mav.total_packets_received += len(out)
    counters.rx_datagrams += 1
    counters.rx_packets += len(out)
    return out


def parse_datagram(mav: mavlink2.MAVLink, data: bytes, counters: RxCounters) -> list:
    """Decode every complete frame in one UDP payload; count and drop the rest.

    Each datagram is parsed on its own (a frame never spans datagrams on UDP), so a
    truncated frame cannot corrupt the next datagram. Never raises.
    """
    if mav.signing.secret_key is None:
        fast = _decode_clean(mav, data)
        if fast is not None:
            counters.rx_datagrams += 1
            counters.rx_packets += len(fast)
            return fast
    counters.rx_datagrams += 1
    if len(data) > MAX_DATAGRAM_BYTES:
        counters.rx_oversized += 1
        return []
    out = _decode(mav, data, counters)
    if mav.buf_len() > 0:  # a frame was cut short at the end of the datagram
        counters.rx_truncated += 1
    mav.buf = bytearray()
    mav.buf_index = 0
    mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
    return out


def parse_stream(mav: mavlink2.MAVLink, data: bytes, counters: RxCounters) -> list:
    """Decode every frame that ``data`` completes on a byte stream (TCP): a frame may span
    segments, so an unfinished one stays in ``mav``'s buffer for the next call (one codec
    per connection). Never raises."""
    return _decode(mav, data, counters)


def _decode(mav: mavlink2.MAVLink, data: bytes, counters: RxCounters) -> list:
    """The valid messages ``data`` completes in ``mav``'s parser; the rest counted."""
    sig_before = dict(mav.sig_rejected) if isinstance(mav, Codec) else None
    out = []
    try:
        msgs = mav.parse_buffer(data) or []
    except Exception:  # robust_parsing makes this rare; never let bytes kill a loop
        msgs = []
        counters.rx_bad_frames += 1
    for m in msgs:
        mid = m.get_msgId() if hasattr(m, "get_msgId") else None
        if isinstance(m, mavlink2.MAVLink_bad_data):
            reason = str(getattr(m, "reason", ""))
            if "prefix" in reason:
                counters.rx_garbage_bytes += len(m.data)
            elif "CRC" in reason:
                counters.rx_bad_crc += 1
            elif "signature" in reason:
                if sig_before is None:  # a plain pymavlink codec cannot say why
                    counters.rx_unsigned_rejected += 1
            else:
                counters.rx_bad_frames += 1
            continue
        if isinstance(m, mavlink2.MAVLink_unknown) or mid is None or mid < 0:
            counters.rx_unknown_msgid += 1
            continue
        counters.rx_packets += 1
        out.append(m)
    if sig_before is not None:
        sig = mav.sig_rejected  # type: ignore[attr-defined]
        counters.rx_unsigned_rejected += sig[SIG_UNSIGNED] - sig_before[SIG_UNSIGNED]
        counters.rx_bad_signature_rejected += sig[SIG_BAD_SIGNATURE] - sig_before[SIG_BAD_SIGNATURE]
        counters.rx_replay_rejected += sig[SIG_REPLAY] - sig_before[SIG_REPLAY]
    return out


def finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


__all__ = [n for n in dir() if n.isupper() or n in (
    "px4_custom_mode", "personality_of", "mode_name", "CallbackWriter", "Codec", "new_codec", "setup_signing",
    "load_key_file", "signing_key_from_flag", "command_until_ack", "RxCounters", "parse_datagram", "parse_datagram_selected", "frame_msgid", "send_frame", "decode_frame", "parse_stream", "finite", "integral")]
