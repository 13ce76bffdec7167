"""``softfuse sim``'s latency figures (orchestration.sim_command.Latencies): the percentiles
and the maxima of what it heard, and the longest silence between estimates, which a stall of
the router or the machine leaves and the percentiles hide."""

from __future__ import annotations

import pytest

from conftest import FakeTime
from orchestration.sim_command import Latencies
from schemas import PressureCommand


def test_a_stall_shows_as_the_longest_silence_and_the_maxima():
    t = FakeTime()
    lat = Latencies(clock=t.clock)
    ms = 1_000_000
    for k in range(200):                      # 100 Hz, acquired 2 ms before each estimate
        t.now = 0.01 * k + (0.8 if k >= 100 else 0.0)   # heard 0.8 s late from k = 100 on
        stamp = int(t.now * 1e9)
        lat.on_estimate(stamp - 1 * ms, stamp - 2 * ms, stamp)
        lat.on_applied("segment/1/valves/applied",
                       PressureCommand(t_ns=stamp + 3 * ms, pressure_pa=(0.0, 0.0, 0.0),
                                       t_source_ns=stamp - 2 * ms))
    figures = lat.percentiles(lag_ms=None)
    assert figures["estimate_silence_max"] == pytest.approx(810.0)
    assert figures["estimate_p99"] == pytest.approx(2.0)
    assert figures["estimate_max"] == pytest.approx(2.0)
    assert figures["command_p50"] == pytest.approx(5.0)
    assert "estimate_beyond_lag_p50" not in figures


def test_nothing_heard_reports_nothing():
    assert Latencies().percentiles(lag_ms=5.0) == {}
