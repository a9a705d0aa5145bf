"""`uavbridge bench soak`: the long real-time loop's figures and verdict (CI runs 2 minutes
and requires the whole verdict: RSS, CPU time per tick and state age; the 30-minute run is
reported in the issue's note). The tick is judged by its CPU time, which a load swing of the
machine does not move (its wall latency, which it does, is reported only). The figures and
verdict on synthetic samples: tests/unit/uavbridge/tools/test_soak.py."""

import json
import subprocess
import sys

import pytest


@pytest.mark.parametrize("flags, msg", [(["--minutes", "0"], "--minutes"), (["--sample-s", "0.1"], "--sample-s"),
                                        (["--scenarios", "nope"], "nope")])
def test_bad_soak_flags_are_one_line(flags, msg):
    p = subprocess.run([sys.executable, "-m", "uavbridge", "bench", "soak", *flags], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("uavbridge: error:")]
    assert len(lines) == 1 and msg in lines[0] and "Traceback" not in p.stderr


@pytest.mark.expensive
@pytest.mark.timeout(1200)  # two minutes by design; plotting and start-up ~20 s more on a loaded box
def test_two_minute_soak(tmp_path):
    out, png = tmp_path / "soak.json", tmp_path / "soak.png"
    p = subprocess.run([sys.executable, "-m", "uavbridge", "bench", "soak", "--minutes", "2", "--json", str(out),
                        "--plot", str(png)], capture_output=True, text=True, timeout=900)
    r = json.loads(out.read_text())
    assert p.returncode == (0 if r["verdict"]["pass"] else 1), p.stderr[-2000:]
    assert "Traceback" not in p.stderr
    assert p.stderr.count("[soak ") == len(r["samples"]) >= 10  # a progress line per ~10 s sample
    assert "verdict:" in p.stdout and "end/start" in p.stdout
    assert png.stat().st_size > 10_000
    assert len(r["flights"]) >= 2 and any(f["outcome"] == "success" for f in r["flights"])
    assert all(f["inter_vehicle_collisions"] == 0 for f in r["flights"])
    st, en, v = r["start"], r["end"], r["verdict"]
    for k in ("rss_mib", "tick_cpu_us", "tick_p99_us", "state_age_p99_ms", "state_age_max_ms"):
        assert st[k] > 0 and en[k] > 0, k
    assert r["ratios"]["rss_mib"] == pytest.approx(en["rss_mib"] / st["rss_mib"])
    assert set(v) >= {"rss_ok", "tick_ok", "state_age_ok", "pass"}
    assert v["pass"] == (v["rss_ok"] and v["tick_ok"] and v["state_age_ok"])
    assert v["rss_ok"] == (en["rss_mib"] - st["rss_mib"] < 0.1 * st["rss_mib"] + 20.0)
    # two minutes can show warm-up, never a leak of this size
    assert v["rss_ok"], (st["rss_mib"], en["rss_mib"])
    # nor creep: soak.verdict's own end/start ratios (CPU time per tick, mean state age)
    ra = r["ratios"]
    assert v["tick_ok"] == (ra["tick_cpu_us"] < 1.5)
    assert v["tick_ok"], ("tick CPU end/start", ra["tick_cpu_us"], st["tick_cpu_us"], en["tick_cpu_us"],
                          "p99 wall", ra["tick_p99_us"], "load1", st.get("load1"), en.get("load1"))
    assert v["state_age_ok"], ("state age mean end/start", ra["state_age_mean_ms"], st["state_age_mean_ms"],
                               en["state_age_mean_ms"], "load1", st.get("load1"), en.get("load1"))
    assert v["pass"] and p.returncode == 0
    assert r["rss_slope_mib_h"] is not None
