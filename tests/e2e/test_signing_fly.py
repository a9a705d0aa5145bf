"""MAVLink 2 signing end to end in `uavbridge fly --sitl --signing-key FILE`: the SITL,
the agents and the fly process's GCS port all sign; a setpoint injected unsigned, or a
captured signed one replayed, into a vehicle's API port mid-flight is rejected and counted
by the vehicle, which never flies it. (Signed agent processes and signed GCS commands:
test_drills.py's killed-agent drill flies signed.)"""

import json
import os
import socket
import time

import pytest
from logs_helpers import SHORT_SCENARIO, fly_process, run_fly, sitl_stats, tlog_frames, wait_for_steps
from pymavlink.dialects.v20 import common as mavlink2

K = 5  # forged and replayed setpoints each


def _key(tmp_path):
    f = tmp_path / "swarm.key"
    f.write_bytes(os.urandom(32))
    return f


def _captured_signed_setpoint(tlog, target: int) -> bytes:
    """A signed SET_POSITION_TARGET_LOCAL_NED the agent sent to ``target``, from its tlog."""
    dec = mavlink2.MAVLink(None)
    dec.robust_parsing = True
    for raw in tlog_frames(tlog)[0]:
        if raw[0] != 0xFD or not raw[2] & 0x01:
            continue
        msgs = dec.parse_buffer(raw) or []
        for m in msgs:
            if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == target:
                return raw
    raise AssertionError("no signed setpoint in the vehicle's tlog")


def _forged_setpoint(target: int, stamp_ms: int) -> bytes:
    """Unsigned, from the agents' own system/component ids, flying north-west at 9 m/s."""
    mav = mavlink2.MAVLink(None, srcSystem=245, srcComponent=191)
    msg = mavlink2.MAVLink_set_position_target_local_ned_message(
        stamp_ms, target, 1, mavlink2.MAV_FRAME_LOCAL_NED, 0x05C7, 0, 0, 0, -9.0, -9.0, 0, 0, 0, 0, 0, 0)
    return bytes(msg.pack(mav))


@pytest.mark.expensive
def test_signed_flight_rejects_unsigned_and_replayed_setpoints(tmp_path):
    out = tmp_path / "log"
    # lockstep: the forged and replayed frames arrive mid-flight whatever the machine's load
    # (at --speed 4 a loaded machine starved the real-time flight into a timeout)
    with fly_process(out, "--scenario", SHORT_SCENARIO, "--controller", "apf-escape", "--lockstep",
                     "--signing-key", str(_key(tmp_path))) as p:
        wait_for_steps(p, out / "agent_1.jsonl", 10)
        replay = _captured_signed_setpoint(out / "vehicle_1.tlog", 1)
        api_port = json.loads((out / "sitl_ports.json").read_text())["vehicles"][0]["api_local_port"]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for k in range(K):
                s.sendto(_forged_setpoint(1, 100 * k), ("127.0.0.1", api_port))
                s.sendto(replay, ("127.0.0.1", api_port))
                time.sleep(0.05)
        _o, err = p.communicate(timeout=600)
    summary = json.loads((out / "summary.json").read_text())
    assert p.returncode == 0, (summary["outcome"], summary["errors"], summary["events"], err[-3000:])
    assert summary["signed"] and summary["outcome"] == "success" and all(summary["landed"].values())
    st = sitl_stats(out)
    assert st["rx_unsigned_rejected"] >= K and st["rx_replay_rejected"] >= K, st
    assert st["rx_bad_signature_rejected"] == 0, st  # every signed frame was authentic
    # not one injected setpoint was flown: the vehicles accepted no more than the agents sent
    sent = sum(ls["setpoints_sent"] for ls in summary["link_stats"].values())
    assert 0 < st["setpoints"] <= sent, (st["setpoints"], sent)
    # and the agents' links saw only signed traffic from the vehicles
    assert all(ls.get("rx_unsigned_rejected", 0) == 0 for ls in summary["link_stats"].values())


@pytest.mark.parametrize("content", [b"", None])
def test_bad_signing_key_file_is_one_line(tmp_path, content):
    f = tmp_path / "key"
    if content is not None:
        f.write_bytes(content)
    # apf-escape: the flag is checked after the controller is built, and td3-apf's policy costs a torch import
    p, _ = run_fly(tmp_path / "log", "--signing-key", str(f), "-c", "apf-escape", timeout_s=600)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("uavbridge: error:")]
    assert len(lines) == 1 and "--signing-key" in lines[0] and "Traceback" not in p.stderr
