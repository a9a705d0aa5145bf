"""The crash-safe writers: one tlog record per MAVLink frame (a datagram may pack several),
hostile bytes counted not written, JSON lines always complete and valid JSON."""

import json
import math
import os
import subprocess
import sys

from logs_helpers import MAVLOGDUMP, tlog_frames
from pymavlink.dialects.v20 import common as mavlink2

from uavbridge.runtime.tlog import JsonlWriter, TlogWriter, read_jsonl


def _frames(n: int) -> list[bytes]:
    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    return [bytes(mavlink2.MAVLink_local_position_ned_message(100 * k, float(k), 2.0, -10.0, 0.5, 0.0, 0.0).pack(mav))
            for k in range(n)]


def test_a_packed_datagram_becomes_one_record_per_frame(tmp_path):
    f = tmp_path / "v.tlog"
    frames = _frames(5)
    with TlogWriter(f) as w:
        w.tap(b"".join(frames[:3]), False)  # one SITL burst
        w.tap(frames[3], True)
        w.tap(b"\x00garbage\xff" * 10, False)  # not MAVLink: counted, not written
        w.tap(frames[4][:-3], False)  # truncated frame: counted, not written
        assert w.bad >= 2 and w.records == 4
    got, trailing = tlog_frames(f)
    assert got == frames[:4] and trailing == 0
    p = subprocess.run([sys.executable, str(MAVLOGDUMP), "--format", "json", str(f)], capture_output=True, text=True,
                       timeout=60)
    xs = [json.loads(ln)["data"]["x"] for ln in p.stdout.splitlines() if ln.startswith("{")]
    assert xs == [0.0, 1.0, 2.0, 3.0]


def test_writers_append_so_a_restarted_agent_keeps_its_history(tmp_path):
    f = tmp_path / "v.tlog"
    for frame in _frames(2):
        with TlogWriter(f) as w:
            w.write_datagram(frame)
    assert len(tlog_frames(f)[0]) == 2
    j = tmp_path / "a.jsonl"
    for k in range(2):
        with JsonlWriter(j) as w:
            w.write({"k": k})
    assert [r["k"] for r in read_jsonl(j)[0]] == [0, 1]


def test_jsonl_is_strict_json_and_a_torn_line_is_skipped(tmp_path):
    j = tmp_path / "a.jsonl"
    with JsonlWriter(j) as w:
        w.write({"nan": math.nan, "inf": [math.inf, 1.5], "t": (1, 2)})
    line = j.read_text()
    assert line.endswith("\n") and "NaN" not in line and "Infinity" not in line
    assert json.loads(line) == {"nan": None, "inf": [None, 1.5], "t": [1, 2]}
    with open(j, "ab") as fh:
        fh.write(b'{"type":"step","uav_id":1,"ste')  # what a writer killed mid-line would leave
    rows, bad = read_jsonl(j)
    assert len(rows) == 1 and bad == 1
    assert read_jsonl(tmp_path / "missing.jsonl") == ([], 0)


def test_jsonl_rows_with_and_without_nan_are_the_lines_of_the_cleaned_row(tmp_path):
    """A row with no NaN/inf is written as it is, one with them through the NaN -> null
    cleaning: both are exactly the line the cleaned row gives (numpy scalars and arrays,
    tuples, nested dicts)."""
    import numpy as np

    from uavbridge.runtime.tlog import _clean, _json_default

    rows = [{"type": "step", "pos_m": (1.5, np.float64(2.25)), "cmd": [np.float32(0.1), 3], "n": np.int64(7),
             "heard": {"2": (0.1, -0.0)}, "a": np.arange(3.0), "s": "x"},
            {"gains": [math.nan, 1.0], "deep": {"x": [(math.inf,)]}, "f": np.float64(-math.inf)},
            {"arr_nan": np.array([math.nan, 1.0]), "ok": 1.0}]
    j = tmp_path / "rows.jsonl"
    with JsonlWriter(j) as w:
        for r in rows:
            w.write(r)
    want = [json.dumps(_clean(r), default=_json_default, separators=(",", ":")) for r in rows]
    assert j.read_text().splitlines() == want


def test_a_write_error_is_counted_not_raised(tmp_path):
    w = JsonlWriter(tmp_path / "a.jsonl")
    os.close(w._fd)  # the descriptor goes bad under the writer (a yanked disk)
    w.write({"k": 1})
    assert w.errors == 1 and w.records == 0
    w._fd = None


def test_the_gcs_recorder_writes_every_frame_and_decodes_only_what_is_read(tmp_path):
    """gcs.tlog gets every frame of a clean datagram; with ``decoded_ids`` (the fly
    ground station's HEARTBEAT + COMMAND_ACK) only those are decoded for ``armed`` and
    the listeners; an unclean datagram still goes through the decoding path."""
    from uavbridge.runtime.tlog import TlogRecorder

    mav = mavlink2.MAVLink(None, srcSystem=4, srcComponent=1)
    hb = bytes(mavlink2.MAVLink_heartbeat_message(2, 12, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 0, 4, 3).pack(mav))
    ack = bytes(mavlink2.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190).pack(mav))
    lpn = _frames(2)
    for ids, seen in ((None, ["LOCAL_POSITION_NED", "HEARTBEAT", "COMMAND_ACK", "LOCAL_POSITION_NED"]),
                      (frozenset({0, 77}), ["HEARTBEAT", "COMMAND_ACK"])):
        rec = TlogRecorder(tmp_path, 0, name=f"gcs{ids is None}.tlog")
        rec.writer = TlogWriter(rec.path)
        rec.decoded_ids = ids
        got = []
        rec.on_message.append(lambda m, addr: got.append(m.get_type()))
        rec.on_datagram(lpn[0] + hb + ack + lpn[1], ("127.0.0.1", 5))
        rec.on_datagram(b"\x00junk" + hb, ("127.0.0.1", 5))  # unclean: decoded in full
        rec.writer.close()
        assert got == seen + ["HEARTBEAT"]
        assert rec.messages == 5 and rec.armed == {4: True} and rec.addr_of == {4: ("127.0.0.1", 5)}
        frames, trailing = tlog_frames(rec.path)
        assert frames == [lpn[0], hb, ack, lpn[1], hb] and trailing == 0
