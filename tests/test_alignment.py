"""Alignment with crafted time stamps: interpolation, gaps, late, duplicated, out-of-order."""

from __future__ import annotations

import math

import pytest

from model.dynamics import static_torque_balance
from model.parameters import NOMINAL
from services.fusion.alignment import Channel
from services.fusion.core import FusionCore, FusionSettings, SensorSettings


def test_interpolates_between_bracketing_samples():
    ch = Channel("wire", max_gap_s=0.05)
    for t, v in [(1.00, 0.10), (1.01, 0.20), (1.02, 0.40)]:
        ch.add(t, (v,), -math.inf)
    value, stamp = ch.at(1.015)
    assert value[0] == pytest.approx(0.30)
    assert stamp == 1.02
    assert ch.at(1.00)[0] == (0.10,)


def test_no_bracketing_sample_means_absent_never_stale():
    ch = Channel("wire", max_gap_s=0.05)
    ch.add(1.00, (0.1,), -math.inf)
    ch.add(1.01, (0.2,), -math.inf)
    assert ch.at(1.02) is None  # newer than every sample: no extrapolation
    assert ch.at(0.99) is None  # older than every sample
    ch.add(1.20, (0.9,), -math.inf)  # a 190 ms gap
    assert ch.at(1.10) is None


def test_duplicates_out_of_order_and_late_are_counted():
    ch = Channel("imu", max_gap_s=0.05)
    ch.add(1.00, (1.0,), -math.inf)
    ch.add(1.02, (3.0,), -math.inf)
    ch.add(1.01, (2.0,), -math.inf)  # out of order: sorted in
    ch.add(1.02, (3.0,), -math.inf)  # duplicate: dropped
    ch.add(0.95, (0.5,), estimated_up_to_s=1.0)  # late: the estimate at 1.0 is already out
    assert ch.times == [0.95, 1.00, 1.01, 1.02]
    assert ch.stats.out_of_order == 2 and ch.stats.duplicated == 1 and ch.stats.late == 1
    assert ch.at(1.005)[0][0] == pytest.approx(1.5)


def test_history_is_bounded():
    ch = Channel("imu", max_gap_s=0.05, history_s=1.0)
    for k in range(1000):
        ch.add(k * 0.01, (float(k),), -math.inf)
    assert ch.times[0] >= 9.99 - 1.0 - 1e-9
    assert len(ch.times) <= 101


def test_frozen_reading_is_detected():
    ch = Channel("wire", max_gap_s=0.05)
    for k in range(10):
        ch.add(k * 0.01, (0.01 * k,), -math.inf)
    assert ch.frozen_for_s(0.09) == 0.0
    for k in range(10, 40):
        ch.add(k * 0.01, (0.09,), -math.inf)
    assert ch.frozen_for_s(0.39) == pytest.approx(0.30)


def _core(estimator: str = "ekf", **sensors) -> FusionCore:
    settings = FusionSettings(
        estimator=estimator,
        sensors={"accel": SensorSettings(std=0.02), "gyro": SensorSettings(use=False, std=0.1),
                 "gyro_rate": SensorSettings(std=0.01, gate_nis=math.inf),
                 "wire": SensorSettings(std=0.02), **sensors},
    )
    return FusionCore(settings=settings)


def test_a_silent_channel_leaves_the_update():
    core = _core()
    hold = (0.0, 0.0, static_torque_balance(0.2, NOMINAL) / NOMINAL.alpha_nm_per_pa)
    for k in range(300):
        t = k * 0.01
        tiny = 1e-6 * (k % 7)  # real readings are never repeated exactly (that is "frozen")
        core.add_imu(t, 0.2 + tiny, 0.2, tiny)
        if t < 1.0:
            core.add_wire(t, 0.2 - tiny)
        core.add_pressure(t, hold)
    core.tick(0.5)
    results = core.tick(0.9)["ekf"]
    assert results.rows["wire"].status == "fused"
    results = core.tick(2.5)["ekf"]
    assert results.rows["wire"].status == "absent"
    assert results.rows["accel"].status == "fused"
    assert results.x[0] == pytest.approx(0.2, abs=0.01)


def test_a_slow_tick_uses_every_sample_since_the_last():
    """One tick after 0.5 s integrates the 50 gyro-rate samples in between, not just one.

    The kinematic KF: the rate here comes without the pressure that would explain it."""
    weightless = {"accel": SensorSettings(std=1e3), "wire": SensorSettings(use=False, std=1.0)}
    core = _core("kf", **weightless)
    for k in range(200):
        t = k * 0.01
        rate = (0.4 if 0.5 <= t < 1.0 else 0.0) + 1e-6 * (k % 7)
        core.add_imu(t, 1e-6 * (k % 5), 0.0, rate)
        core.add_pressure(t, (0.0, 0.0, 0.0))
    core.tick(0.5)
    fast = _core("kf", **weightless)
    for k in range(200):
        t = k * 0.01
        fast.add_imu(t, 1e-6 * (k % 5), 0.0, (0.4 if 0.5 <= t < 1.0 else 0.0) + 1e-6 * (k % 7))
        fast.add_pressure(t, (0.0, 0.0, 0.0))
    fast.tick(0.5)
    slow_result = core.tick(1.0)["kf"]
    for k in range(51, 101):
        fast_result = fast.tick(k * 0.01)["kf"]
    assert slow_result.x[0] == pytest.approx(fast_result.x[0], rel=1e-9)
    assert slow_result.x[0] > 0.15  # about 0.4 rad/s for 0.5 s


def _core_fed_for_1_s() -> FusionCore:
    """Imu at 100 Hz (1 ms after each 10 ms), wire 2 ms after, pressure on the 10 ms; the last
    bit of each reading varies, as real readings do."""
    core = _core()
    for k in range(100):
        tiny = 1e-6 * (k % 7)
        core.add_imu(k * 0.01 + 0.001, 0.1 + tiny, 0.1, tiny)
        core.add_wire(k * 0.01 + 0.002, 0.1 + tiny)
        core.add_pressure(k * 0.01, (0.0, 0.0, 0.0))
    return core


def test_stamps_newest_sample_used():
    core = _core_fed_for_1_s()
    core.tick(0.5)
    result = core.tick(0.505)["ekf"]
    assert result.t_newest_sample_s == pytest.approx(0.512)


def test_an_estimate_with_no_new_sample_keeps_the_age_of_the_last_one():
    core = _core_fed_for_1_s()
    core.tick(0.5)
    core.tick(0.98)  # the last samples bracketing a tick
    used = core.tick(0.99)["ekf"].t_newest_sample_s
    # every channel quiet for 2 s: predictions only, and they say how old their data is
    quiet = core.tick(3.0)["ekf"]
    assert not any(r.status == "fused" for r in quiet.rows.values())
    assert quiet.t_newest_sample_s == used
    assert 0.98 < used <= 1.0


def test_a_frozen_channel_is_rejected_within_its_window():
    core = _core()
    status = {}
    for k in range(300):
        t = k * 0.01
        tiny = 1e-6 * (k % 7)
        core.add_imu(t, 0.2 + tiny, 0.2, tiny)
        core.add_wire(t, 0.2 + tiny if t < 1.0 else 0.2 + 2e-6)  # stuck from 1.0 s on
        core.add_pressure(t, (0.0, 0.0, 0.0))
        if k >= 5:
            result = core.tick(t - 0.03).get("ekf")
            if result is not None:
                status[round(t - 0.03, 2)] = result.rows["wire"].status
    assert status[0.9] == "fused"
    assert status[1.2] == "fused"  # frozen for 0.2 s: not yet
    assert status[1.3] == "rejected"  # frozen for 0.3 s > 0.25 s


def test_a_filter_that_lost_the_joint_reacquires_it():
    """Start far off (as after a bad model or a bump): the gates reject the truth, then after
    reacquire_after_s the filter restarts from the measurements instead of staying lost."""
    core = _core()
    hold = (0.0, 0.0, static_torque_balance(0.4, NOMINAL) / NOMINAL.alpha_nm_per_pa)
    fused_late = False
    for k in range(400):
        t = k * 0.01
        tiny = 1e-6 * (k % 7)
        core.add_imu(t, 0.4 + tiny, 0.4, tiny)
        core.add_wire(t, 0.4 - tiny)
        core.add_pressure(t, hold)
        if k == 5:
            core.tick(t - 0.03)
            core.estimators["ekf"].x = [-0.5, 0.0]  # lost
            core.estimators["ekf"].P = [[1e-6, 0.0], [0.0, 1e-6]]
        elif k > 5:
            result = core.tick(t - 0.03)["ekf"]
            if t > 2.0:
                fused_late = result.rows["accel"].status == "fused"
    assert core.reacquisitions == 1
    assert fused_late
    assert core.estimators["ekf"].x[0] == pytest.approx(0.4, abs=0.01)
