"""`uavbridge router`: bad configurations end in one line (exit 2), a good one runs until
SIGTERM/SIGINT and exits 0."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest

from zenoh_helpers import make_deployment, router_process
from uavbridge.mavlink.ports import free_tcp_port


def router(*args: str, timeout_s: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "uavbridge", "router", *args], capture_output=True, text=True,
                          timeout=timeout_s)


def one_line_error(p: subprocess.CompletedProcess) -> str:
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("uavbridge: error: "), p.stderr
    assert "Traceback" not in p.stderr
    return lines[0]


@pytest.fixture
def dep(tmp_path):
    return make_deployment(tmp_path / "certs", 2, free_tcp_port())


@pytest.mark.parametrize("case", ["missing", "not-json5", "client-mode", "bad-endpoint-flag", "no-such-certificate",
                                  "binary", "no-flag"])
def test_bad_router_configuration_is_one_line(tmp_path, dep, case):
    conf = tmp_path / "r.json5"
    args: list[str] = ["--zenoh-config", str(conf)]
    good = json.loads(dep["router_conf"].read_text())
    if case == "missing":
        pass
    elif case == "not-json5":
        conf.write_text("{ mode: 'router', listen: { endpoints: [")
    elif case == "client-mode":
        conf.write_text(json.dumps({**good, "mode": "client"}))
    elif case == "bad-endpoint-flag":
        conf.write_text(json.dumps(good))
        args += ["--listen", "nonsense"]
    elif case == "no-such-certificate":
        good["transport"]["link"]["tls"]["listen_certificate"] = str(tmp_path / "nope.pem")
        conf.write_text(json.dumps(good))
    elif case == "binary":
        conf.write_bytes(b"\xff\xfe\x00garbage")
    elif case == "no-flag":
        args = []
    line = one_line_error(router(*args))
    if case not in ("no-flag", "bad-endpoint-flag"):
        assert str(conf) in line or "r.json5" in line or "router" in line


def test_port_in_use_is_one_line(tmp_path, dep):
    port = json.loads(dep["router_conf"].read_text())["listen"]["endpoints"][0].rsplit(":", 1)[1]
    with router_process(dep["router_conf"], tmp_path / "first.log", int(port)):
        line = one_line_error(router("--zenoh-config", str(dep["router_conf"])))
    assert "cannot start the router" in line


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_router_stops_cleanly_on_a_signal(tmp_path, dep, sig):
    port = int(json.loads(dep["router_conf"].read_text())["listen"]["endpoints"][0].rsplit(":", 1)[1])
    with router_process(dep["router_conf"], tmp_path / "r.log", port) as proc:
        proc.send_signal(sig)
        t0 = time.monotonic()
        assert proc.wait(15) == 0
        assert time.monotonic() - t0 < 5
    log = (tmp_path / "r.log").read_text()
    assert "listening on tls/127.0.0.1" in log and "access control on" in log and "stopping" in log
