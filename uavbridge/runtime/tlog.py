"""MAVLink telemetry logs (.tlog): what a ground station records, one file per vehicle.

The recorder listens on the SITL's GCS port (every vehicle sends its GCS stream there,
as to QGroundControl), splits the traffic by MAVLink system id, and writes each message
as QGC/MAVProxy do: an 8-byte big-endian timestamp (µs since the epoch) followed by the
raw message bytes. Every write is flushed, so a crash leaves a readable file; pymavlink's
``mavlogdump.py vehicle_1.tlog`` reads it.
"""

from __future__ import annotations

import asyncio
import logging
import struct
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

log = logging.getLogger(__name__)


class _Proto(asyncio.DatagramProtocol):
    def __init__(self, rec: "TlogRecorder") -> None:
        self.rec = rec

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        self.rec.on_datagram(data)


class TlogRecorder:
    """``async with TlogRecorder(dir, port) as rec:`` -> ``dir/vehicle_<sysid>.tlog``."""

    def __init__(self, directory: str | Path, port: int, host: str = "127.0.0.1"):
        self.dir = Path(directory)
        self.port = port
        self.host = host
        self.files: dict[int, object] = {}
        self.messages = 0
        self.bad = 0
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self._transport = None

    async def __aenter__(self) -> "TlogRecorder":
        self.dir.mkdir(parents=True, exist_ok=True)
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(lambda: _Proto(self), local_addr=(self.host, self.port))
        return self

    async def __aexit__(self, *exc) -> None:
        if self._transport is not None:
            self._transport.close()
        for f in self.files.values():
            f.close()
        self.files.clear()

    def paths(self) -> dict[int, Path]:
        return {i: self.dir / f"vehicle_{i}.tlog" for i in self.files}

    def on_datagram(self, data: bytes) -> None:
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # a garbage datagram is counted, never fatal
            self.bad += 1
            return
        stamp = struct.pack(">Q", time.time_ns() // 1000)
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad += 1
                continue
            sysid = m.get_srcSystem()
            f = self.files.get(sysid)
            if f is None:
                f = self.files[sysid] = open(self.dir / f"vehicle_{sysid}.tlog", "ab")
            f.write(stamp + bytes(m.get_msgbuf()))
            f.flush()
            self.messages += 1
