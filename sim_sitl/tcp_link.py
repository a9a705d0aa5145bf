"""A vehicle's MAVLink TCP server (ArduPilot SITL's SERIAL0: ``tcp:127.0.0.1:5760+10k``).

Every accepted client is one more transport of the vehicle's GCS channel (a
:class:`sim_sitl.server.VehicleLink` of kind ``gcs``): it gets everything that link sends
(heartbeats, the GCS stream, replies), and what it sends is handled as if it came in on
that link. Several clients at once are fine. A frame may span TCP segments: each
connection has its own parser (:func:`uavbridge.mavlink.protocol.parse_stream`). A client
that does not read (its send buffer beyond :data:`MAX_BUFFERED_BYTES`) is dropped rather
than let the SITL's memory grow.
"""

from __future__ import annotations

import asyncio
import logging
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink2

from uavbridge.mavlink import protocol as P

if TYPE_CHECKING:
    from sim_sitl.server import VehicleLink

log = logging.getLogger(__name__)

#: a client whose unsent bytes exceed this is disconnected (it stopped reading)
MAX_BUFFERED_BYTES = 1 << 20


class _Client(asyncio.Protocol):
    def __init__(self, server: "TcpServer") -> None:
        self.server = server
        self.transport: asyncio.Transport | None = None
        link = server.link
        self.mav = P.new_codec(lambda _b: None, link.vehicle.sysid, 1)  # parse only: replies go through the link
        key = link.server.cfg.signing_key
        if key is not None:
            P.setup_signing(self.mav, key, allow_unsigned=lambda mid: mid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
                            link_id=3)

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport
        self.server.clients.add(self)
        self.server.accepted += 1
        log.info("vehicle %d: TCP client %s connected", self.server.link.vehicle.sysid,
                 transport.get_extra_info("peername"))

    def connection_lost(self, exc) -> None:
        self.server.clients.discard(self)

    def data_received(self, data: bytes) -> None:
        link = self.server.link
        link.deliver(P.parse_stream(self.mav, data, link.rx))

    def write(self, data: bytes) -> None:
        t = self.transport
        if t is None or t.is_closing():
            return
        if t.get_write_buffer_size() > MAX_BUFFERED_BYTES:
            log.warning("vehicle %d: TCP client not reading: disconnected", self.server.link.vehicle.sysid)
            self.server.dropped += 1
            t.abort()
            return
        t.write(data)


class TcpServer:
    """The TCP MAVLink server of one vehicle, feeding and fed by its GCS ``link``."""

    def __init__(self, link: "VehicleLink") -> None:
        self.link = link
        self.clients: set[_Client] = set()
        self.accepted = 0
        self.dropped = 0
        self._server: asyncio.base_events.Server | None = None

    async def start(self, host: str, port: int) -> None:
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(lambda: _Client(self), host, port, reuse_address=True)
        self.link.peers.append(self)

    @property
    def port(self) -> int:
        assert self._server is not None
        return self._server.sockets[0].getsockname()[1]

    def write(self, data: bytes) -> None:
        """To every connected client (the link's fan-out)."""
        for c in list(self.clients):
            c.write(data)

    def close(self) -> None:
        if self.link.peers and self in self.link.peers:
            self.link.peers.remove(self)
        if self._server is not None:
            self._server.close()
            self._server = None
        for c in list(self.clients):
            if c.transport is not None:
                c.transport.abort()
        self.clients.clear()
