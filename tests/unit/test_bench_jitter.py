"""The latency-floor arithmetic of bench/jitter.py (the measurement itself is a benchmark, not a test)."""

import pytest

from bench.jitter import floor_fraction, floor_percentile, summarise_gaps


def test_floor_fraction_counts_only_the_part_of_each_gap_past_the_deadline():
    # 10 s, one 100 ms gap: frames arriving in its first 80 ms wait > 20 ms -> 0.8 % of frames.
    assert floor_fraction([0.1], 10.0, 0.02) == pytest.approx(0.008)
    assert floor_fraction([0.01, 0.015], 10.0, 0.02) == 0.0
    assert floor_fraction([0.1, 0.05], 10.0, 0.0) == pytest.approx(0.015)


def test_floor_percentile_is_the_wait_exceeded_by_one_frame_in_a_hundred():
    # 1 s with one 50 ms gap: 5 % of frames wait; the p99 wait is 50 - 10 = 40 ms (1 % of frames wait longer).
    assert floor_percentile([0.05], 1.0, 99.0) == pytest.approx(0.04, abs=1e-6)
    # Gaps covering under 1 % of the time cannot move the p99.
    assert floor_percentile([0.005], 1.0, 99.0) == 0.0
    # A longer stall raises it; the bound never exceeds the longest gap.
    assert floor_percentile([0.05, 0.2], 1.0, 99.0) > floor_percentile([0.05], 1.0, 99.0)
    assert floor_percentile([0.05, 0.2], 1.0, 99.0) <= 0.2


def test_summary_per_cpu_and_gaps_on_both_cpus_at_once():
    raw = {"seconds": 2.0, "steal_s": 0.1, "gaps": {"1": [(1.0, 1.003)], "0": [(0.5, 0.6), (1.0, 1.003)]}}
    s = summarise_gaps(raw, deadline_ms=20.0)
    assert list(s["per_cpu"]) == ["0", "1"]
    assert s["per_cpu"]["0"]["gaps_over_20ms"] == 1 and s["per_cpu"]["0"]["max_gap_ms"] == 100.0
    assert s["per_cpu"]["0"]["frames_over_deadline_pct"] == pytest.approx(4.0)
    assert s["per_cpu"]["1"]["gaps_over_20ms"] == 0 and s["per_cpu"]["1"]["implied_p99_ms"] == 0.0
    assert s["long_gaps_on_all_cpus_at_once"] == 0
