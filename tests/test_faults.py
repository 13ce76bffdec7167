"""Faults, each with its measured figure over repeated trials: the controller killed (the
valves vent on their watchdog), the fusion, an imu or the wire service killed under the
supervisor (restarted, their output resumes), the router killed (restarted, every service
reconnects by itself).

Both are soak tests (``-m soak``): the default run repeats each trial ``soak_trials(3)``
times, which still catches a regression; ``make soak`` (``SOFTFUSE_SOAK_TRIALS=20``) gives the
issue's 20 trials."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import threading
import time

import pytest
import zenoh

from conftest import (
    _spawn,
    _spawn_emulated,
    _stop,
    free_port,
    kill_sim,
    soak_trials,
    start_sim,
    wait_until,
)
from model.parameters import PSI_TO_PA
from orchestration.hosts import default_hosts_text
from orchestration.supervisor import wait_for_tcp
from schemas import (
    PressureCommand,
    Reference,
    ReferenceMode,
    ValveState,
    ValveStatus,
    decode,
    encode,
    keys,
)
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session
from sim.scenario import default_scenarios_path

TRIALS = soak_trials(3)  # SIGKILLs of lqg
WATCHDOG_MS = 100.0


class Statuses:
    """valves/status, and the newest valves/applied (what the valves last wrote to the DAC)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[ValveStatus] = []
        self.applied: PressureCommand | None = None

    def on_sample(self, sample: zenoh.Sample) -> None:
        m = decode(str(sample.key_expr), sample.payload.to_bytes())
        with self.lock:
            if isinstance(m, PressureCommand):
                self.applied = m
            else:
                self.items.append(m)

    def applied_p3(self) -> float:
        with self.lock:
            return self.applied.pressure_pa[2] if self.applied is not None else 0.0

    def latest(self) -> ValveStatus | None:
        with self.lock:
            return self.items[-1] if self.items else None

    def first_after(self, t_ns: int, state: ValveState) -> ValveStatus | None:
        with self.lock:
            return next((s for s in self.items if s.t_ns >= t_ns and s.state == state), None)


@pytest.mark.soak
def test_killing_the_controller_vents_the_valves_within_the_watchdog(endpoint):
    """SIGKILL of lqg, TRIALS times: the valve service vents within watchdog_ms + 50 ms."""
    robot = "killtest"
    router = _spawn("router", "--listen", endpoint)
    procs = [router]
    vent_ms: list[float] = []
    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        common = ["--robot", robot, "--mode", "client", "--connect", endpoint]
        valves = _spawn_emulated("valves", *common)  # its buses: the simulated robot's
        procs.append(valves)
        statuses = Statuses()
        with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session:
            subs = [session.declare_subscriber(keys.full_key(robot, key), statuses.on_sample)
                    for key in (keys.VALVES_STATUS, keys.VALVES_APPLIED)]
            ref_pub = session.declare_publisher(keys.full_key(robot, keys.CONTROL_REFERENCE))
            stop = threading.Event()

            def reference() -> None:  # an operator's constant 10 psi, open loop, at 50 Hz
                while not stop.wait(0.02):
                    ref_pub.put(encode(Reference(t_ns=time.time_ns(),
                                                 mode=ReferenceMode.PRESSURE,
                                                 pressure_ref_pa=(0.0, 0.0, 10 * PSI_TO_PA))))

            feeder = threading.Thread(target=reference, daemon=True)
            feeder.start()
            try:
                for _ in range(TRIALS):
                    lqg = _spawn("run", "lqg", *common)  # the default: follow control/reference
                    procs.append(lqg)  # stopped at the end if a trial fails before the kill
                    assert wait_until(lambda: (s := statuses.latest()) is not None
                                      and s.state == ValveState.ARMED
                                      and s.output_pa[2] > 5 * PSI_TO_PA, 20.0)
                    # killed in steady commanding: the slew-limited ramp has reached the
                    # operator's 10 psi on the DAC
                    assert wait_until(lambda: statuses.applied_p3() == pytest.approx(
                        10 * PSI_TO_PA), 5.0), statuses.applied_p3()
                    killed_ns = time.time_ns()
                    os.kill(lqg.pid, signal.SIGKILL)
                    lqg.wait(timeout=5)
                    assert wait_until(lambda k=killed_ns: statuses.first_after(
                        k, ValveState.VENTED) is not None, 5.0)
                    vented = statuses.first_after(killed_ns, ValveState.VENTED)
                    vent_ms.append((vented.t_ns - killed_ns) * 1e-6)
                    assert vented.output_pa == (0.0, 0.0, 0.0)
            finally:
                stop.set()
                feeder.join()
            for sub in subs:
                sub.undeclare()
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                _stop(p)
    print(f"\nlqg SIGKILL -> valves vented, {TRIALS} trials: max {max(vent_ms):.1f} ms, "
          f"median {sorted(vent_ms)[TRIALS // 2]:.1f} ms, min {min(vent_ms):.1f} ms")
    assert max(vent_ms) <= WATCHDOG_MS + 50.0


KILL_ROUNDS = soak_trials(3)  # SIGKILLs of each of fusion, imu and wire
ROUTER_KILLS = 3
HEALTHY_AFTER_S = 2.0  # the test host's restart policy: every kill meets the first backoff
#: the longest the run may take: the start, about 5 s a round of kills and 3 s a router kill,
#: with room for a loaded machine; the test ends it (Ctrl-C) once the kills are done
RUN_LIMIT_S = 60.0 + 8.0 * KILL_ROUNDS + 6.0 * ROUTER_KILLS


@pytest.mark.soak
@pytest.mark.timeout(RUN_LIMIT_S + 240)
def test_fusion_imu_wire_and_router_killed_under_the_supervisor_recover(tmp_path):
    """In a running softfuse sim: SIGKILL of fusion, imu and wire in turn, KILL_ROUNDS times
    each, then of the router 3 times. Each is restarted by the supervisor and its output flows
    again within 2 s; the estimate never stops while imu or wire is down; every other service
    reconnects by itself (nothing else restarts); the estimate stays accurate over the run."""
    port = free_port()
    robot = f"fault{port}"
    hosts = tmp_path / "hosts.toml"
    hosts.write_text(default_hosts_text(port, robot)
                     + f"\n[hosts.sim.restart]\nhealthy_after_s = {HEALTHY_AFTER_S}\n")
    duration_s = RUN_LIMIT_S
    scenarios = tmp_path / "long.toml"
    scenarios.write_text(default_scenarios_path().read_text()
                         .replace("duration_s = 60.0", f"duration_s = {duration_s}"))
    sim = start_sim("--scenarios", str(scenarios), "--hosts", str(hosts),
                    "--duration", str(duration_s), "--json")
    arrivals: dict[str, list[float]] = {"fusion": [], "imu": [], "wire": []}
    lock = threading.Lock()
    source_of = {keys.full_key(robot, keys.STATE_ESTIMATE): "fusion",
                 keys.full_key(robot, keys.IMU_ANGLES): "imu",
                 keys.full_key(robot, keys.WIRE_SAMPLE): "wire"}

    def arrival_of(source: str):  # noqa: ANN202 - a zenoh callback
        def on_sample(_sample: zenoh.Sample) -> None:  # light: the machine is busy enough
            with lock:
                arrivals[source].append(time.monotonic())
        return on_sample

    def first_after(source: str, t0: float) -> float | None:
        with lock:
            return next((t for t in arrivals[source] if t > t0), None)

    def longest_gap(source: str, t0: float, t1: float) -> float:
        with lock:
            ts = [t0] + [t for t in arrivals[source] if t0 <= t <= t1] + [t1]
        return max(b - a for a, b in zip(ts, ts[1:], strict=False))

    def pid_of(pattern: str) -> int:
        out = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True)
        pids = [int(p) for p in out.stdout.split()]
        assert len(pids) == 1, (pattern, pids)
        return pids[0]

    resumed: dict[str, list[float]] = {"fusion": [], "imu": [], "wire": [], "router": []}
    estimate_gaps: list[float] = []
    endpoint = f"tcp/127.0.0.1:{port}"
    try:
        with open_session(ZenohSettings(mode="client", connect=[endpoint]),
                          threading.Event()) as session:
            subs = [session.declare_subscriber(key, arrival_of(source))
                    for key, source in source_of.items()]
            assert wait_until(lambda: len(arrivals["fusion"]) > 300, 40.0)
            # fusion, imu, wire in turn: each process runs > HEALTHY_AFTER_S between its kills
            for _ in range(KILL_ROUNDS):
                for name in ("fusion", "imu", "wire"):
                    # the sim host is emulated: python -m sim.emulated_host NAME ...
                    os.kill(pid_of(f"emulated_host {name} .*--robot {robot} "), signal.SIGKILL)
                    killed = time.monotonic()
                    # what the dead process published in its last moments is on the wire for
                    # a few ms at most; the restart waits 0.5 s: 50 ms cannot confuse them
                    assert wait_until(lambda n=name, k=killed: first_after(n, k + 0.05)
                                      is not None, 20.0), name
                    back = first_after(name, killed + 0.05)
                    resumed[name].append(back - killed)
                    if name != "fusion":  # the fusion carries on from the other sensors
                        estimate_gaps.append(longest_gap("fusion", killed, back))
                    time.sleep(1.0)
            for _ in range(ROUTER_KILLS):
                os.kill(pid_of(f"router --listen {endpoint}"), signal.SIGKILL)
                killed = time.monotonic()
                assert wait_until(lambda k=killed: first_after("fusion", k + 0.05) is not None,
                                  20.0)
                resumed["router"].append(first_after("fusion", killed + 0.05) - killed)
                time.sleep(HEALTHY_AFTER_S + 0.5)
            for sub in subs:
                sub.undeclare()
        assert sim.poll() is None, "the run ended before the kills did"
        sim.send_signal(signal.SIGINT)  # Ctrl-C: softfuse sim stops and reports
        out, err = sim.communicate(timeout=120)
    finally:
        kill_sim(sim)
    assert sim.returncode == 0, err[-3000:]
    result = json.loads(out.strip().splitlines()[-1])
    summary = {name: f"max {max(v):.2f} s, median {sorted(v)[len(v) // 2]:.2f} s over {len(v)}"
               for name, v in resumed.items()}
    print(f"\nSIGKILL -> flowing again: {summary}; longest estimate gap while imu or wire "
          f"was down {max(estimate_gaps) * 1e3:.0f} ms; restarts {result['restarts']}; "
          f"RMSE over the run {result['rmse_deg']}")
    for name in ("fusion", "imu", "wire"):
        assert len(resumed[name]) == KILL_ROUNDS
        assert max(resumed[name]) <= 2.0, (name, resumed[name])
    assert max(estimate_gaps) <= 0.25, estimate_gaps  # 100 Hz estimates, never a real stop
    assert max(resumed["router"]) <= 2.0, resumed["router"]
    # nothing but what was killed went down, and each came back once per kill
    assert result["restarts"] == {"fusion": KILL_ROUNDS, "imu": KILL_ROUNDS,
                                  "wire": KILL_ROUNDS, "router": ROUTER_KILLS}
    # the restarted imu and wire took their rest calibration along instead of re-zeroing on
    # a bent robot: the estimate stays accurate over the whole run
    assert result["rmse_deg"]["rekf"] < 0.5
