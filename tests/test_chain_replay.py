"""``softfuse replay --robot-file`` and ``softfuse report --robot-file`` on an arm's recording.

One real recorded run is shared by the tests: ``softfuse sim --robot-file arm3 --duration 8``
(arm3_open's world, IMUs and chain fusion as processes) on a private router port, recorded by
``softfuse log --record`` as a client of that router (about 15 s). The error paths use small
recordings written here with the project's recording writer from messages of the schemas.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import _logger, _spawn, _stop, _wait_ready, free_port, kill_sim, start_sim
from orchestration.hosts import default_hosts_text
from orchestration.supervisor import wait_for_tcp
from recording.mcap_file import RecordingWriter, read_recording
from schemas import (
    ImuAngles,
    ImuRaw,
    PressureCommand,
    SegmentTruth,
    SegmentWires,
    SimChainTruth,
    encode,
    keys,
)
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session
from sim.chain_scenario import default_chain_scenarios_path

DURATION_S = 8.0
#: replay against eval on the same 8 s of arm3_open, per segment (see test_replay_matches_eval)
BEND_TOLERANCE_DEG = 0.3
DIRECTION_TOLERANCE_DEG = 2.0
TIP_TOLERANCE_MM = 3.0
#: the replayed estimate against the live one, on the same recorded messages: 0.02-0.03 deg on
#: a quiet machine; the live service estimates on the wall clock and drops what comes late, so
#: on a machine loaded by other work (load average 5-6) they have parted by more than 0.1: a wrong
#: order, segment or key in the replay's plumbing parts them by degrees
REPLAYED_VS_LIVE_DEG = 0.3


def _softfuse(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "orchestration.cli", *args],
                          capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    """arm3_open's first 8 s run as processes and recorded through the router."""
    folder = tmp_path_factory.mktemp("arm_run")
    port = free_port()
    robot = f"arm{port}"
    hosts = folder / "hosts.toml"
    hosts.write_text(default_hosts_text(port, robot))
    path = folder / "arm3_open.mcap"
    sim = start_sim("--robot-file", "arm3", "--duration", str(DURATION_S), "--json", "--hosts",
                    str(hosts))
    log = _logger(f"tcp/127.0.0.1:{port}", "--record", str(path), robot=robot)
    try:
        _wait_ready(log, 60.0)
        out, err = sim.communicate(timeout=150)
        assert sim.returncode == 0, err[-3000:]
    finally:
        kill_sim(sim)
        if log.poll() is None:
            log.send_signal(signal.SIGINT)   # Ctrl-C: the file is finished
        log.communicate(timeout=30)
    assert log.returncode == 0
    truth = [r.message for r in read_recording(path) if r.key.endswith(keys.SIM_CHAIN_TRUTH)]
    # the recorder was there from the world's t = 0 (its first truth, seq 0) on
    assert truth and truth[0].seq == 0, "the recording missed the run's start"
    return path


def _replay_json(path: Path, *extra: str) -> dict:
    done = _softfuse("replay", "--fast", "--robot-file", "arm3", str(path), "--json", *extra)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def replayed(recorded) -> dict:
    return _replay_json(recorded)


@pytest.mark.timeout(300)
def test_replay_matches_eval_on_the_same_scenario_and_the_live_estimate(recorded, replayed,
                                                                         tmp_path):
    """Replay of the recorded arm3_open run, per segment, against ``softfuse eval`` of the same
    scenario cut to the same 8 s (settle 2 s, same seed). They differ, within the tolerances:
    eval's IMU readings are the scenario's model at exact times; the run's come from the
    chain_imu service reading emulated chips over the router, stamped on the wall clock,
    following a truth that reaches them tens of ms late on a loaded machine, at the rate the
    service manages (read errors are retried); the set points are the recorded
    segment/{j}/valves/applied, not the scenario's at every tick. On a quiet machine they
    agree within 0.01 deg (eval 0.054/0.080/0.069, replay 0.064/0.072/0.076 deg); with the
    machine loaded by other work a segment's bend RMSE of the live run has been seen at
    0.26 deg (both estimates, on the same late IMU data), hence 0.3 deg (eval plus 0.3 stays
    within issue 17's 0.5 deg). The replay's own plumbing is held against the live estimate,
    the same fusion on the same messages (REPLAYED_VS_LIVE_DEG says why 0.3 deg)."""
    text = Path(default_chain_scenarios_path()).read_text()
    line = "duration_s = 63.0                 # rest, then six half periods of 10 s each\n"
    head = "[scenario.arm3_open]\n"
    assert text.count(head + 'input = "pressure"\n' + line) == 1
    scenarios = tmp_path / "arm8.toml"
    scenarios.write_text(text.replace(head + 'input = "pressure"\n' + line,
                                      head + 'input = "pressure"\n'
                                      f"duration_s = {DURATION_S}\n"))
    done = _softfuse("eval", "--robot-file", "arm3", "--scenarios", str(scenarios), "arm3_open",
                     "--json")
    assert done.returncode == 0, done.stderr
    evaluated = json.loads(done.stdout)["scenarios"][0]
    r = replayed
    assert r["robot"] == "arm3" and r["n_segments"] == 3 and r["truth"] == keys.SIM_CHAIN_TRUTH
    assert r["replayed"]["calibrated"] and r["replayed"]["estimates"] >= 0.8 * 100 * DURATION_S
    for mine, live in zip(r["replayed"]["segments"], r["live"]["segments"], strict=True):
        assert abs(mine["bend_rmse_deg"] - live["bend_rmse_deg"]) <= REPLAYED_VS_LIVE_DEG, r
    assert all(d <= REPLAYED_VS_LIVE_DEG for d in r["replayed_vs_live_bend_rms_deg"]), r
    for source in ("replayed", "live"):
        got = r[source]
        assert len(got["segments"]) == 3
        for mine, theirs in zip(got["segments"], evaluated["segments"], strict=True):
            assert math.isfinite(mine["bend_rmse_deg"]), r
            assert abs(mine["bend_rmse_deg"] - theirs["bend_rmse_deg"]) <= BEND_TOLERANCE_DEG, (
                source, mine, theirs)
            if mine["direction_rmse_deg"] is not None and theirs["direction_rmse_deg"] is not None:
                assert abs(mine["direction_rmse_deg"] - theirs["direction_rmse_deg"]) <= (
                    DIRECTION_TOLERANCE_DEG), (source, mine, theirs)
            assert 0.0 < mine["mean_bend_sigma_deg"] < 1.0
        assert abs(got["tip_rmse_mm"] - evaluated["tip_rmse_mm"]) <= TIP_TOLERANCE_MM, (
            source, got, evaluated)
    # the baselines ran on the recorded rounds, and are as much worse than the fusion as
    # eval's are (eval on 63 s: wires 11 mm, accelerometers 16 mm at the tip)
    for kind in ("wires", "accel"):
        assert r["baselines"][kind]["tip_rmse_mm"] > 3 * r["replayed"]["tip_rmse_mm"], r
        assert abs(r["baselines"][kind]["tip_rmse_mm"]
                   - evaluated["baselines"][kind]["tip_rmse_mm"]) <= 10.0, (r, evaluated)


def test_replay_prints_a_table_per_segment(recorded, replayed):
    done = _softfuse("replay", "--fast", "--robot-file", "arm3", str(recorded))
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert "scored against sim/chain_truth" in lines[0]
    for j, segment in enumerate(replayed["replayed"]["segments"], 1):
        row = next(x.split() for x in lines if x.split()[:3] == [str(j), "replayed", "(offline)"])
        assert float(row[3]) == pytest.approx(segment["bend_rmse_deg"], abs=5e-4)
    assert any(x.split()[:3] == ["3", "live", "chain/estimate"] for x in lines)
    assert any(x.strip().startswith("tip RMSE [mm]") for x in lines)


def test_report_writes_a_figure_per_segment_and_the_tip(recorded, replayed, tmp_path):
    out = tmp_path / "report"
    done = _softfuse("report", "--robot-file", "arm3", str(recorded), "-o", str(out))
    assert done.returncode == 0, done.stderr
    names = ["segment1.png", "segment2.png", "segment3.png", "tip_error.png"]
    page = (out / "index.html").read_text()
    for name in names:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert f"src='{name}'" in page
    bend = replayed["replayed"]["segments"][2]["bend_rmse_deg"]
    assert f"<td>segment 3: bend RMSE [deg]</td><td>{bend:.3f}</td>" in page


def test_a_recording_without_truth_is_replayed_and_says_so(recorded, tmp_path):
    """The same run without sim/chain_truth (as a real arm's recording would be)."""
    path = tmp_path / "no_truth.mcap"
    counts = {"imu": 0, "live_estimate": 0}
    with RecordingWriter(path) as writer:
        for r in read_recording(recorded):
            if r.key.endswith(keys.SIM_CHAIN_TRUTH):
                continue
            writer.write(r.key, r.message, r.log_time_ns)
            counts["imu"] += isinstance(r.message, ImuRaw)
            counts["live_estimate"] += r.key.endswith(keys.CHAIN_ESTIMATE)
    r = _replay_json(path)
    assert r["truth"] is None and "no sim/chain_truth" in r["note"]
    assert r["samples"]["imu"] == counts["imu"] > 0
    assert r["samples"]["live_estimate"] == counts["live_estimate"] > 0
    assert r["samples"]["truth"] == 0
    for source in ("replayed", "live"):
        assert r[source]["tip_rmse_mm"] is None
        for s in r[source]["segments"]:
            assert s["bend_rmse_deg"] is None and 0.0 < s["mean_bend_sigma_deg"] < 1.0
    assert r["baselines"] == {} and "sim/chain_truth" in r["baselines_not_run"]
    assert all(d <= REPLAYED_VS_LIVE_DEG for d in r["replayed_vs_live_bend_rms_deg"])
    out = tmp_path / "report"
    done = _softfuse("report", "--robot-file", "arm3", str(path), "-o", str(out))
    assert done.returncode == 0, done.stderr
    assert (out / "segment1.png").exists() and not (out / "tip_error.png").exists()
    assert "no sim/chain_truth" in (out / "index.html").read_text()


# ---- synthetic recordings: the error paths, and re-publishing ---------------------------------

ROBOT = "replaytest"


def _arm_messages(n_segments: int = 3, rounds: int = 20) -> list[tuple[str, object]]:
    """A few reading rounds of an arm at rest: every IMU, every segment's wires and set
    points, the truth."""
    out: list[tuple[str, object]] = []
    t0 = 1_700_000_000_000_000_000
    for k in range(rounds):
        t_ns = t0 + k * 10_000_000
        for device in ["base", *(f"end{j}" for j in range(1, n_segments + 1))]:
            out.append((keys.imu_raw(device), ImuRaw(t_ns=t_ns, seq=k, device=device,
                                                     accel_mps2=(0.0, 0.0, -9.8),
                                                     gyro_rps=(0.0, 0.0, 0.0))))
        for j in range(1, n_segments + 1):
            out.append((keys.segment_wire(j), SegmentWires(t_ns=t_ns, seq=k, segment=j,
                                                           lengths_m=(0.1, 0.1, 0.1),
                                                           raw_codes=(0, 0, 0))))
            out.append((keys.segment_valves(j, "applied"), PressureCommand(
                t_ns=t_ns, seq=k, pressure_pa=(0.0, 0.0, 0.0), t_source_ns=0)))
        out.append((keys.SIM_CHAIN_TRUTH, SimChainTruth(
            t_ns=t_ns, seq=k, tip_position_m=(0.0, 0.0, 0.2 * n_segments),
            segments=[SegmentTruth(bend_x_rad=0.0, bend_y_rad=0.0, rate_x_rps=0.0,
                                   rate_y_rps=0.0, accel_x_rps2=0.0, accel_y_rps2=0.0)
                      for _ in range(n_segments)])))
    return out


def _write(path: Path, messages: list[tuple[str, object]]) -> Path:
    with RecordingWriter(path) as writer:
        for key, m in messages:
            writer.write(keys.full_key(ROBOT, key), m)
    return path


@pytest.fixture
def arm_recording(tmp_path) -> Path:
    return _write(tmp_path / "arm.mcap", _arm_messages())


@pytest.fixture
def planar_recording(tmp_path) -> Path:
    messages = []
    for k in range(20):
        t_ns = 1_700_000_000_000_000_000 + k * 10_000_000
        for device in ("base", "tip"):
            messages.append((keys.imu_raw(device), ImuRaw(t_ns=t_ns, seq=k, device=device,
                                                          accel_mps2=(0.0, 0.0, 9.8),
                                                          gyro_rps=(0.0, 0.0, 0.0))))
        messages.append((keys.IMU_ANGLES, ImuAngles(
            t_ns=t_ns, seq=k, theta_accel_rad=0.0, theta_gyro_rad=0.0, omega_gyro_rps=0.0,
            accel_norm_base_mps2=9.8, accel_norm_tip_mps2=9.8)))
    return _write(tmp_path / "planar.mcap", messages)


@pytest.mark.parametrize("args, says", [
    (["replay", "--fast", "--robot-file", "arm3", "{planar}"],
     "no arm streams (imu/end{j}/raw, segment/{j}/wire, chain/estimate, sim/chain_truth): a "
     "recording of the planar robot? Replay it without --robot-file"),
    (["replay", "--fast", "{arm}"], "give its robot file, softfuse replay --robot-file"),
    (["report", "{arm}", "-o", "{out}"], "give its robot file, softfuse report --robot-file"),
    (["replay", "--fast", "--robot-file", "arm2", "{arm}"],
     "the recorded arm has 3 segments (imu/end3/raw), the robot file arm2"),
    (["report", "--robot-file", "arm2", "{arm}", "-o", "{out}"],
     "the recorded arm has 3 segments"),
    (["replay", "--robot-file", "arm3", "{arm}"], "re-runs the arm's chain fusion offline: "
     "add --fast"),
    (["replay", "--fast", "--robot-file", "arm3", "--estimator", "rekf", "{arm}"],
     "--estimator and --rig are the planar robot's"),
    (["replay", "--fast", "--robot-file", "arm9", "{arm}"], "no packaged robot 'arm9'"),
    (["replay", "--fast", "--robot-file", "arm3", "{missing}"], "cannot open"),
])
def test_bad_input_is_a_clear_error(args, says, arm_recording, planar_recording, tmp_path):
    paths = {"arm": str(arm_recording), "planar": str(planar_recording),
             "out": str(tmp_path / "out"), "missing": str(tmp_path / "nothing.mcap")}
    done = _softfuse(*[a.format(**paths) if a.startswith("{") else a for a in args])
    assert done.returncode == 2, (done.stdout, done.stderr)
    command = args[0]
    assert done.stderr.startswith(f"softfuse {command}: "), done.stderr
    assert says in done.stderr and "Traceback" not in done.stderr


def test_an_arm_recording_without_the_robot_file_names_the_key_that_says_so(arm_recording):
    done = _softfuse("replay", "--fast", str(arm_recording))
    assert done.returncode == 2
    assert done.stderr.strip() == (
        f"softfuse replay: {arm_recording}: an arm's recording (imu/end1/raw): give its robot "
        "file, softfuse replay --robot-file FILE|NAME (e.g. arm3)")


def test_the_synthetic_arm_at_rest_is_replayed_at_rest(arm_recording):
    """Twenty rounds at rest (0.19 s, all inside the rest calibration): nothing to score after
    settling, every sample counted, the estimate straight."""
    r = _replay_json(arm_recording)
    assert r["samples"] == {"imu": 80, "wire": 60, "valves": 60, "truth": 20,
                            "live_estimate": 0}
    assert r["live"] is None and r["replayed"]["estimates"] > 0
    assert all(s["bend_rmse_deg"] is None for s in r["replayed"]["segments"])


def test_replay_without_fast_republishes_every_message_of_an_arm(arm_recording, tmp_path):
    """The republish path needs nothing of the arm: every recorded message, whatever its key,
    goes out as the MessagePack it was, in the recorded order per key."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _spawn("router", "--listen", endpoint)
    expected: dict[str, list[bytes]] = {}
    for r in read_recording(arm_recording):
        expected.setdefault(r.key, []).append(encode(r.message))
    got: dict[str, list[bytes]] = {}
    lock = threading.Lock()

    def on_sample(sample) -> None:  # noqa: ANN001 - a zenoh.Sample
        with lock:
            got.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())

    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        settings = ZenohSettings(mode="client", connect=[endpoint])
        with open_session(settings) as session:
            sub = session.declare_subscriber(keys.all_keys(ROBOT), on_sample)
            done = _softfuse("replay", str(arm_recording), "--connect", endpoint,
                             "--speed", "1")
            assert done.returncode == 0, done.stderr
            total = sum(len(v) for v in expected.values())
            assert f"re-published {total} messages" in done.stdout
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                with lock:
                    if sum(len(v) for v in got.values()) >= total:
                        break
                time.sleep(0.05)
            sub.undeclare()
    finally:
        _stop(router)
    assert got == expected
