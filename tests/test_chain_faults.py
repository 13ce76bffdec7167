"""An arm's sensor faults (sim.chain_faults): how a scenario names them, what the IMU and wire
models make of them (one by one or many at once alike), how the emulated chips show them, and
what the chain fusion does with a stuck or silent device (sim/scenarios_arm_faults.toml)."""

from __future__ import annotations

import time
import tomllib
from importlib import resources
from pathlib import Path

import msgspec
import numpy as np
import pytest

from analysis.chain_eval import evaluate_chain
from conftest import assert_same_readings
from drivers.bno055 import Bno055, configure_all
from drivers.errors import DeviceError
from drivers.tca9548a import Tca9548a
from schemas import SegmentTruth, SimChainTruth
from schemas.config_files import ConfigError, read_toml
from services.imu.chain_service import default_placement
from sim.chain_faults import ChainFault, FaultWindow
from sim.chain_scenario import (
    chain_scenario_named,
    default_chain_scenarios_path,
    load_chain_scenarios,
    simulate,
    write_chain_scenarios,
)
from sim.chain_sensors import (
    ChainImuModel,
    ChainTrueState,
    ChainTrueStates,
    ChainWireModel,
    chain_stream_rng,
)
from sim.rigs.chain_imu import ChainImuRig, ChainTruthFollower

FAULTS_FILE = Path(str(resources.files("sim").joinpath("scenarios_arm_faults.toml")))


def _scenario_file(tmp_path: Path, fault: str) -> Path:
    """The arm scenarios' [defaults] with one scenario of ``fault`` (a TOML inline table)."""
    return write_chain_scenarios(tmp_path / "faults.toml", {"bad": {
        "input": "pressure", "duration_s": 10.0,
        "faults": [tomllib.loads(f"fault = {fault}")["fault"]],
        "pressure": {"pattern": "twist", "period_s": 20.0,
                     "amplitude_psi": [15.0, 15.0, 15.0], "direction0_deg": 0.0,
                     "step_deg": 60.0}}})


def test_the_fault_file_differs_from_the_arm_scenarios_only_by_its_scenarios():
    assert read_toml(FAULTS_FILE)["defaults"] == read_toml(default_chain_scenarios_path())[
        "defaults"]
    scenarios = load_chain_scenarios(FAULTS_FILE)
    assert len(scenarios) == 6 and all(len(s.faults) == 1 for s in scenarios.values())


@pytest.mark.parametrize(("fault", "field", "says"), [
    ('{ sensor = "imu.end0", kind = "stuck", from_s = 5.0, for_s = 1.0 }', "faults",
     "segments count from 1"),
    ('{ sensor = "imu.3", kind = "stuck", from_s = 5.0, for_s = 1.0 }', "faults",
     "expected \"imu\", \"imu.base\""),
    ('{ sensor = "wire.base", kind = "stuck", from_s = 5.0, for_s = 1.0 }', "faults",
     "expected \"imu\", \"imu.base\""),
    ('{ sensor = "gps", kind = "stuck", from_s = 5.0, for_s = 1.0 }', "faults", "got 'gps'"),
    ('{ sensor = "imu", kind = "spike", from_s = 5.0, for_s = 1.0 }', "faults", "kind"),
    ('{ sensor = "wire", kind = "dropout", from_s = 5.0, for_s = 0.0 }', "faults",
     "for_s: expected a duration > 0"),
    ('{ sensor = "imu.end4", kind = "dropout", from_s = 5.0, for_s = 1.0 }',
     "bad: faults[0].sensor", "arm3 has 3 segments, got 'imu.end4'"),
])
def test_a_bad_fault_is_named_with_its_scenario_and_field(tmp_path, fault, field, says):
    with pytest.raises(ConfigError) as caught:
        load_chain_scenarios(_scenario_file(tmp_path, fault))
    e = caught.value
    assert field in e.field and says in f"{e.field}: {e.problem}", (e.field, e.problem)


def test_a_fault_acts_on_its_rows_of_its_window():
    """Stuck: the rows hold their values at the window's first sample, exactly, to its end
    (exclusive); the other rows and the samples outside go on. Dropout: NaN rows; a sample
    with every device out is silent."""
    faults = (ChainFault(sensor="imu.end2", kind="stuck", from_s=0.05, for_s=0.04),
              ChainFault(sensor="imu", kind="dropout", from_s=0.15, for_s=0.02),
              ChainFault(sensor="wire.1", kind="stuck", from_s=0.0, for_s=1.0))
    window = FaultWindow(faults, "imu", 0.01, 3)    # samples 5..8 stuck, 15..16 silent
    rng = np.random.default_rng(3)
    accel, gyro = rng.normal(size=(20, 4, 3)), rng.normal(size=(20, 4, 3))
    original = accel.copy()
    silent = window.apply(range(0, 20), (accel, gyro))
    for k in range(5, 9):
        np.testing.assert_array_equal(accel[k, 2], original[5, 2])
    assert not np.array_equal(accel[9, 2], original[5, 2])
    np.testing.assert_array_equal(accel[:, [0, 1, 3]][:15], original[:, [0, 1, 3]][:15])
    assert np.isnan(accel[15:17]).all() and np.isnan(gyro[15:17]).all()
    assert silent.tolist() == [k in (15, 16) for k in range(20)]
    assert FaultWindow(faults, "wire", 0.01, 3).windows[0][3] == [0]  # segment 1: row 0
    assert FaultWindow((), "imu", 0.01, 3).apply(range(3), (accel,)) is None


def test_the_models_read_faults_alike_one_by_one_and_all_at_once():
    """sim.chain_sensors' IMU and wire models with faults (a stuck end IMU, a silent segment's
    wires, then every IMU silent): read sample by sample (as the emulated chips do) and in one
    read_all (as eval does), the same readings to the bit."""
    scenario = chain_scenario_named("arm3_open")
    chain = scenario.true_robot().chain
    faults = (ChainFault(sensor="imu.end1", kind="stuck", from_s=1.0, for_s=0.5),
              ChainFault(sensor="wire.3", kind="dropout", from_s=1.2, for_s=0.3),
              ChainFault(sensor="imu", kind="dropout", from_s=1.7, for_s=0.1))
    scenario = msgspec.structs.replace(scenario, duration_s=3.0)
    run = simulate(scenario, sample_hz=100.0, sensors=False)
    states = ChainTrueStates(run.t_s, run.q_rad, run.qd_rad_per_s, np.zeros_like(run.q_rad))
    for cls, spec, name in ((ChainImuModel, scenario.imu, "imu"),
                            (ChainWireModel, scenario.wire, "wire")):
        def model(cls=cls, spec=spec, name=name):  # noqa: ANN202
            return cls(spec, scenario.timing, scenario.duration_s, chain,
                       chain_stream_rng(scenario.seed, name), faults)
        whole = model().read_all(states)
        single, one = model(), []
        for k in range(states.t_s.size):
            one.append(single.read(k, _state(states, k)))
        assert_same_readings(one, whole)
        if name == "imu":
            held = [r.accel_mps2[1] for r in whole[100:150] if r is not None]
            assert all(np.array_equal(a, held[0]) for a in held)
            assert all(r is None for r in whole[170:180])
        else:
            assert all(np.isnan(r.lengths_m[2]).all() for r in whole[120:150] if r is not None)


def _state(states: ChainTrueStates, k: int) -> ChainTrueState:
    return ChainTrueState(float(states.t_s[k]), states.q_rad[k], states.qd_rad_per_s[k],
                          states.qdd_rad_per_s2[k], np.zeros((3, 3)))


def test_an_emulated_chip_out_nacks_its_own_data_read_and_a_stuck_one_repeats():
    """sim.rigs.chain_imu with a scenario's faults: while segment 2's end IMU is out, its
    driver's read fails (the others read); while segment 1's is stuck, its registers repeat
    exactly from one sample to the next."""
    base = chain_scenario_named("arm3_open")
    scenario = msgspec.structs.replace(base, faults=(
        ChainFault(sensor="imu.end2", kind="dropout", from_s=5.0, for_s=1.0),
        ChainFault(sensor="imu.end1", kind="stuck", from_s=5.0, for_s=1.0)))
    epoch = time.time() - 10.0
    follower = ChainTruthFollower(epoch)
    read_at = [epoch + 5.2]
    rig = ChainImuRig(scenario, follower, clock=lambda: read_at[0])
    mux = Tca9548a(rig.bus, "emulated", 0x70)
    imus = [Bno055(mux.channel_bus(c), mux.channel_name(c), a) for c, a in default_placement(4)]
    mux.probe()
    configure_all(imus)

    def frames(at_s: float) -> list:
        read_at[0] = epoch + at_s
        follower.on_truth("", SimChainTruth(
            t_ns=int(read_at[0] * 1e9), tip_position_m=(0.0, 0.0, 0.6),
            segments=[SegmentTruth(bend_x_rad=0.1 * at_s, bend_y_rad=0.05, rate_x_rps=0.1,
                                   rate_y_rps=0.0, accel_x_rps2=0.0, accel_y_rps2=0.0)
                      for _ in range(3)]))
        out = []
        for imu in imus:
            try:
                out.append(imu.read())
            except DeviceError as exc:   # what chain_imu counts as a read error
                assert "not acknowledged" in str(exc)
                out.append(None)
        return out

    first, second = frames(5.2), frames(5.5)
    assert first[2] is None and second[2] is None               # end 2 out: its read fails
    assert first[1].accel_mps2 == second[1].accel_mps2          # end 1 stuck: the same registers
    assert first[1].gyro_rps == second[1].gyro_rps
    assert first[3].accel_mps2 != second[3].accel_mps2          # end 3 moves on
    after = frames(6.5)
    assert after[2] is not None and after[1].accel_mps2 != first[1].accel_mps2


@pytest.fixture(scope="module")
def stuck_runs():
    """arm3_imus_stuck_4s evaluated as eval runs it, and the same arm without its fault."""
    scenario = chain_scenario_named("arm3_imus_stuck_4s", FAULTS_FILE)
    return (evaluate_chain(scenario),
            evaluate_chain(msgspec.structs.replace(scenario, name="no_fault", faults=())))


def test_the_fusion_leaves_out_every_stuck_imus_repeats_and_holds_its_bends(stuck_runs):
    """Every IMU repeats its last reading for 4 s at the arm's largest bend and twist: the
    chain fusion leaves the repeats out (each end IMU's 400 samples but those of the first
    ``stuck_after_s`` = 0.1 s counted as repeated), runs on the model and the wires, and
    keeps every segment's bend within 0.3 deg RMS (fusing the repeats, segment 2 reads
    1.2 deg: the frozen gravity directions pull it) and within 0.15 deg of the run without
    the fault (0.18 against 0.07 deg at segment 1)."""
    faulty, clean = stuck_runs
    repeated = faulty["counters"]["repeated"]["imu"]
    assert 3 * 385 <= repeated <= 3 * 390, repeated   # 400 samples each, but the first 0.1 s
    assert clean["counters"]["repeated"]["imu"] <= 3, clean["counters"]["repeated"]
    for with_fault, without in zip(faulty["segments"], clean["segments"], strict=True):
        assert with_fault["bend_rmse_deg"] <= 0.3, faulty["segments"]
        assert with_fault["bend_rmse_deg"] <= without["bend_rmse_deg"] + 0.15


def test_a_device_out_during_the_rest_leaves_the_baselines_its_other_readings():
    """An end IMU and a segment's wires silent during the rest calibration: the single-sensor
    baselines take the rest from the finite readings (their scores stay finite); the fusion
    runs on as it does."""
    base = chain_scenario_named("arm3_end3_dropout_4s", FAULTS_FILE)
    scenario = msgspec.structs.replace(base, name="rest_dropout", duration_s=8.0, faults=(
        ChainFault(sensor="imu.end2", kind="dropout", from_s=0.3, for_s=0.5),
        ChainFault(sensor="wire.1", kind="dropout", from_s=0.2, for_s=0.4)))
    result = evaluate_chain(scenario)
    for kind in ("wires", "accel"):
        assert all(np.isfinite(s["bend_rmse_deg"]) for s in result["baselines"][kind][
            "segments"]), result["baselines"]
    assert all(s["bend_rmse_deg"] < 0.5 for s in result["segments"]), result["segments"]


def test_a_rest_without_a_devices_reading_is_named():
    from analysis.chain_baselines import rest_mean

    with pytest.raises(ValueError, match="no wire reading at or before calibration_s"):
        rest_mean([], "wire", "arm", 1.5)
    rows = [np.array([[1.0, 1.0, 1.0], [np.nan] * 3])] * 3
    with pytest.raises(ValueError, match=r"wire rows \[1\] have no reading"):
        rest_mean(rows, "wire", "arm", 1.5)
    np.testing.assert_array_equal(rest_mean(rows[:1] + [np.ones((2, 3))], "wire", "arm", 1.5),
                                  np.ones((2, 3)))
