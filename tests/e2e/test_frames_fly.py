"""`uavbridge fly --sitl --realistic-frames`: every vehicle its own EKF origin and boot
clock; the agents fly in one mission frame on one swarm clock. The same flight as with the
shared origin and clock (the bit-exact default) up to the float32 rounding of positions
about another origin, which a chattering leader amplifies (docs/models.md "Frames and
clocks")."""

import json
from pathlib import Path

import pytest
from logs_helpers import SHORT_SCENARIO, run_fly, sitl_stats
from pymavlink import mavutil

FLIGHT = ["--scenario", "several", "--lockstep"]


def _first(path: Path, msg_type: str):
    mlog = mavutil.mavlink_connection(str(path))
    try:
        return mlog.recv_match(type=msg_type)
    finally:
        mlog.close()


def _rows(path: str) -> dict[int, dict]:
    rows = (json.loads(ln) for ln in Path(path).read_text().splitlines())
    return {r["step"]: r for r in rows if r.get("type") == "step"}


@pytest.mark.expensive
@pytest.mark.xdist_group("several-flight")  # with xdist: one worker flies the shared reference flight
def test_realistic_frames_fly_the_shared_flight(tmp_path, several_flight):
    _res, shared, _agents = several_flight  # `fly --sitl -s several --lockstep`, flown once per session
    p2, real = run_fly(tmp_path / "real", *FLIGHT, "--realistic-frames", timeout_s=600)
    assert real, p2.stderr[-2000:]
    assert "Traceback" not in p2.stderr
    assert real["outcome"] == shared["outcome"] == "success" and real["outcomes"] == shared["outcomes"]
    assert all(real["landed"].values()) and not real["errors"] and real["sync_timeouts"] == 0
    assert abs(real["steps"] - shared["steps"]) <= 5
    assert abs(real["final_rmse_m"] - shared["final_rmse_m"]) < 0.5
    assert real["inter_vehicle_collisions"] == shared["inter_vehicle_collisions"] == 0
    # the vehicles really reported their own frames and clocks: each one starts at (0, 0) of
    # its own origin and on its own time_boot_ms ...
    first = {i: _first(Path(real["tlogs"][str(i)]), "LOCAL_POSITION_NED") for i in range(1, 7)}
    assert all(abs(m.x) < 0.05 and abs(m.y) < 0.05 for m in first.values())
    assert len({m.time_boot_ms for m in first.values()}) == 6
    # ... while in the shared world the spawn points are apart; and the agents decided in
    # the same mission frame on the same swarm clock (step 0 agrees up to float32)
    assert len({(round(m.x), round(m.y)) for m in
                (_first(Path(shared["tlogs"][str(i)]), "LOCAL_POSITION_NED") for i in range(1, 7))}) == 6
    for i in map(str, range(1, 7)):
        a, b = _rows(shared["jsonl"][i]), _rows(real["jsonl"][i])
        assert a[0]["stamp_ms"] == b[0]["stamp_ms"]
        assert b[0]["pos_m"] == pytest.approx(a[0]["pos_m"], abs=1e-4)


@pytest.mark.expensive
def test_a_reboot_restarting_its_clock_is_handled(tmp_path):
    out = tmp_path / "log"
    p, s = run_fly(out, "--scenario", SHORT_SCENARIO, "--controller", "apf-escape", "--lockstep", "--realistic-frames",
                   "--chaos", "reboot:4@60", timeout_s=600)
    assert s, p.stderr[-3000:]
    assert "Traceback" not in p.stderr
    (c,) = s["chaos"]
    assert c["done"] and "ACCEPTED" in c["detail"], c
    st = sitl_stats(out)
    assert st["reboots"] == 1 and st["lockstep_timeouts"] == 0, st  # nobody waited on the gone agent
    ev4 = s["events"]["4"]
    assert any(e[1:] == ["outcome", "vehicle_rebooted"] for e in ev4), ev4
    # the rest of the swarm flies on, on the swarm clock: nobody waits on the restarted clock
    assert s["sync_timeouts"] == 0 and s["inter_vehicle_collisions"] == 0
    assert s["outcome"] == "success", s["outcomes"]
