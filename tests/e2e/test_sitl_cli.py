"""Smoke runs of the real entry points: `python -m sim_sitl` / `uavbridge sitl` and
`uavbridge bench sitl` on tiny budgets; bad input -> one line, exit 2, no traceback."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest

from uavbridge.mavlink.ports import free_port_plan

pytestmark = pytest.mark.timeout(120)


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout)


def test_python_m_sim_sitl_runs_and_prints_stats(tmp_path):
    plan = free_port_plan("px4", 2)
    ports = tmp_path / "ports.json"
    r = _run("-m", "sim_sitl", "-n", "2", *plan.to_argv(), "--duration", "1.5", "--stats-interval", "0.5", "--speed", "2", "--ports-file", str(ports))
    assert r.returncode == 0, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("sitl stats ")]
    assert len(lines) >= 2
    final = json.loads(lines[-1][len("sitl stats "):])
    assert final["steps"] >= 15 and final["tx_packets"] > 0 and final["rx_bad_crc"] == 0
    info = json.loads(ports.read_text())
    base = plan.api_port_base  # instance 0 (sysid 1) streams to the base itself, as PX4's 14540
    assert [v["api_port"] for v in info["vehicles"]] == [base, base + 1]
    assert [v["api_local_port"] for v in info["vehicles"]] == [plan.api_local_port_base, plan.api_local_port_base + 1]
    assert [v["gcs_local_port"] for v in info["vehicles"]] == [plan.gcs_local_port_base, plan.gcs_local_port_base + 1]
    assert info["gcs_port"] == plan.gcs_port and info["autopilot"] == "px4"
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("args,needle", [
    (["--vehicles", "0"], "n_vehicles"),
    (["--scenario", "no/such/file.json"], "no/such/file.json"),
    (["--scenario", "no-such-builtin"], "no-such-builtin"),
    (["--home", "1,2"], "--home"),
    (["--home", "95,0,0"], "--home"),
    (["--autopilot", "inav"], "autopilot"),
    (["--speed", "-1"], "speed"),
    (["--signing-key-file", "missing.key"], "signing"),
    (["--api-port-base", "70000"], "api_port_base"),
    (["-n", "12", "--gcs-port", "14549"], "UDP port 14549 is both"),  # where PX4 instances >= 10 stream
    (["--autopilot", "ardupilot", "--tcp-port-base", "65500"], "tcp_port_base"),
])
def test_bad_input_is_one_line(args, needle, tmp_path):
    r = subprocess.run([sys.executable, "-m", "uavbridge", "sitl", *args, "--duration", "0.1"], capture_output=True,
                       text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("uavbridge: error:") and needle in err[0], r.stderr
    assert "Traceback" not in r.stderr


def test_unwritable_ports_file_is_one_line(tmp_path):
    plan = free_port_plan("px4", 1)
    r = _run("-m", "sim_sitl", "-n", "1", *plan.to_argv(), "--gcs-port", "0", "--duration", "0.5",
             "--ports-file", str(tmp_path / "no" / "such" / "dir" / "ports.json"))
    assert r.returncode == 2 and "--ports-file" in r.stderr and "Traceback" not in r.stderr


def test_a_taken_port_is_one_line_naming_it():
    plan = free_port_plan("ardupilot", 2)
    for kind, proto, port in ((socket.SOCK_DGRAM, "UDP", None), (socket.SOCK_STREAM, "TCP", plan.tcp_port(2))):
        with socket.socket(socket.AF_INET, kind) as taken:
            taken.bind(("127.0.0.1", port or 0))
            port = taken.getsockname()[1]
            flags = ["--api-local-port-base", str(port)] if proto == "UDP" else []
            r = _run("-m", "sim_sitl", "-n", "2", "--autopilot", "ardupilot", *plan.to_argv(), *flags,
                     "--duration", "0.5")
        err = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(err) == 1 and "Traceback" not in r.stderr, r.stderr
        assert f"{proto} 127.0.0.1:{port}" in err[0] and "in use" in err[0], err[0]


def test_bad_scenario_file_is_one_line(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    r = _run("-m", "sim_sitl", "--scenario", str(bad), "--duration", "0.1")
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "bad.json" in r.stderr


@pytest.mark.expensive
def test_bench_sitl_smoke():
    r = _run("-m", "uavbridge", "bench", "sitl", "--vehicles", "2", "--seconds", "1", "--lockstep-steps", "30",
             "--json", timeout=110)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    rt, ls = out["realtime"], out["lockstep"]
    assert 0 < rt["sitl_cpu_pct_one_core"] < 100 and rt["latency_samples"] > 0
    assert rt["latency_setpoint_to_telemetry_ms_median"] > rt["ping_rtt_ms_median"]
    assert ls["lockstep_steps_per_s"] > 0 and ls["steps"] >= 30
    assert "SITL CPU" in r.stdout and "world steps/s" in r.stdout
