"""Nothing lost: a flight interrupted by SIGTERM (once: lands; twice: aborts) or killed
with SIGKILL leaves complete, mavlogdump-readable tlogs and JSON-lines agent logs, and
(except after SIGKILL) its summary.json."""

import json
import os
import signal
import time

import pytest
from logs_helpers import fly_process, interrupt, jsonl_complete, mavlogdump, tlog_records, vehicle_messages, wait_for_steps

N = 6
REALTIME = ["--scenario", "open", "--controller", "apf-escape", "--speed", "8"]


def check_complete_logs(out, n=N):
    """Every vehicle tlog and agent log is complete, record by record."""
    for i in range(1, n + 1):
        records, trailing = tlog_records(out / f"vehicle_{i}.tlog")
        assert records > 100 and trailing == 0, (i, records, trailing)
        assert jsonl_complete(out / f"agent_{i}.jsonl") > 10
    records, trailing = tlog_records(out / "gcs.tlog")
    assert records > 100 and trailing == 0


def check_vehicle_tlogs(out, n=N):
    """mavlogdump.py reads each vehicle's link log: its telemetry and the setpoints sent to it."""
    for i in range(1, n + 1):
        c = vehicle_messages(out / f"vehicle_{i}.tlog")
        assert c[("LOCAL_POSITION_NED", i)] > 10, (i, c)
        assert c[("SET_POSITION_TARGET_LOCAL_NED", i)] > 10, (i, c)
        assert set(who for _t, who in c) == {i}, (i, c)  # one vehicle per file
    gcs = {m["meta"]["srcSystem"] for m in mavlogdump(out / "gcs.tlog", "LOCAL_POSITION_NED")}
    assert gcs == set(range(1, n + 1))


@pytest.mark.expensive
def test_sigterm_mid_flight_lands_and_loses_nothing(tmp_path):
    out = tmp_path / "log"
    with fly_process(out, *REALTIME) as p:
        wait_for_steps(p, out / "agent_1.jsonl", 20)
        p.send_signal(signal.SIGTERM)
        _o, err = p.communicate(timeout=600)
    assert p.returncode == 1, err[-2000:]  # stopped: not a success
    assert "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["stopped"] and not s["aborted"] and s["outcome"] == "stopped"
    assert all(s["landed"].values()) and s["steps"] >= 10
    assert set(s["tlogs"]) == {str(i) for i in range(1, N + 1)}
    for i in range(1, N + 1):  # the agents' logs say how the flight ended
        assert s["events"][str(i)][-1][1:] == ["outcome", "stopped"], s["events"][str(i)]
    check_complete_logs(out)
    check_vehicle_tlogs(out)


@pytest.mark.expensive
def test_second_sigterm_aborts_and_still_writes_the_summary(tmp_path):
    out = tmp_path / "log"
    with fly_process(out, *REALTIME) as p:
        wait_for_steps(p, out / "agent_1.jsonl", 20)
        err = interrupt(p, 2)
        t0 = time.monotonic()
        err += p.communicate(timeout=60)[1]
        quit_s = time.monotonic() - t0
    assert p.returncode == 130, err[-2000:]
    assert "Traceback" not in err
    assert quit_s < 20  # abort means now: nobody waits for a landing
    s = json.loads((out / "summary.json").read_text())
    assert s["aborted"] and s["stopped"]
    assert s["steps"] >= 10 and len(s["landed"]) == N  # (the leader may be a step behind agent 1)
    check_complete_logs(out)


@pytest.mark.expensive
def test_sigkill_of_the_fly_process_leaves_complete_logs(tmp_path):
    out = tmp_path / "log"
    with fly_process(out, *REALTIME) as p:
        wait_for_steps(p, out / "agent_1.jsonl", 30)
        os.kill(p.pid, signal.SIGKILL)
        p.communicate(timeout=30)
    assert p.returncode == -signal.SIGKILL
    assert not (out / "summary.json").exists()  # killed mid-flight: nothing ran after
    check_complete_logs(out)
    check_vehicle_tlogs(out)


@pytest.mark.expensive
@pytest.mark.parametrize("signals, code", [(1, 1), (2, 130)])
def test_interrupted_agent_processes_lose_nothing(tmp_path, signals, code):
    """--processes: each agent writes its own tlog (`uavbridge agent --tlog`) and jsonl; once
    = every agent lands, twice = the agents are killed; the summary is written either way."""
    out = tmp_path / "log"
    with fly_process(out, *REALTIME, "--processes") as p:
        wait_for_steps(p, out / "agent_1.jsonl", 20)
        err = interrupt(p, signals)
        err += p.communicate(timeout=600)[1]
    assert p.returncode == code, err[-2000:]
    assert "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["deployment"] == "processes" and s["stopped"] and s["aborted"] == (signals == 2)
    if signals == 1:
        assert s["outcome"] == "stopped" and all(s["landed"].values()) and not s["errors"], s["errors"]
    check_complete_logs(out)
    check_vehicle_tlogs(out)
