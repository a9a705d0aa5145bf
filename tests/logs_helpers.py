"""Helpers of the nothing-lost, drill and signing tests: start `uavbridge fly` as a
subprocess, wait for it to be in controlled flight, read tlogs back with pymavlink's
mavlogdump.py and check every record of a crash-left file is complete."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import struct
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"
#: a short open-field mission (leader ~200 m to its goal, ~140 controlled steps in lockstep
#: with apf-escape instead of `open`'s ~320) for the tests about protocol, processes,
#: drills and signing rather than distance; the built-in scenarios are flown by
#: test_fly_sitl.py and the parity tests
SHORT_SCENARIO = str(Path(__file__).resolve().parent / "e2e" / "scenarios" / "short.json")


def fly_cmd(out: Path, *flags: str) -> list[str]:
    return [sys.executable, "-m", "uavbridge", "fly", "--sitl", "--log", str(out), "--no-status", "--no-plot", *flags]


def run_fly(out: Path, *flags: str, timeout_s: float = 600.0) -> tuple[subprocess.CompletedProcess, dict]:
    p = subprocess.run(fly_cmd(out, *flags), capture_output=True, text=True, timeout=timeout_s)
    f = out / "summary.json"
    return p, (json.loads(f.read_text()) if f.exists() else {})


@contextlib.contextmanager
def fly_process(out: Path, *flags: str):
    """`uavbridge fly` in its own process group (so a test can kill the whole group)."""
    p = subprocess.Popen(fly_cmd(out, *flags), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         start_new_session=True)
    try:
        yield p
    finally:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.communicate(timeout=30)
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(p.pid, signal.SIGKILL)  # the SITL / agents of a killed fly process


def interrupt(p: subprocess.Popen, times: int) -> str:
    """SIGTERM a `fly_process` ``times`` times, each after the one before was handled (its
    warning is on stderr: two signals sent at once may reach the handler as one); returns
    the stderr read meanwhile (prepend it to what ``communicate`` reads after)."""
    seen: list[str] = []
    for k in range(times):
        p.send_signal(signal.SIGTERM)
        if k == times - 1:
            break
        while "interrupted: landing the swarm" not in (line := p.stderr.readline()):
            assert line, f"fly exited before it handled the SIGTERM: {''.join(seen)[-2000:]}"
            seen.append(line)
        seen.append(line)
    return "".join(seen)


def step_rows(path: Path) -> int:
    try:
        return sum(1 for ln in path.read_bytes().splitlines() if b'"type":"step"' in ln)
    except OSError:
        return 0


def wait_for_steps(p: subprocess.Popen, jsonl: Path, steps: int, timeout_s: float = 600.0) -> None:
    """Until agent log ``jsonl`` holds ``steps`` controlled steps (the swarm is flying)."""
    deadline = time.monotonic() + timeout_s
    while step_rows(jsonl) < steps:
        assert p.poll() is None, f"fly exited early: {p.communicate()[1][-2000:]}"
        assert time.monotonic() < deadline, "no controlled flight in time"
        time.sleep(0.05)


def mavlogdump(path: Path, types: str | None = None) -> list[dict]:
    """Every message of a tlog as mavlogdump.py prints it (JSON, with source ids)."""
    cmd = [sys.executable, str(MAVLOGDUMP), "--format", "json", "--show-source", str(path)]
    if types:
        cmd[2:2] = ["--types", types]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return [json.loads(ln) for ln in p.stdout.splitlines() if ln.startswith("{")]


def vehicle_messages(path: Path) -> Counter:
    """(type, vehicle) counts of a vehicle tlog: telemetry by its source, setpoints by target."""
    c: Counter = Counter()
    for m in mavlogdump(path, "LOCAL_POSITION_NED,SET_POSITION_TARGET_LOCAL_NED"):
        t = m["meta"]["type"]
        who = m["data"]["target_system"] if t == "SET_POSITION_TARGET_LOCAL_NED" else m["meta"]["srcSystem"]
        c[(t, who)] += 1
    return c


def tlog_records(path: Path) -> tuple[int, int]:
    """(complete records, trailing bytes) of a tlog: 8-byte timestamp + one MAVLink frame
    per record, walked by the frames' own lengths."""
    frames, trailing = tlog_frames(path)
    return len(frames), trailing


def tlog_frames(path: Path) -> tuple[list[bytes], int]:
    """(raw MAVLink frames, trailing bytes) of a tlog."""
    data = path.read_bytes()
    i = n = 0
    frames = []
    while i + 8 < len(data):
        j = i + 8
        magic = data[j]
        if magic == 0xFD:
            if j + 3 > len(data):
                break
            size = 10 + data[j + 1] + 2 + (13 if data[j + 2] & 0x01 else 0)
        elif magic == 0xFE:
            size = 6 + data[j + 1] + 2
        else:
            raise AssertionError(f"{path}: record {n} at byte {i} does not start a MAVLink frame")
        if j + size > len(data):
            break
        (stamp_us,) = struct.unpack(">Q", data[i:j])
        assert 1.5e15 < stamp_us < 4e15, f"{path}: record {n} has a bad timestamp"
        frames.append(data[j:j + size])
        i = j + size
        n += 1
    return frames, len(data) - i


def sitl_stats(log_dir: Path) -> dict:
    """The SITL's counters it printed at exit (last ``sitl stats {...}`` line of sitl.log)."""
    lines = [ln for ln in (log_dir / "sitl.log").read_text().splitlines() if ln.startswith("sitl stats ")]
    assert lines, "the SITL printed no stats"
    return json.loads(lines[-1].split(" ", 2)[2])


def jsonl_complete(path: Path) -> int:
    """Lines of a JSON-lines file, asserting every one is a complete JSON object."""
    data = path.read_bytes()
    assert data.endswith(b"\n"), f"{path}: torn last line"
    lines = data.splitlines()
    for k, ln in enumerate(lines):
        assert isinstance(json.loads(ln), dict), f"{path}: line {k + 1}"
    return len(lines)
