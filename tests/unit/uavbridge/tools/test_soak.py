"""`uavbridge bench soak`'s figures and verdict (uavbridge.tools.soak) on synthetic samples.
The soak run itself is in tests/e2e/test_soak.py."""

import pytest

from uavbridge.tools import soak


def _sample(t_s, rss, ticks, ages, cpu_us=800.0):
    """A window: its rows' wall latencies ``ticks``, state ages, and ``cpu_us`` of this
    process's CPU time per row (``cpu_s`` over ``cpu_rows``, as soak.Window counts them)."""
    return {"t_s": t_s, "rss_mib": rss, "sitl_rss_mib": 40.0, "ticks_us": ticks, "ages_ms": ages, "bus_us": [500.0],
            "rows": len(ticks), "cpu_rows": len(ticks), "cpu_s": cpu_us * len(ticks) / 1e6}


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
    creep = [_sample(10.0 * k, 300.0, [1000.0 * (1 + k)] * 50, [100.0 * (1 + k // 5)] * 50, 800.0 * (1 + k))
             for k in range(10)]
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


def test_tick_verdict_is_the_cpu_per_tick_not_the_wall_latency():
    """A load swing (the machine busier at the end: every tick's wall latency, p99 included,
    three times longer, the work per tick the same) passes; a per-tick cost that grows (the
    same wall latencies, 2x the CPU per tick at the end: a leak scanned every tick) fails."""
    def run(wall_end, cpu_end):
        ss = [_sample(10.0 * k, 300.0, [900.0] * 45 + [(wall_end if k >= 8 else 1.0) * 4000.0] * 5, [100.0] * 50,
                      800.0 * (cpu_end if k >= 8 else 1.0)) for k in range(10)]
        return soak.edge_figures(ss)

    swing = run(wall_end=3.0, cpu_end=1.0)
    assert swing["ratios"]["tick_p99_us"] > 2.5 and swing["ratios"]["tick_cpu_us"] == pytest.approx(1.0)
    assert swing["start"]["tick_cpu_us"] == pytest.approx(800.0)  # CPU seconds over rows, pooled
    v = soak.verdict(swing)
    assert v["tick_ok"] and v["pass"]
    leak = run(wall_end=1.0, cpu_end=2.0)
    assert leak["ratios"]["tick_p99_us"] == pytest.approx(1.0) and leak["ratios"]["tick_cpu_us"] == pytest.approx(2.0)
    v = soak.verdict(leak)
    assert not v["tick_ok"] and not v["pass"] and v["rss_ok"] and v["state_age_ok"]
    # pooled: the end's two windows, 50 rows at 800 us and 150 at 1200 us
    mixed = [_sample(10.0 * k, 300.0, [900.0] * 50, [100.0] * 50) for k in range(10)]
    mixed[9] = _sample(90.0, 300.0, [900.0] * 150, [100.0] * 150, 1200.0)
    assert soak.edge_figures(mixed)["end"]["tick_cpu_us"] == pytest.approx(1100.0)
    # no CPU time recorded: no evidence, no pass
    blind = [{k: v for k, v in smp.items() if k != "cpu_s"} for smp in mixed]
    assert not soak.verdict(soak.edge_figures(blind))["tick_ok"]


def test_window_counts_cpu_between_rows_in_flight_only():
    """soak.Window: the CPU time from one step row to the next, over the rows, while they come
    less than ROW_GAP_S apart and both are past the flight's first WARMUP_STEPS; across a gap
    (a flight landed, the next one starting: a SITL process to start, work that no tick does)
    and in a flight's first steps nothing counts; a window taken keeps the last row."""
    w = soak.Window()
    k = soak.WARMUP_STEPS

    def row(step):
        return {"tick_us": 900.0, "max_state_age_ms": 100.0, "step": step}

    w.add_row(row(k), 10.0, 100.0)  # the first row: nothing before it to count
    w.add_row(row(k), 10.002, 100.1)
    w.add_row(row(k + 1), 10.005, 100.2)
    taken = w.take()
    assert (taken.cpu_rows, taken.ticks_us, taken.ages_ms) == (2, [900.0] * 3, [100.0] * 3)
    assert taken.cpu_s == pytest.approx(0.005)
    w.add_row(row(k + 2), 10.006, 100.3)  # after the take: counted from the last row before it
    w.add_row(row(k + 3), 13.0, 100.3 + soak.ROW_GAP_S)  # after a gap: the between-flights CPU stays out
    w.add_row(row(k + 4), 13.001, 100.4 + soak.ROW_GAP_S)
    taken = w.take()
    assert taken.cpu_rows == 2 and taken.cpu_s == pytest.approx(0.002)
    assert (w.cpu_rows, w.cpu_s, w.ticks_us) == (0, 0.0, [])
    # a new flight's first steps (its start costs more than its ticks) stay out too
    w.add_row(row(k - 1), 13.05, 100.5 + soak.ROW_GAP_S)
    w.add_row(row(k), 13.1, 100.6 + soak.ROW_GAP_S)
    w.add_row(row(k), 13.101, 100.7 + soak.ROW_GAP_S)
    taken = w.take()
    assert taken.cpu_rows == 1 and taken.cpu_s == pytest.approx(0.001)
