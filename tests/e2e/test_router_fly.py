"""End to end (issue 7, deliverable 3): a `uavbridge fly --processes` lockstep flight whose
six agents and ground station are Zenoh clients of a `uavbridge router` with mTLS and the
per-certificate ACL of deploy/zenoh; each process expands ``{id}`` in ``--zenoh-config``
to its own certificate (uav-<i>, monitor)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from logs_helpers import SHORT_SCENARIO
from zenoh_helpers import make_deployment, router_process
from uavbridge.mavlink.ports import free_tcp_port

N_UAV = 6  # the built-in scenarios' swarm


@pytest.mark.expensive
def test_fly_processes_through_an_mtls_acl_router(tmp_path):
    port = free_tcp_port()
    dep = make_deployment(tmp_path / "certs", N_UAV, port)
    out = tmp_path / "log"
    with router_process(dep["router_conf"], tmp_path / "router.log", port):
        p = subprocess.run([sys.executable, "-m", "uavbridge", "fly", "--sitl", "--processes", "--lockstep",
                            "--scenario", SHORT_SCENARIO, "--controller", "apf-escape", "--no-status", "--no-plot",
                            "--log", str(out), "--zenoh-config", str(dep["agent_conf"])],
                           capture_output=True, text=True, timeout=600)
    s = json.loads((out / "summary.json").read_text())
    assert p.returncode == 0, (p.stderr[-3000:], s.get("errors"))
    assert s["outcome"] == "success" and all(s["landed"].values()) and not s["errors"]
    assert s["deployment"] == "processes" and s["inter_vehicle_collisions"] == 0
    log = (tmp_path / "router.log").read_text()
    for cn in [f"uav-{i}" for i in range(1, N_UAV + 1)] + ["monitor"]:
        assert f"certificate {cn})" in log, cn  # every process came in with its own certificate
    # each agent heard its neighbours through the router: no agent flew blind
    for i in range(1, N_UAV + 1):
        r = json.loads((out / f"agent_{i}.json").read_text())
        assert r["steps"] > 10 and not any(r["drops"].get(k) for k in ("spoofed", "malformed", "bad_key"))
