"""Valve safety for any input: hypothesis drives arbitrary command streams through the logic."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from schemas import ValveState
from services.valves.safety import ValveSafety, ValveSafetyConfig

CONFIG = ValveSafetyConfig()
P_MAX = CONFIG.p_max_pa
PERIOD = 0.01  # the service's loop period in these tests

anything = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-1e7, max_value=1e7),
    st.sampled_from([0.0, -0.0, P_MAX, P_MAX * 1.0000001, -1e-300, 1e300]),
)
command = st.tuples(
    st.just("command"),
    st.one_of(st.tuples(anything, anything, anything), st.lists(anything, max_size=5)),
    st.integers(min_value=-5, max_value=5),  # stamp step: negative = out of order, 0 = duplicate
)
event = st.one_of(
    command,
    command,
    command,
    st.tuples(st.just("silence"), st.floats(min_value=0.0, max_value=0.5), st.just(0)),
    st.tuples(st.just("estop"), st.none(), st.just(0)),
    st.tuples(st.just("rearm"), st.none(), st.just(0)),
)


def _run(events, safety=None):
    """Feed events while ticking every PERIOD; yield (time, safety, output, previous)."""
    safety = safety if safety is not None else ValveSafety(CONFIG)
    t = 0.0
    stamp = 1000
    previous = safety.tick(t)
    for kind, payload, step in events:
        if kind == "command":
            stamp += step
            safety.command(t, payload, stamp)
        elif kind == "estop":
            safety.estop("test")
        elif kind == "rearm":
            safety.rearm("test")
        duration = payload if kind == "silence" else PERIOD
        end = t + duration
        while t < end - 1e-12:
            t = min(t + PERIOD, end)
            out = safety.tick(t)
            yield t, safety, out, previous
            previous = out


@settings(max_examples=400, deadline=None)
@given(st.lists(event, max_size=60))
def test_output_is_always_finite_clamped_and_rate_limited(events):
    for _, safety, out, previous in _run(events):
        for v, p in zip(out, previous, strict=True):
            assert math.isfinite(v)
            assert 0.0 <= v <= P_MAX
            if v != 0.0:  # venting to zero may be immediate; every other move is limited
                assert abs(v - p) <= CONFIG.slew_pa_per_s * PERIOD * (1 + 1e-9) + 1e-6
        if safety.state != ValveState.ARMED:
            assert out == (0.0, 0.0, 0.0)


@settings(max_examples=300, deadline=None)
@given(st.lists(event, max_size=40), st.floats(min_value=0.0, max_value=1.0))
def test_silence_vents_within_watchdog_plus_one_period(events, extra):
    safety = ValveSafety(CONFIG)
    for _ in _run(events, safety):
        pass
    last_valid = safety.last_valid_s
    t = safety.last_tick_s or 0.0
    deadline = max(last_valid, t) + CONFIG.watchdog_s + PERIOD
    while t < deadline + extra:
        t += PERIOD
        out = safety.tick(t)
        if t - last_valid > CONFIG.watchdog_s + PERIOD:
            assert out == (0.0, 0.0, 0.0), (t, last_valid)
            assert safety.state != ValveState.ARMED


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(anything, anything, anything), min_size=1, max_size=30))
def test_estop_holds_until_rearm_whatever_follows(commands):
    safety = ValveSafety(CONFIG)
    safety.command(0.0, (1e5, 1e5, 1e5), 1)
    for k in range(10):
        safety.tick(0.01 * k)
    safety.estop("operator")
    assert safety.tick(0.1) == (0.0, 0.0, 0.0)
    for k, c in enumerate(commands):
        safety.command(0.1 + 0.01 * k, c, 100 + k)
        assert safety.tick(0.1 + 0.01 * k) == (0.0, 0.0, 0.0)
        assert safety.state == ValveState.ESTOP
    safety.rearm("operator")
    assert safety.state == ValveState.VENTED
    assert safety.command(1.0, (5e4, 0.0, 0.0), 10_000)
    assert safety.state == ValveState.ARMED


def test_nan_and_stale_commands_are_counted_and_do_not_feed_the_watchdog():
    safety = ValveSafety(CONFIG)
    assert safety.command(0.0, (1e5, 0.0, 0.0), 10)
    assert not safety.command(0.05, (math.nan, 0.0, 0.0), 11)
    assert not safety.command(0.06, (2e5, 0.0, 0.0), 10)  # duplicate stamp
    assert not safety.command(0.07, (2e5, 0.0, 0.0), 9)  # out of order
    assert not safety.command(0.08, (1.0, 2.0), 12)  # wrong length
    assert safety.counters.rejected_nonfinite == 2 and safety.counters.rejected_stale == 2
    safety.tick(0.0)
    assert safety.tick(0.09) != (0.0, 0.0, 0.0)
    assert safety.tick(0.11) == (0.0, 0.0, 0.0)  # 110 ms after the last valid one
    assert "watchdog" in safety.reason


def test_ramps_at_the_slew_rate_and_clamps():
    safety = ValveSafety(CONFIG)
    safety.command(0.0, (1e9, -1e9, 0.5 * P_MAX), 1)
    safety.tick(0.0)
    out = safety.tick(0.01)
    step = CONFIG.slew_pa_per_s * 0.01
    assert out == pytest.approx((step, 0.0, step))
    t = 0.01
    for k in range(2, 40):
        t = 0.01 * k
        safety.command(t, (1e9, -1e9, 0.5 * P_MAX), k)
        out = safety.tick(t)
    assert out == pytest.approx((P_MAX, 0.0, 0.5 * P_MAX))
    assert safety.counters.clamped > 0


def test_shutdown_and_fault_vent_at_once():
    safety = ValveSafety(CONFIG)
    for k in range(30):
        safety.command(0.01 * k, (P_MAX, P_MAX, P_MAX), k + 1)
        safety.tick(0.01 * k)
    assert safety.output_pa[0] > 0
    safety.fault("DAC write failed")
    assert safety.output_pa == (0.0, 0.0, 0.0) and safety.state == ValveState.VENTED
    safety.command(0.5, (P_MAX, 0.0, 0.0), 100)
    safety.tick(0.5)
    safety.tick(0.51)
    safety.shutdown()
    assert safety.output_pa == (0.0, 0.0, 0.0) and safety.reason == "shutdown"


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="p_max_pa"):
        ValveSafetyConfig(p_max_pa=math.nan)
