"""The flight's ground station on the GCS port (sysid 255): COMMAND_LONG to one vehicle,
retransmitted until its COMMAND_ACK, signed when the swarm is; the ``--chaos`` reboot and
the final landing of every vehicle still armed."""

from __future__ import annotations

import asyncio
import json
import math
import time
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink2

from sim_sitl.server import MAV_CMD_LOCKSTEP
from sim_sitl.vehicle import REBOOT_FORCE_MAGIC
from uavbridge.mavlink import protocol as P
from uavbridge.runtime.tlog import TlogRecorder

GCS_SYSID, GCS_COMPID = 255, 190  # the fly process's ground station (QGC/MAVProxy's sysid)
FINAL_LAND_TIMEOUT_S = 60.0


class GroundStation:
    """The fly process's ground station on the GCS port (sysid 255): COMMAND_LONG to one
    vehicle with retransmission until its COMMAND_ACK, signed when the swarm is."""

    def __init__(self, rec: TlogRecorder, signing_key: bytes | None, ports_file: Path):
        self.rec = rec
        self.ports_file = ports_file
        self._dest: tuple[str, int] | None = None
        self._mav = P.new_codec(self._write, GCS_SYSID, GCS_COMPID)
        if signing_key is not None:
            P.setup_signing(self._mav, signing_key, sign_outgoing=True, link_id=3)
        #: (sysid, command) -> (final result, first answer: IN_PROGRESS or the final one)
        self._acks: dict[tuple[int, int], tuple[asyncio.Future, asyncio.Future]] = {}
        self._locks: dict[tuple[int, int], asyncio.Lock] = {}
        rec.on_message.append(self._on_message)
        # all this station reads (the recorder's HEARTBEAT bookkeeping, our COMMAND_ACKs)
        rec.decoded_ids = frozenset({mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_COMMAND_ACK})

    def _write(self, buf: bytes) -> None:
        if self._dest is not None:
            self.rec.send(bytes(buf), self._dest)

    def _on_message(self, m, addr) -> None:
        if m.get_type() != "COMMAND_ACK":
            return
        futs = self._acks.get((m.get_srcSystem(), m.command))
        if futs is None:
            return
        final, first = futs
        if not first.done():
            first.set_result(None)  # answered: no more retransmissions (also after IN_PROGRESS)
        if not final.done() and m.result != mavlink2.MAV_RESULT_IN_PROGRESS:
            final.set_result(int(m.result))

    def address(self, sysid: int) -> tuple[str, int] | None:
        """The vehicle's GCS socket (from its heartbeats, else the SITL's ports file)."""
        a = self.rec.addr_of.get(sysid)
        if a is not None:
            return a
        try:
            for v in json.loads(self.ports_file.read_text())["vehicles"]:
                if v["sysid"] == sysid and v.get("gcs_local_port"):
                    return ("127.0.0.1", int(v["gcs_local_port"]))
        except (OSError, ValueError, KeyError, TypeError):
            pass
        return None

    async def command(self, sysid: int, command: int, params: tuple[float, ...] = (), timeout_s: float = 5.0,
                      retry_s: float = 0.5, final_timeout_s: float | None = None) -> int:
        """MAV_RESULT of ``command`` to vehicle ``sysid``; TimeoutError without an ACK
        within ``timeout_s``. A long-running command (COMMAND_ACK IN_PROGRESS first, as
        MAVLink specifies) is no longer retransmitted then; its final ACK is awaited for
        ``final_timeout_s`` more (None: as long as it takes; the caller may cancel)."""
        dest = self.address(sysid)
        if dest is None:
            raise TimeoutError(f"vehicle {sysid} was never heard on the GCS port")
        p = (list(params) + [0.0] * 7)[:7]
        key = (sysid, command)
        async with self._locks.setdefault(key, asyncio.Lock()):  # one at a time: the ACK names no request
            return await self._command(dest, key, p, timeout_s, retry_s, final_timeout_s)

    async def _command(self, dest: tuple[str, int], key: tuple[int, int], p: list[float], timeout_s: float,
                       retry_s: float, final_timeout_s: float | None) -> int:
        sysid, command = key
        loop = asyncio.get_running_loop()
        futs = (loop.create_future(), loop.create_future())
        self._acks[key] = futs

        def send(confirmation: int) -> None:
            self._dest = dest
            self._mav.command_long_send(sysid, 1, command, confirmation, *p)

        try:
            await P.command_until_ack(
                send, futs[1], timeout_s, retry_s,
                lambda: TimeoutError(f"no COMMAND_ACK from vehicle {sysid} for command {command} in {timeout_s} s"))
            async with asyncio.timeout(final_timeout_s):
                return await futs[0]
        except TimeoutError:
            if futs[1].done() and not futs[0].done():
                raise TimeoutError(f"no final COMMAND_ACK from vehicle {sysid} for command {command} "
                                   f"in {final_timeout_s} s") from None
            raise
        finally:
            if self._acks.get(key) is futs:
                del self._acks[key]

    async def reboot(self, sysid: int) -> str:
        res = await self.command(sysid, mavlink2.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN,
                                 (1.0, 0.0, 0.0, 0.0, 0.0, REBOOT_FORCE_MAGIC, 0.0))
        name = _result_name(res)
        if res != mavlink2.MAV_RESULT_ACCEPTED:
            raise RuntimeError(f"reboot refused: {name}")
        return f"forced reboot of vehicle {sysid}: {name}"

    async def lockstep_detach(self, sysid: int) -> str:
        """Tell the SITL (lockstep) that vehicle ``sysid``'s agent is gone: the world no
        longer waits for its answers (:data:`sim_sitl.server.MAV_CMD_LOCKSTEP`, param1 0)."""
        res = await self.command(sysid, MAV_CMD_LOCKSTEP, (0.0,), timeout_s=2.0)
        return _result_name(res)

    async def lockstep_expect(self, sysid: int) -> str:
        """Tell the SITL (lockstep) an agent is starting for vehicle ``sysid``: the world
        waits for its first answer (param1 1)."""
        res = await self.command(sysid, MAV_CMD_LOCKSTEP, (1.0,), timeout_s=2.0)
        return _result_name(res)

    async def lockstep_silence(self, sysid: int, first_step: int, n_steps: int) -> str:
        """Tell the SITL (lockstep) to silence vehicle ``sysid``'s API link for ``n_steps``
        steps from step ``first_step`` (param1 2): a link outage on the vehicle clock."""
        res = await self.command(sysid, MAV_CMD_LOCKSTEP, (2.0, float(first_step), float(n_steps)), timeout_s=2.0)
        return _result_name(res)

    async def lockstep_hold(self, sysid: int, step: int) -> str:
        """Have the SITL (lockstep) hold the world at step ``step``, before that step's
        telemetry goes out (param1 3); returns once it holds there (MAV_RESULT_ACCEPTED)
        or will not (FAILED: too late, or the world runs free). Sent to vehicle ``sysid``'s
        GCS port; the hold is the whole world's. End it with :meth:`lockstep_resume`."""
        res = await self.command(sysid, MAV_CMD_LOCKSTEP, (3.0, float(step)), timeout_s=2.0)
        return _result_name(res)

    async def lockstep_resume(self, sysid: int, step: int, timeout_s: float = 2.0) -> str:
        """End (or cancel) the SITL's hold at step ``step`` (param1 4)."""
        res = await self.command(sysid, MAV_CMD_LOCKSTEP, (4.0, float(step)), timeout_s=timeout_s)
        return _result_name(res)

    async def land_armed(self, sysids: list[int], timeout_s: float = FINAL_LAND_TIMEOUT_S) -> dict[str, str]:
        """MAV_CMD_NAV_LAND to each vehicle of ``sysids`` still armed, then wait for every
        one to disarm; returns {sysid: "landed"|"not_landed"|"refused:..."|"no_ack"}."""
        out: dict[str, str] = {}
        if any(self.rec.armed.get(i) for i in sysids):
            await asyncio.sleep(0.3)  # a disarm an agent just commanded is heard before we judge
        armed = [i for i in sysids if self.rec.armed.get(i)]
        for i in armed:
            try:
                res = await self.command(i, mavlink2.MAV_CMD_NAV_LAND,
                                         (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan))
                out[str(i)] = "landing" if res == mavlink2.MAV_RESULT_ACCEPTED else f"refused:{_result_name(res)}"
            except TimeoutError:
                out[str(i)] = "no_ack"
        deadline = time.monotonic() + timeout_s
        while any(self.rec.armed.get(i) for i in armed) and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        for i in armed:
            if out[str(i)] == "landing":
                out[str(i)] = "not_landed" if self.rec.armed.get(i) else "landed"
        return out


def _result_name(res: int) -> str:
    e = mavlink2.enums["MAV_RESULT"]
    return e[res].name if res in e else str(res)
