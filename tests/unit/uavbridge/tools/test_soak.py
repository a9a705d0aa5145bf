"""`uavbridge bench soak`'s figures and verdict (uavbridge.tools.soak) on synthetic samples.
The soak run itself is in tests/e2e/test_soak.py."""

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
