"""`uavbridge fly --chaos`: the fault-drill executor (kill / restart / silence / reboot on
the swarm clock); every drill ends in a defined state with its logs complete. (A killed
follower restarted with the same arguments and a forced reboot from the GCS port are the
fault matrix's ``follower_kill`` and ``reboot`` rows: tests/e2e/test_fault_matrix_drills.py
checks those flights, the same drills through the same flight library.)"""

import json

import pytest
from logs_helpers import SHORT_SCENARIO, jsonl_complete, run_fly, sitl_stats, tlog_records

LOCKSTEP = ["--scenario", SHORT_SCENARIO, "--controller", "apf-escape", "--lockstep"]


def test_bad_chaos_flag_exits_2_with_one_line(tmp_path):
    # apf-escape: the flag is checked after the controller is built, and td3-apf's policy costs a torch import
    p, _ = run_fly(tmp_path / "log", "--chaos", "kill:3@10", "-c", "apf-escape", timeout_s=600)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("uavbridge: error:")]
    assert len(lines) == 1 and "--processes" in lines[0] and "Traceback" not in p.stderr


@pytest.mark.expensive
def test_killed_agent_process_is_reported_its_logs_complete_and_its_vehicle_landed(tmp_path):
    """Flown signed: the agent processes get the key (`uavbridge agent --signing-key`) and
    the final landing from the GCS port is a signed command the vehicle obeys."""
    out = tmp_path / "log"
    key = tmp_path / "swarm.key"
    key.write_text("correct horse battery staple")  # a passphrase key file
    p, s = run_fly(out, *LOCKSTEP, "--processes", "--chaos", "kill:3@40", "--signing-key", str(key), timeout_s=600)
    assert s, p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    assert p.returncode == 1  # an agent crashed: not a clean flight
    (c,) = s["chaos"]
    assert c["spec"] == "kill:3@40" and c["done"] and c["at_step"] >= 40 and "SIGKILL" in c["detail"]
    assert "SIGKILL" in s["errors"]["3"] and set(s["errors"]) == {"3"}
    assert s["signed"] and s["outcome"] == "success"
    assert s["gcs_landing"] == {"3": "landed"}  # held by its failsafe, landed from the GCS port
    st = sitl_stats(out)
    assert st["rx_unsigned_rejected"] == 0 and st["rx_bad_signature_rejected"] == 0 and st["setpoints"] > 100, st
    records, trailing = tlog_records(out / "vehicle_3.tlog")
    assert records > 100 and trailing == 0
    rows = [json.loads(ln) for ln in (out / "agent_3.jsonl").read_text().splitlines()]
    assert jsonl_complete(out / "agent_3.jsonl") == len(rows)
    assert 0 < sum(r["type"] == "step" for r in rows) <= 60  # flew until killed (few steps after 40)
    assert s["inter_vehicle_collisions"] == 0


@pytest.mark.expensive
def test_silenced_link_recovers(tmp_path):
    out = tmp_path / "log"
    p, s = run_fly(out, "--scenario", SHORT_SCENARIO, "--controller", "apf-escape", "--speed", "4",
                   "--chaos", "silence:2@60:2.0", timeout_s=600)
    assert s, p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    (c,) = s["chaos"]
    assert c["done"], c
    assert s["link_stats"]["2"]["silenced_rx"] > 0 and s["link_stats"]["2"]["silenced_tx"] > 0
    assert s["link_stats"]["1"].get("silenced_rx", 0) == 0
    assert s["outcome"] == "success" and all(s["landed"].values()) and s["inter_vehicle_collisions"] == 0
