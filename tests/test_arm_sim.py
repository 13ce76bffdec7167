"""``softfuse sim --robot-file``: an arm's world and its chain fusion as processes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import free_port, kill_sim, start_sim
from orchestration.hosts import default_hosts_text


@pytest.mark.timeout(180)
def test_softfuse_sim_runs_an_arm_and_scores_it_against_its_truth(tmp_path):
    """arm3_open's first 12 s through the router: chain_world publishes the arm's set points
    and truth, chain_imu and chain_wire read the IMUs and the wires through their drivers on
    emulated chips, chain_fusion estimates; every segment within issue 17's targets."""
    hosts = tmp_path / "hosts.toml"
    port = free_port()
    hosts.write_text(default_hosts_text().replace("127.0.0.1:7447", f"127.0.0.1:{port}")
                     .replace('robot = "trunk"', f'robot = "arm{port}"'))
    sim = start_sim("--robot-file", "arm3", "--duration", "12", "--json", "--hosts", str(hosts))
    try:
        out, err = sim.communicate(timeout=150)
    finally:
        kill_sim(sim)
    assert sim.returncode == 0, err[-3000:]
    assert "Traceback" not in err
    r = json.loads(out.strip().splitlines()[-1])
    assert r["robot"] == "arm3" and r["scenario"] == "arm3_open" and r["calibrated"]
    assert r["estimates"] >= 0.8 * 50 * 12  # 50 Hz from the first sample on
    assert r["decode_errors"] == 0 and r["restarts"] == {}
    assert len(r["segments"]) == 3
    for s in r["segments"]:
        assert s["bend_rmse_deg"] <= 0.5, r  # issue 17: <= 0.5 deg per segment
        assert s["direction_rmse_deg"] is None or s["direction_rmse_deg"] <= 3.0, r
    # (the 2-sigma coverage is reported, not held: on a machine loaded by other work the
    # world process falls behind the wall clock, the emulated IMU chips read a truth up to
    # 50 ms old at their own stamps, and coverage has been seen to fall to 0.3-0.6 while the
    # bends stayed within 0.25 deg)
    assert r["counters"]["chain_fusion"]["calibration_without_imus"] == 0
    assert r["tip_rmse_mm"] <= 3.0, r
    # the wires came through chain_wire's ADS1263 (the world publishes none): every segment's,
    # at most of its 100 Hz, each with its raw codes
    assert "read_errors" in r["counters"]["chain_wire"], r["counters"]
    assert sorted(r["wire_messages"]) == ["1", "2", "3"], r
    assert all(n >= 0.8 * 100 * 12 for n in r["wire_messages"].values()), r
    assert r["wire_messages_without_codes"] == 0, r


@pytest.mark.timeout(240)
def test_softfuse_sim_closes_the_arms_loop_through_its_services(tmp_path):
    """arm3_circle: chain_world plays the tip circle on chain/reference and takes chain_lqg's
    segment/{j}/valves/command as its set points; the estimate and the tracking are scored.
    Real-time processes on a 2-core machine: the bounds hold with the machine loaded (the
    quiet machine's figures are in the README)."""
    hosts = tmp_path / "hosts.toml"
    port = free_port()
    hosts.write_text(default_hosts_text().replace("127.0.0.1:7447", f"127.0.0.1:{port}")
                     .replace('robot = "trunk"', f'robot = "arm{port}"'))
    sim = start_sim("--robot-file", "arm3", "--scenario", "arm3_circle", "--duration", "25",
                    "--json", "--hosts", str(hosts))
    try:
        out, err = sim.communicate(timeout=200)
    finally:
        kill_sim(sim)
    assert sim.returncode == 0, err[-3000:]
    assert "Traceback" not in err
    r = json.loads(out.strip().splitlines()[-1])
    assert r["scenario"] == "arm3_circle" and r["restarts"] == {}
    for s in r["segments"]:
        assert s["bend_rmse_deg"] <= 0.5, r
    # the loop is closed: with no commands the arm hangs straight, the circle's radius away
    assert r["tip_tracking_rmse_mm"] is not None and r["tip_tracking_rmse_mm"] <= 10.0, r


@pytest.mark.parametrize("args, says", [
    (["--robot-file", "arm9"], "no packaged robot 'arm9' (known: arm2, arm3"),
    (["--robot-file", "arm2", "--scenario", "arm3_open"], "is 'arm3', not the robot file"),
    (["--robot-file", "arm3", "--estimator", "ekf"], "do not go with --robot-file"),
])
def test_softfuse_sim_says_what_is_wrong_with_an_arm_run(args, says):
    done = subprocess.run([sys.executable, "-m", "orchestration.cli", "sim", *args],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert says in done.stderr and "Traceback" not in done.stderr
