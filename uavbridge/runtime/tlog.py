"""Crash-safe flight logs: MAVLink telemetry logs (.tlog) and JSON-lines agent logs.

A .tlog is what QGroundControl and MAVProxy write: per message an 8-byte big-endian
timestamp (µs since the epoch) followed by the raw message bytes; pymavlink's
``mavlogdump.py vehicle_1.tlog`` reads it. A UDP datagram may carry several MAVLink
frames (the SITL packs a step's burst), so each datagram is split into its frames first.

Crash safety: every record (one tlog message, one JSON line) is written by ONE ``os.write``
on a file opened with ``O_APPEND`` (the records of one clean datagram's frames together, in
one call): no user-space buffer to lose, and a process killed with SIGKILL leaves only
complete records behind (the kernel has the bytes as soon as the call returns; a restarted
agent appends to the same files).

* :class:`TlogWriter` — one .tlog; ``write_datagram(raw)`` (the link tap: both directions).
* :class:`JsonlWriter` — ``agent_<i>.jsonl``: one JSON object per line.
* :class:`TlogRecorder` — listens on the SITL's GCS port (every vehicle sends its GCS
  stream there, as to QGroundControl) and writes ``gcs.tlog``; it is also the ground
  station's socket (``send``), so what the GCS sends is in the same log.
* :func:`read_jsonl` — the complete records of a JSON-lines file (a torn last line of a
  file written by something else is skipped and counted, never an exception).
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import os
import struct
import time
from pathlib import Path
from typing import Any, Callable

from pymavlink.dialects.v20 import common as mavlink2

from uavbridge.mavlink import protocol as P

log = logging.getLogger(__name__)


def _now_us() -> int:
    return time.time_ns() // 1000


class _AppendFile:
    """An ``O_APPEND`` file written with one ``os.write`` per record."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self.records = 0
        self.errors = 0

    def _write(self, record: bytes, records: int = 1) -> None:
        if self._fd is None:
            return
        try:
            os.write(self._fd, record)
            self.records += records
        except OSError as exc:  # a full disk must not stop a flight
            self.errors += 1
            if self.errors == 1:
                log.error("%s: %s (further write errors counted)", self.path, exc.strerror or exc)

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class TlogWriter(_AppendFile):
    """One .tlog. ``write_datagram(raw)`` splits a datagram into its MAVLink frames and
    writes each as a tlog record; undecodable bytes are counted in ``bad``."""

    def __init__(self, path: str | Path):
        super().__init__(path)
        self._mav = P.new_codec(lambda _b: None, 0, 0)  # decode only (no key: signed frames pass as is)
        self._rx = P.RxCounters()
        self.bad = 0  # datagrams with undecodable bytes

    @staticmethod
    def _dropped(r: P.RxCounters) -> int:
        return (r.rx_bad_crc + r.rx_bad_frames + r.rx_truncated + r.rx_oversized + r.rx_unknown_msgid
                + r.rx_garbage_bytes + r.rx_unsigned_rejected)

    def write_datagram(self, raw: bytes, stamp_us: int | None = None) -> list:
        """Write every frame of ``raw``; returns the decoded messages."""
        before = self._dropped(self._rx)
        msgs = P.parse_datagram(self._mav, bytes(raw), self._rx)
        if self._dropped(self._rx) != before:
            self.bad += 1  # a datagram with bytes that are no MAVLink frame: counted, not written
        stamp = struct.pack(">Q", _now_us() if stamp_us is None else stamp_us)
        for m in msgs:
            self._write(stamp + bytes(m.get_msgbuf()))
        return msgs

    def tap(self, raw: bytes, outbound: bool) -> None:
        """``MavlinkLink.open(..., tap=writer.tap)``: both directions into one log. A
        datagram of clean frames is split by their headers, not decoded (the link
        decodes it); anything else goes through :meth:`write_datagram`."""
        frames = P.split_clean_frames(raw)
        if frames is None:
            self.write_datagram(raw)
        else:
            self.write_frames(frames)

    def write_frames(self, frames: list[bytes]) -> None:
        """Write the frames of one clean datagram (:func:`~uavbridge.mavlink.protocol.split_clean_frames`),
        their records (one time stamp) in one ``os.write``."""
        self._rx.rx_datagrams += 1
        self._rx.rx_packets += len(frames)
        if frames:
            stamp = struct.pack(">Q", _now_us())
            self._write(stamp + stamp.join(frames), len(frames))


def _json_default(x: Any):
    if hasattr(x, "tolist"):
        return x.tolist()
    return str(x)


def _clean(x: Any) -> Any:
    """JSON has no NaN/inf: None instead."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


#: what ``json.dumps(obj, default=_json_default, separators=(",", ":"), allow_nan=False)``
#: builds on every call (one row per agent and step), built once
_ROW_ENCODER = json.JSONEncoder(default=_json_default, separators=(",", ":"), allow_nan=False)


class JsonlWriter(_AppendFile):
    """One JSON object per line (``write(obj)``), each line one ``os.write``."""

    def write(self, obj: dict) -> None:
        try:  # a row without NaN/inf (nearly every one) is written as it is: _clean would not change it
            line = _ROW_ENCODER.encode(obj)
        except ValueError:
            line = json.dumps(_clean(obj), default=_json_default, separators=(",", ":"))
        self._write((line + "\n").encode())


def attach_agent_log(agent, writer: JsonlWriter) -> None:
    """Per-step rows and lifecycle events of an :class:`~uavbridge.runtime.agents.Agent`
    into ``writer``: ``{"type": "step", ...row}`` and ``{"type": "event", "uav_id",
    "stamp_ms", "wall_us", "event", "detail"}``."""
    uav = agent.ac.uav_id

    def on_step(row: dict) -> None:
        writer.write({"type": "step", **row})

    def on_event(event: str, detail: str) -> None:
        writer.write({"type": "event", "uav_id": uav, "stamp_ms": int(getattr(agent, "now_ms", 0)),
                      "wall_us": _now_us(), "event": event, "detail": detail})

    agent.step_listeners.append(on_step)
    agent.event_listeners.append(on_event)
    writer.write({"type": "start", "uav_id": uav, "role": agent.role, "wall_us": _now_us(), "pid": os.getpid()})


def read_jsonl(path: str | Path) -> tuple[list[dict], int]:
    """(records, number of unreadable lines) of a JSON-lines file; missing file: ([], 0)."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return [], 0
    out, bad = [], 0
    for line in data.splitlines():
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except ValueError:
            bad += 1
            continue
        if isinstance(rec, dict):
            out.append(rec)
        else:
            bad += 1
    return out, bad


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, rec: "TlogRecorder") -> None:
        self.rec = rec

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        self.rec.on_datagram(data, addr)


class TlogRecorder:
    """``async with TlogRecorder(dir, port) as rec:`` -> ``dir/gcs.tlog`` (the GCS stream of
    every vehicle, and what this ground station sends through :meth:`send`).

    ``on_message(msg, addr)`` listeners see every decoded inbound message (the fly
    process's ground-station commander waits for COMMAND_ACKs there; it sets
    ``decoded_ids`` to what it needs, so the rest of the stream is written, not decoded);
    ``armed`` and ``seen`` track each system id's last HEARTBEAT."""

    def __init__(self, directory: str | Path, port: int, host: str = "127.0.0.1", name: str = "gcs.tlog"):
        self.dir = Path(directory)
        self.port = port
        self.host = host
        self.path = self.dir / name
        self.writer: TlogWriter | None = None
        self.messages = 0
        self.armed: dict[int, bool] = {}
        self.addr_of: dict[int, tuple[str, int]] = {}  # sysid -> the GCS socket it sends from
        self.on_message: list[Callable[[Any, tuple], None]] = []
        #: message ids decoded for ``armed``/``addr_of`` and the listeners (None: every
        #: message); the others of a clean datagram are only written (and counted)
        self.decoded_ids: frozenset[int] | None = None
        self._mav = P.new_codec(lambda _b: None, 0, 0)
        self._transport: asyncio.DatagramTransport | None = None

    async def __aenter__(self) -> "TlogRecorder":
        self.dir.mkdir(parents=True, exist_ok=True)
        self.writer = TlogWriter(self.path)
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), local_addr=(self.host, self.port))
        return self

    async def __aexit__(self, *exc) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self.writer is not None:
            self.writer.close()

    @property
    def bad(self) -> int:
        return self.writer.bad if self.writer is not None else 0

    def send(self, raw: bytes, addr: tuple[str, int]) -> None:
        """Send one datagram from the GCS port (logged in gcs.tlog)."""
        if self._transport is None:
            return
        self._transport.sendto(raw, addr)
        if self.writer is not None:
            self.writer.write_datagram(raw)

    def on_datagram(self, data: bytes, addr=None) -> None:
        if self.writer is None:
            return
        frames = P.split_clean_frames(data) if self.decoded_ids is not None else None
        if frames is None:
            msgs = self.writer.write_datagram(data)
            self.messages += len(msgs)
        else:
            self.writer.write_frames(frames)
            self.messages += len(frames)
            want = self.decoded_ids
            msgs = [self._mav.decode(bytearray(f)) for f in frames if P.frame_msgid(f) in want]
        for m in msgs:
            sysid = m.get_srcSystem()
            if m.get_type() == "HEARTBEAT" and m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID:
                self.armed[sysid] = bool(m.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                if addr is not None:
                    self.addr_of[sysid] = tuple(addr[:2])
            for fn in list(self.on_message):
                try:
                    fn(m, addr)
                except Exception:  # a listener bug must not stop the recording
                    log.exception("gcs message listener failed")
