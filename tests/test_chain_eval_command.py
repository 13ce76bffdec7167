"""``softfuse eval --robot-file`` and ``softfuse bench --chain`` (issue 17 item 6): the JSON the
issue names, the robot file as every scenario's robot, and clear errors (exit 2) for bad files
and flags that do not go together; closed loop, the estimate's 2-sigma coverage. Shortened
scenarios (arm2: open loop 15 s, closed loop 8 s) keep the module to a few tens of seconds."""

from __future__ import annotations

import contextlib
import io
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import tomli_w

from analysis.chain_eval_command import CLOSED_LOOP_KEYS, COMMON_KEYS, select_scenarios
from orchestration.cli import main
from schemas.config_files import read_toml
from services.runtime.robot_file import load_robot, robot_path
from sim.chain_scenario import default_chain_scenarios_path, load_chain_scenarios

SEGMENT_KEYS = {"bend_rmse_deg", "direction_rmse_deg", "bend_coverage_2sigma",
                "direction_scored_share"}


def _short_scenarios(folder: Path) -> Path:
    """The packaged arm scenarios, arm2's cut short: open loop 15 s, closed loop 8 s (a 3 s
    ramp)."""
    data = read_toml(default_chain_scenarios_path())
    data["scenario"]["arm2_open"]["duration_s"] = 15.0
    data["scenario"]["arm2_circle"]["duration_s"] = 8.0
    data["scenario"]["arm2_circle"]["tip"]["ramp_s"] = 3.0
    path = folder / "short_arm.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def _main(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def short_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _short_scenarios(tmp_path_factory.mktemp("chain_eval"))


@pytest.fixture(scope="module")
def arm2_json(short_file: Path) -> dict:
    code, out, err = _main("eval", "--robot-file", "arm2", "--scenarios", str(short_file),
                           "--json", "--jobs", "1")
    assert code == 0, err
    return json.loads(out)


def test_json_has_the_issues_keys_per_scenario_and_segment(arm2_json: dict) -> None:
    rows = {r["name"]: r for r in arm2_json["scenarios"]}
    # no names: every scenario of the file for a 2-segment arm, none of arm3's
    assert sorted(rows) == ["arm2_circle", "arm2_open"]
    assert arm2_json["robot"] == "arm2"
    for row in rows.values():
        assert set(COMMON_KEYS) <= set(row)
        assert row["robot"] == "arm2" and row["n_segments"] == 2
        assert len(row["segments"]) == 2
        for segment in row["segments"]:
            assert SEGMENT_KEYS <= set(segment)
        for baseline in row["baselines"].values():
            assert len(baseline["segments"]) == 2
        assert row["seconds"] > 0 and row["real_time_factor"] > 0
    assert set(CLOSED_LOOP_KEYS) <= set(rows["arm2_circle"])
    assert not set(CLOSED_LOOP_KEYS) & set(rows["arm2_open"])
    assert len(rows["arm2_circle"]["bend_tracking_rmse_deg"]) == 2


def test_the_fusion_beats_each_sensor_alone_and_meets_the_targets(arm2_json: dict) -> None:
    for row in arm2_json["scenarios"]:
        # fusing beats either single sensor on the tip, open and closed loop
        for name, baseline in row["baselines"].items():
            assert row["tip_rmse_mm"] < baseline["tip_rmse_mm"], (row["name"], name)
        for segment in row["segments"]:
            assert segment["bend_rmse_deg"] < 0.5, row["name"]
            if segment["direction_rmse_deg"] is not None:
                assert segment["direction_rmse_deg"] < 3.0, row["name"]
        assert row["tip_rmse_mm"] < 3.0
    closed = next(r for r in arm2_json["scenarios"] if r["name"] == "arm2_circle")
    assert math.isfinite(closed["tip_tracking_rmse_mm"])
    assert closed["tip_tracking_rmse_mm"] < 5.0
    assert closed["max_pressure_psi"] <= 35.0 + 1e-9


def test_closed_loop_the_estimate_is_honest(arm2_json: dict) -> None:
    # issue 17 item 4: the controller's common-mode floor no longer cuts the fusion's rest
    # calibration short (it did: coverage 0.15 and 0.10 on the whole arm2_circle)
    closed = next(r for r in arm2_json["scenarios"] if r["name"] == "arm2_circle")
    for segment in closed["segments"]:
        assert segment["bend_coverage_2sigma"] >= 0.85, closed["segments"]


def test_the_table_names_every_scenario(short_file: Path) -> None:
    code, out, err = _main("eval", "--robot-file", "arm2", "--scenarios", str(short_file),
                           "arm2_circle")
    assert code == 0, err
    assert "arm2_circle" in out and "arm2_open" not in out
    assert "tracking [mm]" in out


def test_the_robot_file_is_every_scenarios_model_and_scaled_truth(short_file: Path,
                                                                  tmp_path: Path) -> None:
    data = read_toml(robot_path("arm2"))
    data["segment_defaults"]["stiffness_nm_per_rad"] = 0.7
    mine = tmp_path / "stiffer.toml"
    mine.write_text(tomli_w.dumps(data))
    robot = load_robot(mine.resolve())
    chosen = select_scenarios(load_chain_scenarios(short_file), str(short_file), robot, [])
    assert [s.name for s in chosen] == ["arm2_open", "arm2_circle"]
    for scenario in chosen:
        assert scenario.model_robot().name == "stiffer"
        assert scenario.model_robot().chain.segments[1].stiffness_nm_per_rad == 0.7
        scale = scenario.truth.stiffness_scale
        assert scale != 1.0
        assert scenario.true_robot().chain.segments[1].stiffness_nm_per_rad == pytest.approx(
            0.7 * scale, rel=1e-12)


def test_a_bad_robot_file_is_named_with_its_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad_arm.toml"
    bad.write_text(robot_path("arm2").read_text().replace("mass_kg = 0.2", "mass_kg = -0.2"))
    code, out, err = _main("eval", "--robot-file", str(bad))
    assert code == 2 and out == ""
    assert str(bad) in err and "mass_kg" in err and "Traceback" not in err
    code, _, err = _main("eval", "--robot-file", "no_such_arm")
    assert code == 2 and "no packaged robot 'no_such_arm'" in err and "arm3" in err


def test_a_bad_scenario_file_is_named_with_its_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad_scenarios.toml"
    bad.write_text('format = 1\n[scenario.x]\nrobot = "arm2"\nbogus_field = 1\n')
    code, _, err = _main("eval", "--robot-file", "arm2", "--scenarios", str(bad))
    assert code == 2
    assert str(bad) in err and "bogus_field" in err


def test_a_scenario_for_another_arm_is_refused(short_file: Path) -> None:
    code, out, err = _main("eval", "--robot-file", "arm3", "--scenarios", str(short_file),
                           "arm2_open")
    assert code == 2 and out == ""
    assert "arm2_open" in err and "2-segment" in err and "3 segments" in err
    assert "arm3_open" in err  # what would fit


@pytest.mark.parametrize("extra", [["--estimator", "ekf"], ["--family"],
                                   ["--joint", "joint.toml"], ["--png", "x.png"]])
def test_flags_of_the_planar_eval_do_not_go_with_a_robot_file(extra: list[str]) -> None:
    code, out, err = _main("eval", "--robot-file", "arm2", *extra)
    assert code == 2 and out == ""
    assert f"{extra[0]} does not go with --robot-file" in err


def test_bench_chain_json_has_a_row_per_n(tmp_path: Path) -> None:
    png = tmp_path / "cost.png"
    done = subprocess.run(
        [sys.executable, "-m", "orchestration.cli", "bench", "--chain", "--json",
         "--chain-max-n", "2", "--chain-duration", "3", "--chain-sim", "0", "--png", str(png)],
        capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert [r["n_segments"] for r in result["rows"]] == [1, 2]
    for row in result["rows"]:
        for key in ("fusion_step_us", "fusion_step_cpu_us", "fusion_ms_per_s_of_data",
                    "fusion_x_realtime", "fusion_x_realtime_cpu", "eval_x_realtime",
                    "eval_x_realtime_cpu", "controller_command_us",
                    "controller_command_cpu_us"):
            assert row[key] > 0 and math.isfinite(row[key]), key
        # the fusion alone is part of the evaluation: never slower than the whole of it
        assert row["fusion_x_realtime"] > row["eval_x_realtime"]
        assert row["sim"] is None      # --chain-sim 0: not measured
    assert result["sim_s"] == 0
    assert result["png"] == str(png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.timeout(240)
def test_bench_chain_measures_the_sims_latencies_as_a_process_of_its_own(tmp_path: Path) -> None:
    """--chain-sim S: softfuse sim --robot-file of the N-segment arm on its circle, on a router
    port of its own: acquisition -> estimate and -> DAC written, p50 <= p99, in the JSON."""
    done = subprocess.run(
        [sys.executable, "-m", "orchestration.cli", "bench", "--chain", "--json",
         "--chain-max-n", "1", "--chain-duration", "3", "--chain-sim", "4",
         "--png", str(tmp_path / "cost.png")],
        capture_output=True, text=True, timeout=220, check=False)
    assert done.returncode == 0, done.stderr
    row = json.loads(done.stdout)["rows"][0]
    latency = row["sim"]["latency_ms"]
    for name in ("estimate", "command"):
        assert 0.0 < latency[f"{name}_p50"] <= latency[f"{name}_p99"] < 1000.0, row["sim"]
    assert row["sim"]["tip_tracking_rmse_mm"] is not None


def test_bench_chain_refuses_arguments_out_of_range() -> None:
    code, _, err = _main("bench", "--chain", "--chain-max-n", "5")
    assert code == 2 and "max_n must be 1 to 4" in err
    code, _, err = _main("bench", "--png", "x.png")
    assert code == 2 and "--png goes with --chain" in err
