"""Latency figures count every step: a missed deadline enters the percentiles as the deadline itself."""

from __future__ import annotations

import numpy as np
import pytest

from deploy.run.ground import latency_ms_text, latency_stats


def test_misses_enter_the_percentiles_as_the_deadline_and_are_flagged():
    lat = np.full(1000, 0.001)
    lat[:15] = np.nan  # 1.5 % missed: the p99 falls on a miss
    stats = latency_stats(lat, 0.01)
    assert stats["steps"] == 1000 and stats["deadline_misses"] == 15
    assert stats["latency_ms_p50"] == pytest.approx(1.0) and not stats["p50_is_miss"]
    assert stats["latency_ms_p99"] == pytest.approx(10.0) and stats["p99_is_miss"]
    assert stats["latency_ms_max"] == pytest.approx(10.0)
    assert latency_ms_text(stats, "p99") == "≥ 10.000 ms" and latency_ms_text(stats, "p50") == "1.000 ms"


def test_with_no_miss_the_percentiles_are_the_steps_own():
    lat = np.linspace(0.001, 0.002, 1001)
    stats = latency_stats(lat, 0.01)
    assert stats["deadline_misses"] == 0 and not stats["p99_is_miss"]
    assert 1e-3 * stats["latency_ms_p99"] in lat  # inverted CDF: a value some step took, not an interpolation
    assert stats["latency_ms_p99"] == pytest.approx(1.99, abs=1e-3)
