"""``softfuse sim --robot-file``: an arm's world and its chain fusion as processes."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from conftest import free_port, kill_sim, peer, start_sim, wait_matching, wait_until
from orchestration.hosts import default_hosts_text
from orchestration.supervisor import wait_for_tcp
from schemas import (
    EStop,
    EStopAction,
    PressureCommand,
    SimChainTruth,
    ValveState,
    ValveStatus,
    decode,
    encode,
    keys,
)
from services.runtime.session import open_session


def _private_hosts(tmp_path) -> tuple[str, int]:  # noqa: ANN001
    """The packaged hosts file on a port and robot name of this test's own."""
    hosts = tmp_path / "hosts.toml"
    port = free_port()
    hosts.write_text(default_hosts_text(port, f"arm{port}"))
    return str(hosts), port


def _arm_sim_json(tmp_path, timeout_s: float, *args: str) -> dict:  # noqa: ANN001
    """``softfuse sim --robot-file arm3 ARGS --json`` on a private port, to its end: its JSON
    report (it exited 0 and printed no traceback)."""
    hosts, _port = _private_hosts(tmp_path)
    sim = start_sim("--robot-file", "arm3", *args, "--json", "--hosts", hosts)
    try:
        out, err = sim.communicate(timeout=timeout_s)
    finally:
        kill_sim(sim)
    assert sim.returncode == 0, err[-3000:]
    assert "Traceback" not in err
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.timeout(180)
def test_softfuse_sim_runs_an_arm_and_scores_it_against_its_truth(tmp_path):
    """arm3_open's first 12 s through the router: chain_world publishes the arm's set points
    and truth, chain_imu and chain_wire read the IMUs and the wires through their drivers on
    emulated chips, chain_fusion estimates; every segment within issue 17's targets."""
    r = _arm_sim_json(tmp_path, 150, "--duration", "12")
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
    """arm3_circle: chain_world plays the tip circle on chain/reference; chain_lqg's
    segment/{j}/valves/command go through a valve service per segment (valves.1 .. valves.3
    on the sim host, each with its own emulated MCP4728 and ADS1263), whose DACs set the
    regulators the world follows; the estimate and the tracking are scored. Real-time
    processes on a 2-core machine: the bounds hold with the machine loaded (the quiet
    machine's figures are in the README)."""
    r = _arm_sim_json(tmp_path, 200, "--scenario", "arm3_circle", "--duration", "25")
    print(f"\narm3_circle through the valves: bends "
          f"{[s['bend_rmse_deg'] for s in r['segments']]} deg, tip tracking "
          f"{r['tip_tracking_rmse_mm']} mm, latency {r.get('latency_ms')}")
    assert r["scenario"] == "arm3_circle" and r["restarts"] == {}
    assert r["decode_errors"] == 0, r
    for s in r["segments"]:
        assert s["bend_rmse_deg"] <= 0.5, r
    # the loop is closed through the valves: with no commands reaching the DACs the arm hangs
    # straight, the circle's radius away
    assert r["tip_tracking_rmse_mm"] is not None and r["tip_tracking_rmse_mm"] <= 5.0, r
    # one Health per process: the three valve instances each on a key of its own
    assert {"valves.1", "valves.2", "valves.3", "chain_world", "chain_lqg"} <= set(r["health"])
    assert "valves" not in r["health"], r["health"]
    # the DAC writes of every segment's valves were heard (the world publishes no applied)
    assert {"estimate_p50", "estimate_p99", "command_p50", "command_p99"} <= set(
        r["latency_ms"]), r["latency_ms"]


class _Valves:
    """Every segment's valve status and regulator set points, and the arm's chamber
    pressures, as they arrive (monotonic arrival time)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.status: dict[int, list[tuple[float, ValveStatus]]] = {1: [], 2: [], 3: []}
        self.regulators: dict[int, list[tuple[float, PressureCommand]]] = {1: [], 2: [], 3: []}
        self.chambers: list[tuple[float, list[tuple[float, float, float]]]] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        m = decode(key, sample.payload.to_bytes())  # undecodable: the test fails
        now = time.monotonic()
        with self.lock:
            if isinstance(m, SimChainTruth):
                self.chambers.append((now, [s.pressure_pa for s in m.segments]))
                return
            j = keys.segment_of(key)
            (self.status if isinstance(m, ValveStatus) else self.regulators)[j].append((now, m))

    def newest_chamber_pa(self) -> float:
        """The fullest chamber of the arm in the newest truth [Pa]."""
        with self.lock:
            return max(max(p) for p in self.chambers[-1][1]) if self.chambers else 0.0

    def all_in(self, state: ValveState, after: float = 0.0) -> bool:
        with self.lock:
            return all(any(t >= after and m.state == state for t, m in rows)
                       for rows in self.status.values())


@pytest.mark.timeout(240)
def test_an_estop_on_the_robots_key_vents_every_segment_of_the_running_arm(tmp_path):
    """arm3_circle through the valve services; once all three are armed by chain_lqg, an
    operator's EStop on valves/estop: every segment's valves say estop, the set points its
    DAC gives the world's regulators drop to 0 at once (within the safety bound of 1 s) and
    stay there while chain_lqg keeps commanding, and the world's chambers empty."""
    hosts, port = _private_hosts(tmp_path)
    robot = f"arm{port}"
    sim = start_sim("--robot-file", "arm3", "--scenario", "arm3_circle", "--duration", "14",
                    "--json", "--hosts", hosts)
    done: dict[str, str] = {}

    def read_pipes() -> None:  # meanwhile: a full pipe would stall the processes writing to it
        done["out"], done["err"] = sim.communicate(timeout=200)

    reader = threading.Thread(target=read_pipes)
    reader.start()
    seen = _Valves()
    try:
        assert wait_for_tcp(f"tcp/127.0.0.1:{port}", 30.0, threading.Event())
        with open_session(peer(connect=[f"tcp/127.0.0.1:{port}"])) as session:
            subs = [session.declare_subscriber(keys.full_key(robot, key), seen.on_sample)
                    for key in ("segment/*/valves/status", "segment/*/sim/regulators",
                                keys.SIM_CHAIN_TRUTH)]
            estop = session.declare_publisher(keys.full_key(robot, keys.VALVES_ESTOP))
            try:
                assert wait_until(lambda: seen.all_in(ValveState.ARMED), 90.0), seen.status
                # the controller drives the arm: its chambers fill
                assert wait_until(lambda: seen.newest_chamber_pa() > 10e3, 10.0), (
                    seen.chambers[-3:])
                assert wait_matching(estop)
                sent = time.monotonic()
                for k in range(3):
                    estop.put(encode(EStop(t_ns=time.time_ns(), seq=k,
                                           action=EStopAction.ENGAGE, operator="test",
                                           reason="arm e-stop test")))
                assert wait_until(lambda: seen.all_in(ValveState.ESTOP, sent), 5.0), seen.status
                time.sleep(3.0)  # the chambers' deflation lag is 0.35 s
            finally:
                estop.undeclare()
                for sub in subs:
                    sub.undeclare()
    finally:
        reader.join(timeout=200)
        kill_sim(sim)
    assert sim.returncode == 0, done.get("err", "")[-3000:]
    assert "Traceback" not in done["err"]
    for j in (1, 2, 3):
        after = [(t, m) for t, m in seen.regulators[j] if t >= sent]
        assert after, f"segment {j}: no set points after the estop"
        first_zero = next(t for t, m in after if m.pressure_pa == (0.0, 0.0, 0.0))
        assert first_zero - sent <= 1.0, (j, first_zero - sent)
        # from then on nothing but zeros, however chain_lqg commands
        assert all(m.pressure_pa == (0.0, 0.0, 0.0) for t, m in after if t >= first_zero), j
        # (a status the loop built just before the estop may still be on its way)
        states = {m.state for t, m in seen.status[j] if t >= first_zero + 0.1}
        assert states == {ValveState.ESTOP}, (j, states)
    # the world followed the regulators: every chamber of every segment has emptied
    late = [ps for t, ps in seen.chambers if t >= sent + 2.5]
    assert late, "no truth 2.5 s after the estop"
    assert max(max(p) for p in late[-1]) < 1e3, late[-1]
    r = json.loads(done["out"].strip().splitlines()[-1])
    assert r["restarts"] == {} and r["decode_errors"] == 0, r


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
