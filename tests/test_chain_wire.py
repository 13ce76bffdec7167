"""The arm's draw wires through their driver: 3 N wires on one ADS1263 (services.wire.
chain_service's inputs) on the emulated chip of sim.rigs.chain_wire, against the arm's wire
model that the evaluation reads directly; the chain_wire service as a process over a router."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import HealthWatch, Received, _spawn, _spawn_emulated, _stop, reap, wait_until
from drivers.ads1263 import AINCOM, FULL_SCALE, Ads1263
from drivers.errors import DeviceError
from orchestration.supervisor import wait_for_tcp
from schemas import SegmentTruth, SegmentWires, SimChainTruth, encode, keys
from schemas.config_files import ConfigError
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session
from services.wire.chain_service import wire_inputs, wire_segments
from services.wire.scan_timing import check_scan_fits
from sim.chain_scenario import chain_scenario_named
from sim.chain_sensors import ChainTrueState, ChainWireModel, chain_stream_rng
from sim.rigs.chain_imu import ChainTruthFollower
from sim.rigs.chain_wire import ChainWireRig

STROKE_M = 0.5
LSB_M = STROKE_M / FULL_SCALE  # one code of the ratiometric reading [m]
ROBOT = "chainwiretest"


def _truth(t_ns: int, q: np.ndarray) -> SimChainTruth:
    """The arm still at bends q (2N,) [rad]."""
    return SimChainTruth(
        t_ns=t_ns,
        segments=[SegmentTruth(bend_x_rad=float(q[2 * j]), bend_y_rad=float(q[2 * j + 1]),
                               rate_x_rps=0.0, rate_y_rps=0.0, accel_x_rps2=0.0,
                               accel_y_rps2=0.0) for j in range(q.size // 2)],
        tip_position_m=(0.0, 0.0, 0.6))


def _held_rig(inputs: list[int] | None = None, at_s: float = 5.0123):
    """A rig whose scans all happen at one instant ``at_s`` after t = 0, with a truth there."""
    scenario = chain_scenario_named("arm3_open")
    epoch = time.time() - 10.0
    follower = ChainTruthFollower(epoch)
    read_at = epoch + at_s
    rig = ChainWireRig(scenario, follower, STROKE_M, inputs, clock=lambda: read_at)
    q = np.random.default_rng(17).normal(0.0, 0.3, 6)
    follower.on_truth("", _truth(int(read_at * 1e9), q))
    return scenario, rig, q


def _expected(scenario, q: np.ndarray, at_s: float) -> np.ndarray:  # noqa: ANN001
    """The evaluation's own wire model (seeded as it is) at sample k of at_s, (N, 3) [m]."""
    model = ChainWireModel(scenario.wire, scenario.timing, scenario.duration_s,
                           scenario.true_robot().chain, chain_stream_rng(scenario.seed, "wire"))
    k = int(at_s / model.stream.period_s)
    state = ChainTrueState(at_s, q, np.zeros(6), np.zeros(6), np.zeros((3, 3)))
    reading = model.read(k, state)
    assert reading is not None, "a dropped sample: pick another instant"
    return reading.lengths_m


@pytest.mark.parametrize("inputs", [None, [9, 8, 7, 6, 5, 4, 3, 2, 1]])
def test_a_scan_of_nine_inputs_reads_the_rigs_lengths_within_one_code(inputs):
    scenario, rig, q = _held_rig(inputs)
    adc = Ads1263(rig.adc, "emulated")
    adc.configure(data_rate_sps=4800.0)
    ains = inputs or list(range(9))
    codes = adc.scan([(a, AINCOM) for a in ains])
    lengths = np.array([adc.ratio(c) * STROKE_M for c in codes]).reshape(3, 3)
    expected = _expected(scenario, q, 5.0123)
    # the ADC rounds to one code: half an LSB of the stroke
    np.testing.assert_allclose(lengths, expected, rtol=0.0, atol=LSB_M)
    # the wires do differ (each input its own wire): a swap would not pass
    assert np.ptp(expected) > 5e-3
    assert all(c > 0 for c in codes)


def test_an_adc_of_some_segments_reads_their_wires_on_its_first_inputs():
    """A chain_wire of segments 2 and 3 (their wires on another ADC than segment 1's): its
    emulated chip carries their six wires on AIN0..AIN5, and the driver's scan reads
    segments 2's and 3's lengths of the evaluation's own model."""
    scenario = chain_scenario_named("arm3_open")
    epoch = time.time() - 10.0
    follower = ChainTruthFollower(epoch)
    read_at = epoch + 5.0123
    rig = ChainWireRig(scenario, follower, STROKE_M, clock=lambda: read_at, segments=[2, 3])
    q = np.random.default_rng(17).normal(0.0, 0.3, 6)
    follower.on_truth("", _truth(int(read_at * 1e9), q))
    adc = Ads1263(rig.adc, "emulated")
    adc.configure(data_rate_sps=4800.0)
    codes = adc.scan([(a, AINCOM) for a in range(6)])
    lengths = np.array([adc.ratio(c) * STROKE_M for c in codes]).reshape(2, 3)
    np.testing.assert_allclose(lengths, _expected(scenario, q, 5.0123)[1:], rtol=0.0,
                               atol=LSB_M)


def test_the_segments_an_adc_reads_are_named_when_wrong():
    assert wire_segments(3, [], "t") == [1, 2, 3]
    assert wire_segments(4, [3, 4], "t") == [3, 4]
    for bad in ([0], [4], [2, 2]):
        with pytest.raises(ConfigError, match="chain_wire: segments: expected distinct"):
            wire_segments(3, bad, "chain_wire")
    with pytest.raises(ConfigError, match="chain_wire: segments: 4 segments have 12 wires"):
        wire_inputs(4, [], "chain_wire", subset=True)


def test_a_dropped_wire_sample_fails_the_scan():
    scenario = chain_scenario_named("arm3_open")
    model = ChainWireModel(scenario.wire, scenario.timing, scenario.duration_s,
                           scenario.true_robot().chain, chain_stream_rng(scenario.seed, "wire"))
    k = int(np.flatnonzero(model.stream.dropped)[0])
    at_s = (k + 0.5) * model.stream.period_s
    _, rig, _ = _held_rig(at_s=at_s)
    adc = Ads1263(rig.adc, "emulated")
    adc.configure(data_rate_sps=4800.0)
    with pytest.raises(DeviceError, match="emulated ADC1: SPI transfer failed .*simulated drop"):
        adc.scan([(a, AINCOM) for a in range(9)])


def test_the_wires_sit_on_ain_in_order_unless_assigned_otherwise():
    assert wire_inputs(3, [], "t") == list(range(9))
    assert wire_inputs(2, [], "t") == [0, 1, 2, 3, 4, 5]
    assert wire_inputs(1, [9, 0, 4], "t") == [9, 0, 4]


@pytest.mark.parametrize("n, inputs, field, says", [
    (4, [], "robot_file", "4 segments have 12 wires but one ADS1263 has 10 inputs"),
    (3, [0, 1, 2, 3, 4, 5, 6, 7], "inputs", "expected one AIN per wire (9"),
    (2, [0, 1, 2, 3, 4, 4], "inputs", "expected distinct inputs, got AIN [4]"),
    (2, [0, 1, 2, 3, 4, 10], "inputs", "expected AIN numbers 0..9, got [10]"),
    (1, [-1, 1, 2], "inputs", "expected AIN numbers 0..9, got [-1]"),
])
def test_a_bad_wire_assignment_names_the_field(n, inputs, field, says):
    with pytest.raises(ConfigError, match="chain_wire: " + field) as caught:
        wire_inputs(n, inputs, "chain_wire")
    assert caught.value.field == field and says in caught.value.problem


def test_a_rate_the_scan_does_not_fit_names_the_max_rate_and_the_data_rate_needed():
    check_scan_fits(9, 100.0, 2400.0, "chain_wire")  # 9 x 0.841 ms = 7.6 ms: fits
    with pytest.raises(ConfigError) as caught:
        check_scan_fits(9, 100.0, 1200.0, "chain_wire")  # 9 x 1.258 ms = 11.3 ms
    e = caught.value
    assert e.field == "rate_hz"
    assert "at most 88.3 Hz at this data rate" in e.problem
    assert "data_rate_sps = 2400 or faster fits 100 Hz" in e.problem
    with pytest.raises(ConfigError, match="no data rate fits 1000 Hz"):
        check_scan_fits(9, 1000.0, 4800.0, "chain_wire")


# ---- the service as a process ----------------------------------------------------------------

def _run(endpoint: str, *sets: str, service: str = "chain_wire") -> tuple[int, str]:
    """``softfuse run SERVICE`` with ``--set`` each of sets, to its exit: (code, output)."""
    router = _spawn("router", "--listen", endpoint)
    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        flags = [item for s in sets for item in ("--set", s)]
        proc = _spawn("run", service, "--robot", ROBOT, "--mode", "client", "--connect",
                      endpoint, *flags)
        out, _ = proc.communicate(timeout=60)
    finally:
        router.kill()
        router.wait(timeout=10)
    return proc.returncode, out


@pytest.mark.timeout(120)
def test_the_service_refuses_a_bad_configuration_naming_the_field(endpoint, tmp_path):
    arm4 = tmp_path / "arm4.toml"
    text = (Path(chain_scenario_named("arm3_open").model_robot().source).read_text()
            .replace("n_segments = 3", "n_segments = 4"))
    arm4.write_text(text + "\n[[segment]]\n")
    for sets, says in (
            ([f'robot_file="{arm4}"'], "chain_wire: robot_file: 4 segments have 12 wires"),
            (["inputs=[0, 1, 2, 3, 4, 5, 6, 7, 7]"], "chain_wire: inputs: expected distinct"),
            (["rate_hz=200.0"], "chain_wire: rate_hz: 200 Hz leaves 5.00 ms"),
            (["data_rate_sps=1000.0"], "data_rate_sps must be one of the ADS1263's")):
        code, out = _run(endpoint, *sets)
        assert code == 2, out
        assert "configuration error" in out and says in out, out
        assert "Traceback" not in out


@pytest.mark.timeout(120)
def test_the_planar_wire_service_checks_its_scan_the_same_way(endpoint):
    """services.wire.service (two wires) refuses a rate its two mux restarts do not fit, and
    a data rate the ADS1263 does not have, naming the field (services.wire.scan_timing)."""
    for sets, says in ((["rate_hz=1000.0"], "wire: rate_hz: 1000 Hz leaves 1.00 ms per scan "
                                            "but 2 mux restarts"),
                       (["data_rate_sps=1000.0"], "wire: data_rate_sps: expected one of")):
        code, out = _run(endpoint, *sets, service="wire")
        assert code == 2, out
        assert "configuration error" in out and says in out, out
        assert "Traceback" not in out


@pytest.mark.timeout(120)
def test_a_missing_adc_names_its_bus(endpoint):
    """No such SPI device (or, on a machine without spidev, no spidev to open it with): one
    line that names the bus, before the service starts."""
    code, out = _run(endpoint, 'bus="/dev/spidev7.3"')
    assert code == 1, out
    assert "/dev/spidev7.3" in out and "Traceback" not in out
    assert len(out.strip().splitlines()) == 1 and "chain_wire ERROR failed" in out, out


@pytest.mark.timeout(120)
def test_the_service_publishes_every_segments_wires_following_the_truth(endpoint):
    """chain_wire as a process on the emulated ADS1263 (sim.rigs.chain_wire), fed a published
    sim/chain_truth that holds one pose, then another: every segment's wires, their raw codes,
    one stamp per scan, and the lengths of the pose (within the wires' noise and play)."""
    scenario = chain_scenario_named("arm3_open")
    # each segment bent one way, then the opposite way: bends 0.3, 0.25 and 0.2 rad toward
    # 15, 75 and 135 deg, 15 deg or more off every chamber's perpendicular (each wire moves)
    bend = np.array([0.3, 0.25, 0.2])
    direction = np.radians([15.0, 75.0, 135.0])
    pose = np.stack([bend * np.cos(direction), bend * np.sin(direction)], axis=1).reshape(-1)
    poses = np.stack([pose, -pose])
    geometry = ChainWireModel(scenario.wire, scenario.timing, scenario.duration_s,
                              scenario.true_robot().chain, chain_stream_rng(scenario.seed, "wire"))
    true_lengths = [geometry.true_lengths_m(q) for q in poses]
    assert np.abs(true_lengths[1] - true_lengths[0]).min() > 1e-3  # every wire moves
    hold_s = 2.5
    router = _spawn("router", "--listen", endpoint)
    procs = [router]
    wires = Received()
    watch = HealthWatch()
    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session:
            subs = [session.declare_subscriber(keys.full_key(ROBOT, "segment/*/wire"),
                                               wires.on_sample),
                    session.declare_subscriber(keys.full_key(ROBOT, "health/*"),
                                               watch.on_sample)]
            truth = session.declare_publisher(keys.full_key(ROBOT, keys.SIM_CHAIN_TRUTH))
            service = _spawn_emulated("chain_wire", "--robot", ROBOT, "--mode", "client",
                                      "--connect", endpoint,
                                      emulate={"arm_scenario": scenario.name})
            procs.append(service)
            # reading: its scans fail until a truth comes (no sample before t = 0)
            assert wait_until(lambda: (h := watch.get("chain_wire")) is not None
                              and h.counters.get("read_errors", 0) > 0, 30.0), \
                service.stdout.read() if service.poll() is not None else "no failed scan"
            assert wait_until(lambda: truth.matching_status.matching, 10.0)
            t0_ns = time.time_ns()
            tick = 0
            while True:  # the truth at 100 Hz on the wall clock: poses[0], then poses[1]
                t_ns = t0_ns + tick * 10_000_000
                if t_ns - t0_ns >= 2 * hold_s * 1e9:
                    break
                time.sleep(max(0.0, (t_ns - time.time_ns()) * 1e-9))
                truth.put(encode(_truth(t_ns, poses[int((t_ns - t0_ns) * 1e-9 // hold_s)])))
                tick += 1
            time.sleep(0.2)
            for sub in subs:
                sub.undeclare()
        assert service.poll() is None, service.stdout.read()
        assert _stop(service) < 5.0
    finally:
        reap(procs)

    got: list[SegmentWires] = [m for m in wires.all() if m.t_ns >= t0_ns]
    by_stamp: dict[int, dict[int, SegmentWires]] = {}
    for m in got:
        by_stamp.setdefault(m.t_ns, {})[m.segment] = m
    # one message per segment per scan, all stamped alike; most of 100 scans a second
    complete = [s for s in by_stamp.values() if sorted(s) == [1, 2, 3]]
    assert len(complete) >= 0.5 * 100 * 2 * hold_s, len(complete)
    assert all(c != 0 for m in got for c in m.raw_codes)
    for m in got:  # the raw codes are the lengths' (ratiometric: code / 2^31 * stroke)
        assert m.lengths_m == pytest.approx([c / FULL_SCALE * STROKE_M for c in m.raw_codes],
                                            abs=1e-12)
    for p, (start_s, end_s) in enumerate(((1.0, hold_s), (hold_s + 1.0, 2 * hold_s))):
        # the last 1.5 s of each pose (the wires' 0.12 s lag settled): the mean of each wire
        rounds = [s for t, s in by_stamp.items()
                  if start_s <= (t - t0_ns) * 1e-9 < end_s and len(s) == 3]
        assert len(rounds) >= 50, len(rounds)
        mean = np.mean([[s[j].lengths_m for j in (1, 2, 3)] for s in rounds], axis=0)
        # noise 0.2 mm (averaged away), play 0.3 mm (at most half of it off)
        np.testing.assert_allclose(mean, true_lengths[p], rtol=0.0, atol=0.25e-3)
