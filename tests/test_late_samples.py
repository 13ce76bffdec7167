"""Estimating at the newest sample: late and out-of-order samples are replayed into the
committed estimate (services.fusion.core ``_replay_late``), samples too old for the history are
dropped and counted, and the prediction to now leaves nothing behind."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from model.dynamics import static_torque_balance
from model.parameters import NOMINAL
from services.fusion.core import (
    MIN_SUBSTEP_S,
    FusionCore,
    FusionSettings,
    ModelCorrection,
    SensorSettings,
)

PERIOD_S = 0.01


def _settings() -> FusionSettings:
    # spikes are not looked for: a sample held back changes which neighbours the spike check
    # of the next one sees (a separate matter); everything else is the default
    no_spikes = {"spike_sigmas": 0.0}
    return FusionSettings(
        estimator="rekf", pressure_spike_sigmas=0.0,
        sensors={"accel": SensorSettings(std=0.02, frozen_s=0.08, **no_spikes),
                 "gyro": SensorSettings(use=False, std=0.02),
                 "gyro_rate": SensorSettings(std=0.003, gate_nis=math.inf, frozen_s=0.08,
                                             **no_spikes),
                 "wire": SensorSettings(std=0.12, **no_spikes)})


def _samples(duration_s: float = 1.2) -> list[tuple[float, str, float, tuple[float, ...]]]:
    """(arrival, channel, stamp, value) of a joint swinging about 0.2 rad: the IMU on the
    10 ms, the wire 3 ms after it, the pressures 6 ms after; each arrives 1 ms after its
    stamp, with the noise of a real reading (seeded)."""
    rng = np.random.default_rng(7)
    hold = static_torque_balance(0.2, NOMINAL) / NOMINAL.alpha_nm_per_pa
    out = []
    for k in range(int(round(duration_s / PERIOD_S))):
        t = k * PERIOD_S
        q = 0.2 + 0.05 * math.sin(2.0 * math.pi * 0.7 * t)
        w = 0.05 * 2.0 * math.pi * 0.7 * math.cos(2.0 * math.pi * 0.7 * t)
        n = rng.normal(size=5)
        out.append((t + 0.001, "imu", t, (q + 0.01 * n[0], q, w + 0.002 * n[1], 0.0)))
        tw = t + 0.003
        qw = 0.2 + 0.05 * math.sin(2.0 * math.pi * 0.7 * (tw - 0.1))
        out.append((tw + 0.001, "wire", tw, (qw + 0.001 * n[2],)))
        tp = t + 0.006
        out.append((tp + 0.001, "pressure", tp, (50.0 * n[3], 50.0 * n[4], hold + 20.0 * n[0])))
    return out


def _feed(core: FusionCore, channel: str, stamp: float, value: tuple[float, ...]) -> None:
    if channel == "imu":
        core.add_imu(stamp, *value)
    elif channel == "wire":
        core.add_wire(stamp, value[0])
    else:
        core.add_pressure(stamp, value)


def _run(samples, until_s: float = 1.15) -> tuple[FusionCore, dict[float, tuple]]:
    """Feed the samples in arrival order and tick at now (lag 0) every 10 ms; the
    estimates by tick time."""
    core = FusionCore(settings=_settings())
    samples = sorted(samples, key=lambda s: s[0])
    estimates = {}
    i = 0
    for m in range(1, int(round(until_s / PERIOD_S)) + 1):
        now = m * PERIOD_S + 0.0005
        while i < len(samples) and samples[i][0] <= now:
            _feed(core, *samples[i][1:])
            i += 1
        result = core.tick(now).get("rekf")
        if result is not None:
            rows = {name: (r.status, r.innovation) for name, r in result.rows.items()}
            estimates[round(now, 4)] = (result.x, result.P, rows)
    return core, estimates


def _delayed(samples, which, arrival_s: float):
    """The samples with those that ``which(channel, stamp)`` picks arriving at arrival_s."""
    return [(arrival_s if which(c, t) else a, c, t, v) for a, c, t, v in samples]


def _assert_same_after(on_time, late, t_from_s: float) -> None:
    (core_a, est_a), (core_b, est_b) = on_time, late
    compared = 0
    for t, (x, p, rows) in est_a.items():
        if t < t_from_s:
            continue
        xb, pb, rows_b = est_b[t]
        assert xb == pytest.approx(x, abs=1e-9, rel=0.0)
        assert np.ravel(pb) == pytest.approx(np.ravel(p), abs=1e-12, rel=1e-9)
        # the rows published with it are the replayed ones, not those from before the replay
        assert rows_b.keys() == rows.keys(), t
        for name, (status, innovation) in rows.items():
            assert rows_b[name][0] == status, (t, name)
            assert rows_b[name][1] == pytest.approx(innovation, abs=1e-9, rel=0.0), (t, name)
        compared += 1
    assert compared > 30
    a, b = core_a.estimators["rekf"], core_b.estimators["rekf"]
    assert b.x == pytest.approx(a.x, abs=1e-9, rel=0.0)


def test_an_out_of_order_wire_sample_is_replayed_as_if_on_time():
    samples = _samples()
    on_time = _run(samples)
    late = _run(_delayed(samples, lambda c, t: c == "wire" and abs(t - 0.503) < 1e-9, 0.58))
    core = late[0]
    assert core.counters()["late.wire"] == 1
    assert core.counters()["out_of_order.wire"] == 1
    assert core.counters()["replayed"] == 1
    assert core.counters()["late_dropped.wire"] == 0
    # before it came, the estimate had used the wire interpolated across the gap: not the same
    x_before, _, _ = late[1][0.5705]
    assert x_before[0] != pytest.approx(on_time[1][0.5705][0][0], abs=1e-9, rel=0.0)
    _assert_same_after(on_time, late, 0.5805)


def test_late_imu_and_pressure_samples_are_replayed_as_if_on_time():
    samples = _samples()
    on_time = _run(samples)
    late = _run(_delayed(samples, lambda c, t: (c == "imu" and abs(t - 0.41) < 1e-9)
                         or (c == "pressure" and abs(t - 0.446) < 1e-9), 0.52))
    counters = late[0].counters()
    assert counters["late.imu"] == 1 and counters["late.pressure"] == 1
    assert counters["replayed"] == 1  # both before one tick: one replay from the older
    _assert_same_after(on_time, late, 0.5205)


def test_a_delayed_burst_is_replayed_as_if_on_time():
    """The wire silent for 120 ms (longer than commit_wait_s: the estimate went on without
    it), then its samples all at once, in order."""
    samples = _samples()
    on_time = _run(samples)
    late = _run(_delayed(samples, lambda c, t: c == "wire" and 0.60 < t < 0.72, 0.7235))
    counters = late[0].counters()
    assert counters["late.wire"] >= 6  # older than the committed estimate when they came
    assert counters["out_of_order.wire"] == 0
    assert counters["late_dropped.wire"] == 0
    _assert_same_after(on_time, late, 0.7305)


def test_a_sample_older_than_the_history_is_dropped_and_counted():
    samples = _samples()
    missing = [s for s in samples if not (s[1] == "wire" and abs(s[2] - 0.203) < 1e-9)]
    without = _run(missing)
    late = _run(_delayed(samples, lambda c, t: c == "wire" and abs(t - 0.203) < 1e-9, 0.9))
    counters = late[0].counters()
    assert counters["late_dropped.wire"] == 1
    assert counters["replayed"] == 0
    # left out: the estimate is the one that never had it
    _assert_same_after(without, late, 0.3)


def test_the_prediction_to_now_leaves_nothing_behind():
    """A tick at now predicts past the committed time through the newest samples; later ticks
    commit from where the committed estimate was, as if that prediction never was."""
    samples = sorted(_samples(), key=lambda s: s[0])
    ahead = FusionCore(settings=_settings())  # ticks as the samples come: predicts each time
    behind = FusionCore(settings=_settings())  # every sample in before it ticks: commits only
    for _, c, t, v in samples:
        if t <= 0.5:
            _feed(behind, c, t, v)
    i = 0
    while samples[i][0] <= 0.05:
        _feed(ahead, *samples[i][1:])
        i += 1
    for core in (ahead, behind):
        core.tick(0.04)  # both start there (the IMU's 0.04 is the newest sample of a channel)
    ticks = [round(0.05 + m * PERIOD_S, 4) for m in range(45)]  # 0.05 ... 0.49
    predicted = 0
    for t_s in ticks:
        while i < len(samples) and samples[i][0] <= t_s:
            _feed(ahead, *samples[i][1:])
            i += 1
        ahead.tick(t_s)
        behind.tick(t_s)
        predicted += ahead.t_s < t_s
        assert behind.t_s == t_s
    assert predicted > 40  # the samples past each tick came after it
    while i < len(samples) and samples[i][2] <= 0.5:
        _feed(ahead, *samples[i][1:])
        i += 1
    last_ahead, last_behind = ahead.tick(0.4905)["rekf"], behind.tick(0.4905)["rekf"]
    assert ahead.t_s == behind.t_s == 0.49  # committed on the grid, read at 0.4905 from there
    assert last_ahead.x == pytest.approx(last_behind.x, abs=1e-12, rel=0.0)
    assert np.ravel(last_ahead.P) == pytest.approx(np.ravel(last_behind.P), abs=1e-15, rel=1e-12)


def test_the_estimate_is_at_now_and_uses_the_newest_sample():
    core, _ = _run(_samples(), until_s=0.5)
    # the last tick at 0.5005: the IMU's 0.50 came at 0.501, so the newest is the wire's 0.493
    result = core.tick(0.5015)["rekf"]
    assert result.t_s == 0.5015
    newest_imu = core.channels["imu"].times[-1]
    assert result.t_newest_sample_s == max(newest_imu, core.channels["wire"].times[-1])
    # committed on the 10 ms grid only as far as every channel has come
    assert core.t_s <= min(core.channels[c].times[-1] for c in ("imu", "wire", "pressure"))
    assert core.t_s < 0.5


def _published_sigmas(imu_offset_s: float) -> np.ndarray:
    """sigma(theta) of the estimates published at now over 1-3 s, with the IMU stamped
    ``imu_offset_s`` after the 10 ms grid."""
    samples = sorted(((a + imu_offset_s, c, s + imu_offset_s, v) if c == "imu" else (a, c, s, v)
                      for a, c, s, v in _samples(3.0)), key=lambda x: x[0])
    core = FusionCore(settings=_settings())
    i, sigmas = 0, []
    for m in range(1, 295):
        now = m * PERIOD_S + 0.0035
        while i < len(samples) and samples[i][0] <= now:
            _feed(core, *samples[i][1:])
            i += 1
        r = core.tick(now).get("rekf")
        if r is not None and now > 1.0:
            sigmas.append(math.sqrt(r.P[0][0]))
    return np.array(sigmas)


def test_a_sample_just_after_the_grid_does_not_loosen_the_published_estimate():
    """The prediction to now fuses newer samples at their stamps, in steps as short as those
    make them (0.1 ms here); such steps do not teach the process-noise matching, whose
    windows are in committed steps: before, a 0.1 ms step made one innovation count as a
    window's and the published sigma(theta) went from 2.1 to 8.7 mrad."""
    near, far = _published_sigmas(0.0001), _published_sigmas(0.002)
    assert np.median(near) <= 1.2 * np.median(far)


def _stalled_run(seed: int, duration_s: float = 20.0):
    """The default fusion on a 0.7 Hz swing (the pressures hold the mean: the model is off,
    so its learnt correction carries the gyro's outages), through a process's life under
    load: up to seven stalls of 0.05-1.5 s in which every sample comes late, at once at its
    end, 2 % of wire and pressure samples lost, stamps jittered by 0.5 ms, and ticks now and
    then 0.2 or 0.8 s apart. Returns the core and per tick (estimate, true angle)."""
    rng = random.Random(seed)
    noise = np.random.default_rng(seed)
    hold = static_torque_balance(0.2, NOMINAL) / NOMINAL.alpha_nm_per_pa
    stalls = [(rng.uniform(0.0, duration_s), rng.uniform(0.05, 1.5))
              for _ in range(rng.randrange(0, 8))]

    def arrival(t: float) -> float:
        a = t + 0.001 + rng.expovariate(1.0 / 0.002)
        for start, length in stalls:
            if start <= t < start + length:
                a = max(a, start + length + rng.uniform(0.0, 0.01))
        return a

    def truth(t: float) -> tuple[float, float]:
        phase = 2.0 * math.pi * 0.7 * t
        return 0.2 + 0.05 * math.sin(phase), 0.05 * 2.0 * math.pi * 0.7 * math.cos(phase)

    samples = []
    for k in range(int(duration_s / PERIOD_S)):
        t = k * PERIOD_S + rng.gauss(0.0, 0.0005)
        q, w = truth(t)
        n = noise.normal(size=5)
        samples.append((arrival(t), "imu", t, (q + 0.01 * n[0], q, w + 0.002 * n[1], 0.0)))
        if rng.random() < 0.98:
            samples.append((arrival(t + 0.003), "wire", t + 0.003, (q + 0.001 * n[2],)))
        if rng.random() < 0.98:
            samples.append((arrival(t + 0.006), "pressure", t + 0.006,
                            (50.0 * n[3], 50.0 * n[4], hold + 20.0 * n[0])))
    samples.sort(key=lambda s: s[0])
    core = FusionCore(settings=FusionSettings())
    i, now = 0, 0.0
    out = []
    while now < duration_s:
        now += rng.choice([PERIOD_S] * 20 + [0.002, 0.03, 0.2, 0.8])
        while i < len(samples) and samples[i][0] <= now:
            a, channel, stamp, value = samples[i]
            {"imu": core.add_imu, "wire": core.add_wire, "pressure": core.add_pressure}[
                channel](stamp, *(value if channel != "pressure" else (value,)), t_arrival_s=a)
            i += 1
        result = core.tick(now).get(core.primary)
        if result is not None:
            out.append((result, truth(now)[0]))
    return core, out


@pytest.mark.parametrize("seed", range(8))
def test_stalls_and_skipped_ticks_never_make_the_estimate_nonfinite(seed):
    """Seeds 0 and 5 went to NaN (and a fusion service that publishes NaN fails): a frontier
    a rounding short of a grid time made a sub-step of 5e-15 s, whose learnt rate correction
    nu / Gamma was 1e8 N m unweighted; the next IMU outage ran the model on it."""
    errors = []
    core, estimates = _stalled_run(seed)
    for result, q in estimates:
        assert all(math.isfinite(v) for v in result.x), result
        assert all(math.isfinite(v) for v in np.ravel(result.P)), result
        errors.append(result.x[0] - q)
    assert len(errors) > 250  # a tick every 50 ms on average
    # during a stall the estimate is predicted on the model alone: off, but bounded
    rms_deg = math.degrees(float(np.sqrt(np.mean(np.square(errors)))))
    print(f"seed {seed}: {len(errors)} ticks, rms {rms_deg:.3f} deg")
    assert rms_deg < 2.0
    # no committed sub-step is a sliver (its rows would be fused twice in no time)
    assert min(h[2] for h in core._history) >= MIN_SUBSTEP_S


def test_a_sliver_of_a_step_teaches_the_model_correction_nothing():
    correction = ModelCorrection(NOMINAL)
    rng = np.random.default_rng(3)
    for _ in range(300):
        x = [0.2 + 0.05 * rng.normal(), 0.1 * rng.normal()]
        correction.learn(x, (0.0, 0.0, 6e4), PERIOD_S, 1e-3 * rng.normal())
    x = [0.2, 0.05]
    before = correction.torque(x, (0.0, 0.0, 6e4))
    correction.learn(x, (0.0, 0.0, 6e4), 5e-15, 1e-4)  # a gyro row's noise over no time
    assert correction.torque(x, (0.0, 0.0, 6e4)) == pytest.approx(before, abs=1e-6)


def test_an_estimator_whose_state_is_lost_to_nan_restarts_on_the_measurements():
    """The safety net under the two fixes above: whatever made a state non-finite, the
    next sub-step puts the estimator back on the measurements, counts it and says so."""
    samples = sorted(_samples(), key=lambda s: s[0])
    core = FusionCore(settings=_settings())
    poisoned = False
    results = []
    for m in range(1, 100):
        now = m * PERIOD_S + 0.0005
        for s in [s for s in samples if now - PERIOD_S < s[0] <= now]:
            _feed(core, *s[1:])
        if m == 50:
            est = core.estimators["rekf"]
            est.x = [math.nan, est.x[1]]  # as an overflow would leave it
            poisoned = True
        result = core.tick(now).get("rekf")
        if poisoned and result is not None:
            results.append(result)
    assert results and all(math.isfinite(v) for r in results for v in r.x)
    assert core.counters()["nonfinite_restarts"] == 1
    assert [e.kind for e in core.events if e.source == "rekf"] == ["restarted"]
    # started on the measurements: at the angle within the accelerometer's noise
    q_true = 0.2 + 0.05 * math.sin(2.0 * math.pi * 0.7 * 0.99)
    assert abs(results[-1].x[0] - q_true) < 0.02
