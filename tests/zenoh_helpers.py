"""Shared pieces of the Zenoh fault tests (hostile input, TLS/mTLS, access control):
loopback ports, a receiving bus with a follower agent behind it, a second session that
plays the network (sender and attacker), certificates and a ``uavbridge router`` process."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from deploy.zenoh import make_certs
from uavbridge.config import Config
from uavbridge.mavlink.ports import free_tcp_port
from uavbridge.runtime.agents import Agent, AgentConfig, Mission
from uavbridge.runtime.bus import Bus, BusConfig, state_key
from uavbridge.runtime.wire import StateSample
from uavbridge.scenario import builtin

from fakes import FakeLink


def swarm_name(nodeid: str) -> str:
    return f"z{abs(hash(nodeid)) % 10**8}"


async def until(pred, timeout_s: float = 5.0, what: str = "condition") -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not pred():
        if loop.time() > deadline:
            raise AssertionError(f"{what} not reached in {timeout_s} s")
        await asyncio.sleep(0.01)


async def publish_until(put, heard, timeout_s: float = 10.0, period_s: float = 0.05,
                        what: str = "the state") -> int:
    """Call ``put(k)`` for k = 1, 2, ... every ``period_s`` until ``heard()``, as an agent
    keeps publishing its state; the number of puts. Routes take a moment to form, and
    Zenoh's default put congestion control (drop) may discard a sample at the sender while
    its queue is full, so "it gets through" means one of the next samples, soon. Fails if
    none is heard within ``timeout_s``."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    k = 0
    while not heard():
        if loop.time() > deadline:
            raise AssertionError(f"{what} never arrived ({k} samples sent in {timeout_s} s)")
        k += 1
        put(k)
        await asyncio.sleep(period_s)
    return k


async def quiet(duration_s: float) -> None:
    """Let whatever is in flight arrive (negative tests: assert nothing did)."""
    await asyncio.sleep(duration_s)


def state(uid: int, seq: int, stamp_ms: int, **kw) -> StateSample:
    base = dict(sender_id=uid, seq=seq, stamp_ms=stamp_ms, sent_us=time.time_ns() // 1000,
                pos_ned_m=(10.0 + seq, -4.0), vel_ned_m_s=(1.5, 0.5), heading_rad=0.3, speed_m_s=1.58)
    base.update(kw)
    return StateSample(**base)


@dataclass
class Receiver:
    """A bus with a follower agent listening on it, as in a flight; ``heard`` records
    every sample the bus hands to a listener."""

    bus: Bus
    agent: Agent
    heard: list[StateSample] = field(default_factory=list)
    loop_errors: list[dict] = field(default_factory=list)

    def drops_total(self) -> int:
        return sum(self.bus.drops.values()) + sum(self.agent.drops.values())


@contextlib.asynccontextmanager
async def receiver(swarm: str, uav_id: int = 1, port: int | None = None):
    """``Receiver`` whose bus listens on ``tcp/127.0.0.1:port``."""
    cfg = Config()
    mission = Mission.from_scenario(builtin("open"), cfg)
    port = port or free_tcp_port()
    loop = asyncio.get_running_loop()
    async with Bus(BusConfig(swarm=swarm, listen=(f"tcp/127.0.0.1:{port}",))) as bus:
        agent = Agent(AgentConfig(uav_id, mission, cfg), FakeLink(), bus)  # never flown: the link is idle
        r = Receiver(bus, agent)
        old = loop.get_exception_handler()
        loop.set_exception_handler(lambda _loop, ctx: r.loop_errors.append(ctx))
        bus.add_state_listener(agent.on_sample)
        bus.add_state_listener(lambda s, ns: r.heard.append(s))
        try:
            yield r
        finally:
            loop.set_exception_handler(old)


def raw_session(connect_port: int) -> zenoh.Session:
    """A plain Zenoh peer connected to the receiver: it can put anything on any key."""
    conf = {"mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            "listen": {"endpoints": []}, "connect": {"endpoints": [f"tcp/127.0.0.1:{connect_port}"]}}
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def raw_put(session: zenoh.Session, key: str, payload: bytes) -> None:
    session.put(key, payload)


def vehicle_key(swarm: str, uid: int | str) -> str:
    return state_key(swarm, uid)


# ------------------------------------------------------------------------ certificates
def make_deployment(out_dir: Path, n_uav: int, port: int) -> dict[str, Path]:
    """Certificates + router.json5 + agent.json5 (``{id}`` in the cert names) in out_dir."""
    paths = make_certs.make_certs(out_dir, n_uav)
    rp, ap = make_certs.write_configs(out_dir, paths, port, n_uav)
    return {**paths, "router_conf": rp, "agent_conf": ap}


def client_conf_text(dep: dict[str, Path], identity: str) -> str:
    return dep["agent_conf"].read_text().replace("{id}", identity)


@contextlib.contextmanager
def router_process(conf: Path, log_path: Path, port: int, timeout_s: float = 20.0, cwd: Path | None = None,
                   extra: tuple[str, ...] = ()):
    """``uavbridge router --zenoh-config conf`` as a child; waits until it says it listens
    (on ``port``)."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log_path, "ab") as logf:
        proc = subprocess.Popen([sys.executable, "-m", "uavbridge", "router", "--zenoh-config", str(conf), *extra],
                                stdout=logf, stderr=logf, stdin=subprocess.DEVNULL, env=env, cwd=cwd)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                raise AssertionError(f"router exited {proc.returncode}: {log_path.read_text()[-2000:]}")
            if "listening on" in log_path.read_text():  # the session is open, its links logged
                break
            if time.monotonic() > deadline:
                raise AssertionError("router did not listen")
            time.sleep(0.05)
        yield proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def make_client_cert(dep: dict[str, Path], cn: str, stem: str, ca: tuple[Path, Path] | None = None) -> tuple[Path, Path]:
    """An extra client certificate ``stem.pem``/``stem.key`` next to the deployment's, signed
    by the deployment's CA (or by ``ca`` = (cert, key) files of another one)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    ca_pem, ca_key = ca or (dep["ca"], dep["ca_key"])
    cert, key = make_certs.make_leaf(x509.load_pem_x509_certificate(ca_pem.read_bytes()),
                                     serialization.load_pem_private_key(ca_key.read_bytes(), None), cn)
    out = dep["ca"].parent
    (out / f"{stem}.pem").write_bytes(make_certs._pem(cert))
    (out / f"{stem}.key").write_bytes(make_certs._key_pem(key))
    return out / f"{stem}.pem", out / f"{stem}.key"


def client_conf(dep: dict[str, Path], path: Path, *, cert: Path | None, key: Path | None,
                root: Path | None = None, mode: str = "client") -> Path:
    """A client configuration like the deployment's agent.json5 with another certificate
    (None: none at all, mTLS off on this side) or root CA; ``mode="peer"`` keeps retrying
    in the background instead of failing to open (to show it can neither read nor write)."""
    conf = json.loads(dep["agent_conf"].read_text())
    tls = conf["transport"]["link"]["tls"]
    if root is not None:
        tls["root_ca_certificate"] = str(root)
    if cert is None:
        tls.pop("connect_certificate")
        tls.pop("connect_private_key")
        tls["enable_mtls"] = False
    else:
        tls["connect_certificate"], tls["connect_private_key"] = str(cert), str(key)
    conf["mode"] = mode
    if mode == "peer":
        conf["listen"] = {"endpoints": []}
        conf["connect"].update({"exit_on_failure": False, "timeout_ms": 0})
    path.write_text(json.dumps(conf))
    return path
