"""Helpers shared by the SITL tests (imported as ``sitl_helpers``; pyproject's
``pythonpath`` puts tests/ on sys.path). Free ports: :mod:`uavbridge.mavlink.ports`."""

from __future__ import annotations

from uavbridge.scenario import Obstacle, Scenario


def open_scenario(**kw) -> Scenario:
    """An obstacle-free 600 m arena, start in the middle (nothing to hit in the legs)."""
    base = dict(name="test-open", arena_m=(600.0, 600.0), start_m=(300.0, 300.0), goal_m=(550.0, 550.0),
                start_heading_rad=0.0)
    base.update(kw)
    return Scenario(**base)


def wall_scenario() -> Scenario:
    """One circle 30 m north of the start (for collision and OBSTACLE_DISTANCE tests)."""
    return open_scenario(obstacles=(Obstacle("circle", (330.0, 300.0), 10.0),))


class RawClient:
    """A bare MAVLink endpoint on a loopback port for protocol tests: records every
    decoded message with its arrival time and sends through pymavlink's codec."""

    def __init__(self, sysid: int = 255, comp: int = 190, signing_key: bytes | None = None) -> None:
        from uavbridge.mavlink import protocol as P

        self.P = P
        self.msgs: list[tuple[float, object]] = []
        self.peer: tuple[str, int] | None = None
        self.transport = None
        self.rx = P.RxCounters()
        self.mav = P.new_codec(self._send, sysid, comp)
        if signing_key is not None:
            P.setup_signing(self.mav, signing_key)
        self._event = None

    @classmethod
    async def open(cls, port: int, **kw) -> "RawClient":
        import asyncio

        self = cls(**kw)
        self._event = asyncio.Event()
        client = self

        class _P(asyncio.DatagramProtocol):
            def datagram_received(self, data, addr):
                client.peer = addr
                now = asyncio.get_running_loop().time()
                for m in client.P.parse_datagram(client.mav, data, client.rx):
                    client.msgs.append((now, m))
                client._event.set()

        self.transport, _ = await asyncio.get_running_loop().create_datagram_endpoint(_P, local_addr=("127.0.0.1", port))
        return self

    def _send(self, buf: bytes) -> None:
        if self.peer is not None:
            self.transport.sendto(buf, self.peer)

    def close(self) -> None:
        self.transport.close()

    async def aclose(self) -> None:
        """Close and let the loop release the port."""
        import asyncio

        self.transport.close()
        await asyncio.sleep(0)
        await asyncio.sleep(0)

    def of_type(self, name: str, since: float = 0.0) -> list:
        return [m for t, m in self.msgs if m.get_type() == name and t >= since]

    async def wait(self, name: str, pred=lambda m: True, timeout_s: float = 5.0, since: float | None = None):
        import asyncio

        loop = asyncio.get_running_loop()
        start = loop.time() if since is None else since
        deadline = loop.time() + timeout_s
        seen = 0
        while True:
            cand = [m for t, m in self.msgs[seen:] if t >= start and m.get_type() == name and pred(m)]
            seen = len(self.msgs)
            if cand:
                return cand[0]
            left = deadline - loop.time()
            if left <= 0:
                raise AssertionError(f"no {name} within {timeout_s} s")
            self._event.clear()
            try:
                await asyncio.wait_for(self._event.wait(), left)
            except asyncio.TimeoutError:
                pass

    async def command(self, cmd: int, *params: float, target: int = 1, timeout_s: float = 5.0) -> int:
        import asyncio

        p = (list(params) + [0.0] * 7)[:7]
        since = asyncio.get_running_loop().time()
        self.mav.command_long_send(target, 1, cmd, 0, *p)
        ack = await self.wait("COMMAND_ACK", lambda m: m.command == cmd, timeout_s, since=since)
        return ack.result
