"""MAVLink FTP refusal (sim_sitl.ftp): every request gets a NAK at once."""

from __future__ import annotations

import struct

from sim_sitl import ftp

OPEN_FILE_RO = 4


def test_nak_answers_the_request():
    req = struct.pack("<HBBBBBBI", 41, 0, OPEN_FILE_RO, 16, 0, 0, 0, 0) + b"@PARAM/param.pck"
    out = ftp.nak(list(req.ljust(251, b"\0")))
    assert len(out) == ftp.PAYLOAD_LEN
    seq, session, opcode, size, req_opcode = struct.unpack_from("<HBBBB", bytes(out))
    assert (seq, session, opcode, size, req_opcode) == (42, 0, ftp.OP_NAK, 1, OPEN_FILE_RO)
    assert out[12] == ftp.ERR_UNKNOWN_COMMAND == 7  # MAVLink FTP: UnknownCommand


def test_seq_wraps_and_short_requests_are_dropped():
    req = struct.pack("<HBBBBBBI", 0xFFFF, 3, 1, 0, 0, 0, 0, 0)
    assert struct.unpack_from("<HB", bytes(ftp.nak(req))) == (0, 3)
    assert ftp.nak(b"\x01\x02") is None
