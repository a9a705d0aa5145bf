"""`uavbridge bench soak`: the long real-time loop's figures and verdict (CI runs 2 minutes
and requires the whole verdict: RSS, tick latency and state age; the 30-minute run is
reported in the issue's note)."""

import json
import subprocess
import sys

import pytest

from uavbridge.tools import soak


def _sample(t_s, rss, ticks, ages):
    return {"t_s": t_s, "rss_mib": rss, "sitl_rss_mib": 40.0, "ticks_us": ticks, "ages_ms": ages, "bus_us": [500.0]}


def test_edges_compare_first_and_last_fifth_and_verdict_catches_growth():
    flat = [_sample(10.0 * k, 300.0, [1000.0] * 50, [100.0] * 50) for k in range(10)]
    e = soak.edge_figures(flat)
    assert e["start"]["samples"] == 2 and e["end"]["samples"] == 2  # t <= 18 s and t >= 72 s of 90 s
    assert e["ratios"]["tick_p99_us"] == pytest.approx(1.0) and soak.verdict(e)["pass"]
    assert soak.rss_slope_mib_h(flat) == pytest.approx(0.0, abs=1e-9)
    leak = [_sample(10.0 * k, 300.0 + 10.0 * k, [1000.0] * 50, [100.0] * 50) for k in range(10)]
    v = soak.verdict(soak.edge_figures(leak))
    assert not v["rss_ok"] and not v["pass"] and v["tick_ok"]
    assert soak.rss_slope_mib_h(leak) == pytest.approx(10.0 * 360.0)  # 10 MiB / 10 s
    creep = [_sample(10.0 * k, 300.0, [1000.0 * (1 + k)] * 50, [100.0 * (1 + k // 5)] * 50) for k in range(10)]
    v = soak.verdict(soak.edge_figures(creep))
    assert v["rss_ok"] and not v["tick_ok"] and not v["state_age_ok"] and not v["pass"]
    # ages in whole periods: 2 % of end rows one period late flips the p99, the mean shows how little
    late = [_sample(10.0 * k, 300.0, [1000.0] * 50, [100.0] * (49 if k >= 8 else 50) + ([200.0] if k >= 8 else []))
            for k in range(10)]
    e = soak.edge_figures(late)
    assert e["start"]["state_age_over_period_frac"] == 0.0 and e["end"]["state_age_over_period_frac"] == 0.02
    assert e["ratios"]["state_age_mean_ms"] == pytest.approx(1.02)
    assert e["ratios"]["state_age_p99_ms"] == pytest.approx(2.0)  # the p99 jumped a whole period ...
    assert soak.verdict(e)["state_age_ok"] and soak.verdict(e)["pass"]  # ... which is no creep
    assert e["end"]["load1"] is None  # (no load recorded in these samples)
    # no rows at all: no evidence, no pass
    empty = [_sample(10.0 * k, 300.0, [], []) for k in range(5)]
    assert not soak.verdict(soak.edge_figures(empty))["pass"]


@pytest.mark.parametrize("flags, msg", [(["--minutes", "0"], "--minutes"), (["--sample-s", "0.1"], "--sample-s"),
                                        (["--scenarios", "nope"], "nope")])
def test_bad_soak_flags_are_one_line(flags, msg):
    p = subprocess.run([sys.executable, "-m", "uavbridge", "bench", "soak", *flags], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("uavbridge: error:")]
    assert len(lines) == 1 and msg in lines[0] and "Traceback" not in p.stderr


@pytest.mark.expensive
def test_two_minute_soak(tmp_path):
    out, png = tmp_path / "soak.json", tmp_path / "soak.png"
    p = subprocess.run([sys.executable, "-m", "uavbridge", "bench", "soak", "--minutes", "2", "--json", str(out),
                        "--plot", str(png)], capture_output=True, text=True, timeout=280)
    r = json.loads(out.read_text())
    assert p.returncode == (0 if r["verdict"]["pass"] else 1), p.stderr[-2000:]
    assert "Traceback" not in p.stderr
    assert p.stderr.count("[soak ") == len(r["samples"]) >= 10  # a progress line per ~10 s sample
    assert "verdict:" in p.stdout and "end/start" in p.stdout
    assert png.stat().st_size > 10_000
    assert len(r["flights"]) >= 2 and any(f["outcome"] == "success" for f in r["flights"])
    assert all(f["inter_vehicle_collisions"] == 0 for f in r["flights"])
    st, en, v = r["start"], r["end"], r["verdict"]
    for k in ("rss_mib", "tick_p99_us", "state_age_p99_ms", "state_age_max_ms"):
        assert st[k] > 0 and en[k] > 0, k
    assert r["ratios"]["rss_mib"] == pytest.approx(en["rss_mib"] / st["rss_mib"])
    assert set(v) >= {"rss_ok", "tick_ok", "state_age_ok", "pass"}
    assert v["pass"] == (v["rss_ok"] and v["tick_ok"] and v["state_age_ok"])
    assert v["rss_ok"] == (en["rss_mib"] - st["rss_mib"] < 0.1 * st["rss_mib"] + 20.0)
    # two minutes can show warm-up, never a leak of this size
    assert v["rss_ok"], (st["rss_mib"], en["rss_mib"])
    # nor creep: soak.verdict's own end/start ratios (p99 tick latency, mean state age)
    ra = r["ratios"]
    assert v["tick_ok"], ("tick p99 end/start", ra["tick_p99_us"], st["tick_p99_us"], en["tick_p99_us"],
                          "load1", st.get("load1"), en.get("load1"))
    assert v["state_age_ok"], ("state age mean end/start", ra["state_age_mean_ms"], st["state_age_mean_ms"],
                               en["state_age_mean_ms"], "load1", st.get("load1"), en.get("load1"))
    assert v["pass"] and p.returncode == 0
    assert r["rss_slope_mib_h"] is not None
