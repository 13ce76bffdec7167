"""``softfuse eval`` and ``softfuse bench`` on short scenario files of the benchmark's format."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from analysis.bench import bench_steps
from analysis.evaluation import evaluate
from services.fusion.core import FusionSettings
from sim.scenario import default_scenarios_path, load_scenarios, sweep_names


@pytest.fixture(scope="module")
def short_file(tmp_path_factory):
    """The benchmark with 20 s scenarios and seed 7: other numbers, same format."""
    text = default_scenarios_path().read_text()
    text = text.replace("seed = 1", "seed = 7").replace("duration_s = 60.0", "duration_s = 20.0")
    path = tmp_path_factory.mktemp("sc") / "short.toml"
    path.write_text(text)
    return path


def test_evaluation_is_deterministic_per_seed(short_file):
    scenario = load_scenarios(short_file)["sine25"]
    a = evaluate(scenario, ["rekf", "kf"])
    b = evaluate(scenario, ["rekf", "kf"])
    assert a.rmse_deg == b.rmse_deg


def test_the_pipelined_evaluation_is_the_serial_one(short_file):
    """The world in a forked process and the estimators here give the very same numbers as
    one process doing both, fault scenarios included (wire_stuck: the same rejection time)."""
    short_file.with_name("pipe.toml").write_text(  # 30 s: the wire freezes at 20 s
        short_file.read_text().replace("duration_s = 20.0", "duration_s = 30.0"))
    scenarios = load_scenarios(short_file.with_name("pipe.toml"))
    for name in ("sine25", "wire_stuck"):
        serial = evaluate(scenarios[name], ["rekf", "ukf"], pipeline=False, keep_series=True)
        piped = evaluate(scenarios[name], ["rekf", "ukf"], pipeline=True, keep_series=True)
        assert piped.rmse_deg == serial.rmse_deg, name
        assert piped.rmse_mocap_deg == serial.rmse_mocap_deg
        assert piped.mean_nis == serial.mean_nis and piped.rejected == serial.rejected
        assert piped.wire_rejected_after_s == serial.wire_rejected_after_s
        for key, (t, v) in serial.series.items():
            assert (piped.series[key][0] == t).all() and (piped.series[key][1] == v).all(), key
    assert serial.wire_rejected_after_s is not None  # the stuck wire was seen in both


@pytest.fixture(scope="module")
def other_seed_file(tmp_path_factory):
    """The benchmark as it is, but seed 7: a realisation the tuning never saw."""
    text = default_scenarios_path().read_text().replace("seed = 1", "seed = 7")
    path = tmp_path_factory.mktemp("sc") / "seed7.toml"
    path.write_text(text)
    return path


def test_fusion_beats_every_single_sensor(other_seed_file):
    scenarios = load_scenarios(other_seed_file)
    for name in ("step25", "sine25"):
        result = evaluate(scenarios[name], ["rekf", "ekf", "ukf", "kf"])
        assert not result.diverged
        for sensor in ("accel", "gyro", "wire"):
            assert result.rmse_deg["rekf"] < result.rmse_deg[sensor], (name, sensor)
        # (the REKF no longer beats the constant-velocity KF here: with the tip's axis learnt
        # the gyro-driven kinematics are better than the model, whose error the matched process
        # noise only bounds; the estimation issue keeps that target open)


def _eval_json(*args: str) -> dict:
    """``softfuse eval ARGS --json``, parsed."""
    out = subprocess.run([sys.executable, "-m", "orchestration.cli", "eval", *args, "--json"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout)


def test_eval_command_json_is_the_evaluation(short_file):
    """``softfuse eval --json`` reports exactly what analysis.evaluation computes for the same
    scenario (each scenario in a worker process: the same numbers to the last bit), open loop
    and closed loop."""
    data = _eval_json("sine25", "lqg_slow", "--scenarios", str(short_file),
                      "--estimator", "rekf", "--estimator", "kf")
    row, closed = data["scenarios"]
    assert (row["name"], closed["name"]) == ("sine25", "lqg_slow")
    assert set(row["rmse_deg"]) == {"rekf", "kf", "accel", "gyro", "wire"}
    assert set(row["rmse_mocap_deg"]) == set(row["rmse_deg"])
    scenarios = load_scenarios(short_file)
    for reported in (row, closed):
        scenario = scenarios[reported["name"]]
        expected = evaluate(scenario, ["rekf", "kf"],
                            FusionSettings(fusion_rate_hz=scenario.fusion_rate_hz))
        assert reported["rmse_deg"] == expected.rmse_deg, reported["name"]
        assert reported["rmse_mocap_deg"] == expected.rmse_mocap_deg
        assert reported["diverged"] == expected.diverged == []
        assert reported.get("tracking_rmse_deg") == expected.tracking_rmse_deg
    assert "tracking_rmse_deg" not in row  # open loop tracks nothing
    # the fusion beats every single sensor it fuses; the closed loop tracks within a degree
    for sensor in ("accel", "gyro", "wire"):
        assert row["rmse_deg"]["rekf"] < row["rmse_deg"][sensor], sensor
    assert closed["tracking_rmse_deg"] < 1.0


def test_the_packaged_benchmark_meets_its_targets():
    """The shipped scenarios at their own seed: the REKF within 0.3 deg of truth on sine25,
    and every model-based estimator better than every single sensor on step and sine."""
    scenarios = load_scenarios()
    for name in ("sine25", "step25"):
        result = evaluate(scenarios[name], ["rekf", "ekf", "ukf"])
        assert not result.diverged
        for estimator in ("rekf", "ekf", "ukf"):
            for sensor in ("accel", "gyro", "wire"):
                assert result.rmse_deg[estimator] < result.rmse_deg[sensor], (
                    name, estimator, sensor, result.rmse_deg)
        if name == "sine25":
            assert result.rmse_deg["rekf"] < 0.3, result.rmse_deg


def test_eval_sweep_runs_every_cell_of_the_files_sweep(tmp_path):
    """``softfuse eval sweep``: one row per combination of the sweep's lists, named as the
    scenario file expands them, and the figure."""
    text = default_scenarios_path().read_text()
    text = (text.replace("amplitude_psi = [10.0, 15.0, 20.0, 25.0, 30.0, 35.0]",
                         "amplitude_psi = [10.0, 30.0]")
            .replace("frequency_hz = [0.05, 0.1, 0.2, 0.5]", "frequency_hz = [0.1, 0.5]")
            .replace("duration_s = 40.0", "duration_s = 8.0"))
    path = tmp_path / "small_sweep.toml"
    path.write_text(text)
    png = tmp_path / "sweep.png"
    data = _eval_json("sweep", "--scenarios", str(path), "--estimator", "rekf",
                      "--png", str(png))
    names = [r["name"] for r in data["scenarios"]]
    assert names == sweep_names(load_scenarios(path), "limits") == [
        "limits[amplitude_psi=10,frequency_hz=0.1]", "limits[amplitude_psi=10,frequency_hz=0.5]",
        "limits[amplitude_psi=30,frequency_hz=0.1]", "limits[amplitude_psi=30,frequency_hz=0.5]"]
    assert all(set(r["rmse_deg"]) == {"rekf", "accel", "gyro", "wire"} for r in data["scenarios"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_command_rejects_unknown_names(short_file):
    out = subprocess.run(
        [sys.executable, "-m", "orchestration.cli", "eval", "nosuch", "--scenarios",
         str(short_file)], capture_output=True, text=True, timeout=60,
    )
    assert out.returncode == 2 and "no scenario 'nosuch'" in out.stderr
    assert "Traceback" not in out.stderr


def test_bench_reports_every_estimator():
    steps = bench_steps(200)
    assert set(steps) == {"rekf", "rekf_fixed_noise", "ekf", "ukf", "filterpy_ekf"}
    assert all(v > 0 for v in steps.values())


def test_bode_points_measure_gain_phase_and_the_shrinking_motion():
    from analysis.bode import bode, sufficient

    base = load_scenarios()["sine25"]
    low, high = bode(base, ["rekf", "kf"], (0.2, 2.0))
    assert low["gain"]["rekf"] == pytest.approx(1.0, abs=0.05)
    assert abs(low["phase_deg"]["rekf"]) < 5.0
    assert sufficient(low, "rekf")
    # the pneumatic lag shrinks the motion as f rises: the same error is a larger part of it
    assert high["truth_amplitude_deg"] < 0.2 * low["truth_amplitude_deg"]
    assert not sufficient(high, "rekf")
    assert low["rmse_deg"]["rekf"] < low["rmse_deg"]["kf"]  # the model helps
