"""The port plan (uavbridge.mavlink.endpoints): PX4's and ArduPilot's documented SITL
ports per instance, the base options, and the plans that cannot work."""

from __future__ import annotations

import argparse

import pytest

from uavbridge.mavlink.endpoints import AUTO, PortPlan, PortPlanError


def test_px4_defaults_are_px4_rc_mavlink():
    p = PortPlan.default("px4", 12)
    # instance k = sysid - 1: API stream 14540+k, 14549 from k = 10 on; bound 14580+k / 18570+k
    assert [p.api_port(i) for i in range(1, 13)] == [14540 + k for k in range(10)] + [14549, 14549]
    assert [p.api_local_port(i) for i in (1, 2, 12)] == [14580, 14581, 14591]
    assert [p.gcs_local_port(i) for i in (1, 2, 12)] == [18570, 18571, 18581]
    assert p.gcs_port == 14550 and p.tcp_port(1) is None
    assert [p.api_shared(i) for i in (9, 10, 11, 12)] == [False, True, True, True]
    e = p.endpoint(1)
    assert (e.sysid, e.instance, e.api_port, e.api_local_port, e.gcs_local_port) == (1, 0, 14540, 14580, 18570)


def test_ardupilot_defaults_are_sim_vehicle_instances():
    p = PortPlan.default("ardupilot", 3)
    assert [p.tcp_port(i) for i in (1, 2, 3)] == [5760, 5770, 5780]  # SERIAL0, +10 per instance
    assert [p.api_port(i) for i in (1, 2, 3)] == [14551, 14561, 14571]
    assert p.gcs_port == 14550 and p.api_local_port(1) is None and p.gcs_local_port(1) is None
    assert not any(p.api_shared(i) for i in (1, 2, 3))


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_no_api_stream_ever_lands_on_the_gcs_port(autopilot):
    # the issue: sysid 10's API stream went to 14550 and its agent heard every GCS stream
    for n in (1, 10, 11, 12, 250):
        p = PortPlan.default(autopilot, n)
        assert all(p.api_port(i) != p.gcs_port for i in range(1, n + 1))
        bound = [e.api_local_port for e in p.endpoints()] + [e.gcs_local_port for e in p.endpoints()]
        assert not (set(bound) - {None}) & {p.gcs_port, *map(p.api_port, range(1, n + 1))}


def test_agent_urls_listen_first_then_connect_out():
    p = PortPlan.default("px4", 12)
    assert p.agent_url(1) == "udpin:127.0.0.1:14540"
    assert p.agent_url(10) == "udpin:127.0.0.1:14549"  # the first vehicle on the shared port listens
    assert p.agent_url(11) == "udpout:127.0.0.1:14590" and p.agent_url(12) == "udpout:127.0.0.1:14591"
    assert PortPlan.default("ardupilot", 12).agent_url(12) == "udpin:127.0.0.1:14661"
    with pytest.raises(PortPlanError, match="vehicle 11 shares API port"):
        PortPlan.of("px4", 12, api_local_port_base=None).agent_url(11)


def test_bases_auto_none_and_zero():
    p = PortPlan.of("px4", 2, api_port_base=30000, gcs_port=0, gcs_local_port_base=None)
    assert p.api_port(1) == 30000 and p.api_port(2) == 30001
    assert p.gcs_port is None and p.gcs_local_port(1) is None
    assert p.api_local_port(1) == 14580  # left out: the default
    assert PortPlan.of("ardupilot", 1, tcp_port_base=AUTO).tcp_port(1) == 5760
    assert PortPlan.of("ardupilot", 1, tcp_port_base=0).tcp_port(1) is None
    with pytest.raises(PortPlanError, match="API stream needs a port"):
        PortPlan.of("px4", 1, api_port_base=None)
    with pytest.raises(TypeError, match="unknown port bases"):
        PortPlan.of("px4", 1, api_base=1)


@pytest.mark.parametrize("kw,needle", [
    ({"api_port_base": 14545}, "UDP port 14550 is both"),  # 14545..14554 runs over the GCS port
    ({"gcs_port": 14580}, "UDP port 14580 is both"),  # the GCS port on a vehicle's bound socket
    ({"api_local_port_base": 18565}, "is both"),
    ({"api_port_base": 65530}, "api_port_base out of range"),
    ({"gcs_local_port_base": 65530}, "gcs_local_port_base out of range"),
    ({"tcp_port_base": 65500}, "tcp_port_base out of range"),
])
def test_plans_that_cannot_work_are_refused(kw, needle):
    with pytest.raises(PortPlanError, match=needle):
        PortPlan.of("px4", 12, **kw)


def test_bad_autopilot_and_count():
    with pytest.raises(PortPlanError, match="autopilot"):
        PortPlan.default("inav", 1)
    with pytest.raises(PortPlanError, match="n_vehicles"):
        PortPlan.default("px4", 0)
    with pytest.raises(PortPlanError, match="sysid 3"):
        PortPlan.default("px4", 2).api_port(3)


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_shifted_keeps_the_layout(autopilot):
    p = PortPlan.default(autopilot, 12)
    q = p.shifted(1000)
    assert q.udp_ports() == [x + 1000 for x in p.udp_ports()]
    assert q.tcp_ports() == [x + 1000 for x in p.tcp_ports()]
    assert [q.api_port(i) - p.api_port(i) for i in range(1, 13)] == [1000] * 12


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_argv_round_trip_through_the_sitl_cli(autopilot):
    """``to_argv`` -> ``uavbridge sitl`` flags -> SitlConfig.ports: the same plan."""
    from uavbridge.cli import sitl as cli

    p = PortPlan.default(autopilot, 4).shifted(-3000)
    ap = argparse.ArgumentParser()
    cli.add_arguments(ap)
    args = ap.parse_args(["--autopilot", autopilot, "-n", "4", *p.to_argv()])
    assert cli.config_from_args(args).ports == p
    # and the defaults of `uavbridge sitl` are the stack's own ports
    args = ap.parse_args(["--autopilot", autopilot, "-n", "4"])
    assert cli.config_from_args(args).ports == PortPlan.default(autopilot, 4)


def test_sitl_config_refuses_a_bad_plan_in_one_line():
    from sim_sitl.config import SitlConfig
    from uavbridge.config import ConfigError

    assert SitlConfig(n_vehicles=3).ports == PortPlan.default("px4", 3)
    assert SitlConfig(n_vehicles=3, autopilot="ardupilot").ports.tcp_port(3) == 5780
    with pytest.raises(ConfigError, match="is both"):
        SitlConfig(n_vehicles=12, gcs_port=14549)


def test_json_lists_every_endpoint():
    j = PortPlan.default("px4", 11).to_json()
    assert j["autopilot"] == "px4" and len(j["vehicles"]) == 11
    assert j["vehicles"][10] == {"sysid": 11, "instance": 10, "api_port": 14549, "api_local_port": 14590,
                                 "gcs_port": 14550, "gcs_local_port": 18580, "tcp_port": None, "api_shared": True}
