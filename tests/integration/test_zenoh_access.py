"""Zenoh TLS/mTLS + access control (issue 7, deliverable 3), on loopback through a real
``uavbridge router`` process with the configuration ``deploy/zenoh/make_certs.py`` writes
(certificates made here): an agent with its CA-signed certificate publishes and reads the
swarm; a session without one, with another CA's, or with an unknown name can neither
publish nor read; an agent may publish only its own state key and hold only its own
liveliness token; the monitor only reads."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from uavbridge.runtime.bus import Bus, BusConfig, BusError, alive_key, state_key
from uavbridge.runtime.wire import encode

from zenoh_helpers import (client_conf, make_client_cert, make_deployment, publish_until, quiet, router_process, state,
                           swarm_name, until)
from uavbridge.mavlink.ports import free_tcp_port
from deploy.zenoh import make_certs

N_UAV = 4
QUIET_S = 1.5  # how long a negative test waits for what must not arrive


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    d = tmp_path_factory.mktemp("zenoh-deploy")
    port = free_tcp_port()
    dep = make_deployment(d, N_UAV, port)
    with router_process(dep["router_conf"], d / "router.log", port) as proc:
        yield {**dep, "port": port, "log": d / "router.log", "dir": d, "proc": proc}


@pytest.fixture
def swarm(request):
    return swarm_name(request.node.nodeid)


def agent_bus(dep, swarm: str, identity: str) -> Bus:
    return Bus(BusConfig(swarm=swarm, zenoh_config_file=str(dep["agent_conf"]), identity=identity))


class Recorder:
    def __init__(self, bus: Bus):
        self.bus = bus
        self.samples = []
        bus.add_state_listener(lambda s, ns: self.samples.append(s))

    def senders(self) -> set[int]:
        return {s.sender_id for s in self.samples}


async def publish_vehicle_until(pub, heard, timeout_s: float = 10.0) -> None:
    """Publish the vehicle's state every 50 ms until ``heard()`` (routes take a moment)."""
    await publish_until(lambda k: pub.put(state(pub.uav_id, pub.next_seq(), 100 * k)), heard, timeout_s,
                        what=f"uav {pub.uav_id}'s state")


async def test_authenticated_agents_publish_and_read_the_swarm(deployment, swarm):
    async with agent_bus(deployment, swarm, "2") as b2, agent_bus(deployment, swarm, "3") as b3, \
            agent_bus(deployment, swarm, "monitor") as mon:
        r2, r3, rm = Recorder(b2), Recorder(b3), Recorder(mon)
        p2, p3 = b2.declare_vehicle(2), b3.declare_vehicle(3)
        await until(lambda: {2, 3} <= mon.present and 3 in b2.present and 2 in b3.present, timeout_s=10,
                    what="liveliness through the router")
        await publish_vehicle_until(p2, lambda: 2 in r3.senders() and 2 in rm.senders())
        await publish_vehicle_until(p3, lambda: 3 in r2.senders() and 3 in rm.senders())
        assert not (b2.drops or b3.drops or mon.drops)
        p3.close()  # uav 3 leaves: the others see it go
        await until(lambda: 3 not in mon.present and 3 not in b2.present, timeout_s=10)
        p2.close()
    log = deployment["log"].read_text()
    assert "certificate uav-2" in log and "certificate monitor" in log  # the router logs who connected


async def test_an_agent_may_put_only_its_own_key(deployment, swarm):
    async with agent_bus(deployment, swarm, "2") as b2, agent_bus(deployment, swarm, "3") as b3, \
            agent_bus(deployment, swarm, "monitor") as mon:
        r3, rm = Recorder(b3), Recorder(mon)
        # uav 2 (authenticated) impersonates uav 3 on uav 3's key, with uav 3's token
        fake_token = b2.session.liveliness().declare_token(alive_key(swarm, 3))
        spoof = b2.session.declare_publisher(state_key(swarm, 3))
        for k in range(1, 6):
            spoof.put(encode(state(3, k, 100 * k)))
        p2 = b2.declare_vehicle(2)
        await publish_vehicle_until(p2, lambda: 2 in rm.senders() and 2 in r3.senders())  # its own: allowed
        for k in range(6, 20):
            spoof.put(encode(state(3, k, 100 * k)))
        # the monitor publishes too (read-only)
        mon.session.put(state_key(swarm, 1), encode(state(1, 1, 100)))
        await quiet(QUIET_S)
        assert r3.senders() == {2}  # nothing of the impersonation (or the monitor's put) arrived
        # the monitor's own put reaches its own subscriber: local, never routed (not an ACL matter)
        assert rm.senders() == {1, 2} and [s.sender_id for s in rm.samples].count(1) == 1
        assert 3 not in mon.present and 3 not in b3.present  # nor the stolen token
        assert not mon.drops and not b3.drops  # denied by the router, not dropped here
        # and the real uav 3 still may
        p3 = b3.declare_vehicle(3)
        await publish_vehicle_until(p3, lambda: 3 in rm.senders())
        for ent in (spoof, fake_token):
            ent.undeclare()
        p3.close()
        p2.close()


@contextlib.asynccontextmanager
async def intruder(dep, swarm: str, kind: str, mode: str):
    d = dep["dir"]
    if kind == "no-certificate":
        cert = key = root = None
    elif kind == "other-ca":  # a whole other PKI: trusts its own CA, presents its own cert
        other = make_certs.make_certs(d / "other-ca", 1)
        cert, key, root = other["client-1"], other["client-1_key"], other["ca"]
    elif kind == "foreign-certificate":  # trusts the router, presents a cert of another CA
        other = make_certs.make_certs(d / "other-ca-2", 1)
        cert, key = make_client_cert(dep, "uav-1", "foreign-uav-1", ca=(other["ca"], other["ca_key"]))
        root = None
    elif kind == "unknown-name":  # this CA, a name the ACL does not know
        cert, key = make_client_cert(dep, "intruder", "intruder")
        root = None
    else:
        raise ValueError(kind)
    conf = client_conf(dep, d / f"intruder-{kind}-{mode}.json5", cert=cert, key=key, root=root, mode=mode)
    async with Bus(BusConfig(swarm=swarm, zenoh_config_file=str(conf))) as b:
        yield b


@pytest.mark.parametrize("kind", ["no-certificate", "other-ca", "foreign-certificate"])
async def test_without_a_valid_certificate_a_client_cannot_connect(deployment, swarm, kind):
    with pytest.raises(BusError) as ei:
        async with intruder(deployment, swarm, kind, "client"):
            pass
    assert "\n" not in str(ei.value) and "cannot open" in str(ei.value)


@pytest.mark.parametrize("kind", ["no-certificate", "other-ca", "foreign-certificate", "unknown-name"])
async def test_an_unauthorised_session_can_neither_read_nor_publish(deployment, swarm, kind):
    """The intruder's session stays open (peer mode retries the router in the background;
    unknown-name even connects): nothing it publishes arrives, nothing published arrives at it."""
    mode = "client" if kind == "unknown-name" else "peer"
    async with agent_bus(deployment, swarm, "2") as b2, agent_bus(deployment, swarm, "monitor") as mon, \
            intruder(deployment, swarm, kind, mode) as bad:
        rm, rbad = Recorder(mon), Recorder(bad)
        bad_pub = bad.declare_vehicle(4)  # a valid uav id with a token
        p2 = b2.declare_vehicle(2)
        await publish_vehicle_until(p2, lambda: 2 in rm.senders())
        for k in range(1, 30):
            bad_pub.put(state(4, k, 100 * k))
            bad.session.put(state_key(swarm, 2), encode(state(2, 1000 + k, 100 * k)))
        await publish_vehicle_until(p2, lambda: len([s for s in rm.samples if s.sender_id == 2]) > 5)
        await quiet(QUIET_S)
        assert rm.senders() == {2} and all(s.seq < 1000 for s in rm.samples)  # nothing of the intruder's
        assert 4 not in mon.present and 4 not in b2.present
        # and it heard nothing of the swarm (only its own puts, delivered locally)
        assert not [s for s in rbad.samples if s.sender_id == 2 and s.seq < 1000] and 2 not in bad.present
        if kind == "unknown-name":
            assert "certificate intruder" in deployment["log"].read_text()  # it did connect
        bad_pub.close()
        p2.close()


async def test_shipped_configs_work_as_documented(tmp_path, swarm):
    """deploy/zenoh/router.json5 + agent.json5 as the README runs them: certificates from
    make_certs.py's command line in certs/ under the working directory."""
    shipped = Path(make_certs.__file__).parent
    p = subprocess.run([sys.executable, str(shipped / "make_certs.py"), "--out", str(tmp_path / "certs"), "--uavs", "6"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    # the shipped ACL is make_certs.py's for 6 UAVs
    conf = zenoh.Config.from_json5((shipped / "router.json5").read_text())
    acl = json.loads(conf.get_json("access_control"))
    rules, subjects, policies = make_certs._acl_rules(6)
    want = zenoh.Config.from_json5(json.dumps({"access_control": {"enabled": True, "default_permission": "deny",
                                                                  "rules": rules, "subjects": subjects,
                                                                  "policies": policies}}))
    assert acl == json.loads(want.get_json("access_control"))  # both as Zenoh reads them
    assert acl["enabled"] and acl["default_permission"] == "deny"
    port = free_tcp_port()
    agent = tmp_path / "agent.json5"
    text = (shipped / "agent.json5").read_text()
    assert "tls/localhost:7447" in text
    agent.write_text(text.replace("tls/localhost:7447", f"tls/localhost:{port}"))
    with router_process(shipped / "router.json5", tmp_path / "router.log", port, cwd=tmp_path,
                        extra=("--listen", f"tls/127.0.0.1:{port}")):
        old = os.getcwd()
        os.chdir(tmp_path)  # the shipped files name certs/ relative to the working directory
        try:
            async with Bus(BusConfig(swarm=swarm, zenoh_config_file=str(agent), identity="5")) as b5, \
                    Bus(BusConfig(swarm=swarm, zenoh_config_file=str(agent), identity="monitor")) as mon:
                rm = Recorder(mon)
                b5.session.put(state_key(swarm, 6), encode(state(6, 1, 100)))  # not its key
                p5 = b5.declare_vehicle(5)
                await publish_vehicle_until(p5, lambda: 5 in rm.senders())
                await quiet(0.5)
                assert rm.senders() == {5}
                p5.close()
        finally:
            os.chdir(old)
    assert "certificate uav-5" in (tmp_path / "router.log").read_text()
