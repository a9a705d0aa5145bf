"""`uavbridge bench runtime --vehicles LIST`: its flags and its baseline fail as one line;
the table prints a row per size and tree (the flights themselves are the bench's, not a test's)."""

import subprocess
import sys

import pytest

from uavbridge.errors import UserError
from uavbridge.tools import scaling_bench as SB


def test_sizes_parse_and_bad_lists_are_one_line_errors():
    assert SB.parse_sizes("6,12,24,48") == [6, 12, 24, 48]
    assert SB.parse_sizes("12") == [12]
    for bad in ("", "6,x", "1,6", "6,251", ",,"):
        with pytest.raises(UserError) as e:
            SB.parse_sizes(bad)
        assert "\n" not in str(e.value) and "--vehicles" in str(e.value)


def test_an_unknown_baseline_revision_is_one_line_and_no_traceback():
    p = subprocess.run([sys.executable, "-m", "uavbridge", "bench", "runtime", "--vehicles", "6", "--seconds", "1",
                        "--baseline-rev", "no-such-rev-0000"], capture_output=True, text=True, timeout=120)
    assert p.returncode != 0
    assert "Traceback" not in p.stderr
    err = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and "no-such-rev-0000" in err[0], p.stderr


def test_several_baselines_are_named_by_their_revisions():
    assert SB.baseline_names("5e26b5d") == [("baseline", "5e26b5d")]
    assert SB.baseline_names("5e26b5d, a443c44") == [("5e26b5d", "5e26b5d"), ("a443c44", "a443c44")]
    for bad in ("", ",", "a443c44,a443c44"):
        with pytest.raises(UserError) as e:
            SB.baseline_names(bad)
        assert "\n" not in str(e.value) and "--baseline-rev" in str(e.value)
    lines = SB.table([{"vehicles": 6, "5e26b5d": {"lockstep": {}, "realtime": {}},
                       "a443c44": {"lockstep": {}, "realtime": {}}, "this": {"lockstep": {}, "realtime": {}}}],
                     ["5e26b5d", "a443c44", "this"])
    assert [ln.split()[1] for ln in lines[1:]] == ["5e26b5d", "a443c44", "this"]


def test_table_has_a_row_per_size_and_tree_and_shows_errors():
    ok = {"lockstep": {"steps_per_s": 412.0, "cpu_ms_per_step": 2.4},
          "realtime": {"cpu_pct_one_core": 21.5, "tick_p50_ms": 0.8, "tick_p99_ms": 3.9}}
    rows = [{"vehicles": 6, "baseline": ok, "this": ok},
            {"vehicles": 48, "baseline": {"lockstep": {"error": "timed out"}, "realtime": ok["realtime"]}, "this": ok}]
    lines = SB.table(rows, ["baseline", "this"])
    assert len(lines) == 5
    assert lines[1].split()[:3] == ["6", "baseline", "412.0"] and lines[2].split()[-1] == "3.90"
    assert "(lockstep: timed out)" in lines[3]
    assert lines[3].split()[2] == "error" and "3.90" in lines[3] and lines[4].split()[:2] == ["48", "this"]
