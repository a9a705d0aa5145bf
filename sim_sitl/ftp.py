"""MAVLink FTP (FILE_TRANSFER_PROTOCOL): this SITL has no file system, so every request is
answered at once with a NAK (error ``UnknownCommand``) instead of going unanswered. A
client that tries FTP first (MAVProxy fetches parameters as ``@PARAM/param.pck`` by FTP
before the PARAM protocol) then falls back immediately instead of waiting for its FTP
timeout. AUTOPILOT_VERSION does not announce MAV_PROTOCOL_CAPABILITY_FTP. Pure."""

from __future__ import annotations

import struct

OP_NAK = 129
#: MAVLink FTP error code: the server does not know the opcode
ERR_UNKNOWN_COMMAND = 7
_HEADER = struct.Struct("<HBBBBBBI")  # seq, session, opcode, size, req_opcode, burst_complete, padding, offset
PAYLOAD_LEN = 251


def nak(request: bytes | list[int]) -> list[int] | None:
    """The 251-byte payload answering FTP ``request`` (its payload), or None when the
    request is too short to carry a header."""
    data = bytes(request)
    if len(data) < _HEADER.size:
        return None
    seq, session, opcode, _size, _req, _burst, _pad, _offset = _HEADER.unpack_from(data)
    out = _HEADER.pack((seq + 1) & 0xFFFF, session, OP_NAK, 1, opcode, 0, 0, 0) + bytes([ERR_UNKNOWN_COMMAND])
    return list(out.ljust(PAYLOAD_LEN, b"\0"))
