"""Faults, each with its measured figure: the controller killed (the valves vent on their
watchdog), the fusion killed under the supervisor (restarted, estimates resume), the router
killed (restarted, every service reconnects by itself)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import zenoh
from test_integration_processes import _spawn, _stop

from conftest import free_port, wait_until
from model.parameters import PSI_TO_PA
from orchestration.hosts import default_hosts_text
from orchestration.supervisor import wait_for_tcp
from schemas import (
    Reference,
    ReferenceMode,
    SchemaError,
    ValveState,
    ValveStatus,
    decode,
    encode,
    keys,
)
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session
from sim.scenario import default_scenarios_path

TRIALS = 20
WATCHDOG_MS = 100.0


class Statuses:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[ValveStatus] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        m = decode(str(sample.key_expr), sample.payload.to_bytes())
        with self.lock:
            self.items.append(m)

    def latest(self) -> ValveStatus | None:
        with self.lock:
            return self.items[-1] if self.items else None

    def first_after(self, t_ns: int, state: ValveState) -> ValveStatus | None:
        with self.lock:
            return next((s for s in self.items if s.t_ns >= t_ns and s.state == state), None)


def test_killing_the_controller_vents_the_valves_within_the_watchdog(endpoint):
    """SIGKILL of lqg, 20 times: the valve service vents within watchdog_ms + 50 ms."""
    robot = "killtest"
    router = _spawn("router", "--listen", endpoint)
    procs = [router]
    vent_ms: list[float] = []
    try:
        assert wait_for_tcp(endpoint, 10.0, threading.Event())
        common = ["--robot", robot, "--mode", "client", "--connect", endpoint]
        valves = _spawn("run", "valves", *common)
        procs.append(valves)
        statuses = Statuses()
        with open_session(ZenohSettings(mode="client", connect=[endpoint])) as session:
            sub = session.declare_subscriber(keys.full_key(robot, keys.VALVES_STATUS),
                                             statuses.on_sample)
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
                    assert wait_until(lambda: (s := statuses.latest()) is not None
                                      and s.state == ValveState.ARMED
                                      and s.output_pa[2] > 5 * PSI_TO_PA, 20.0)
                    time.sleep(0.3)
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
            sub.undeclare()
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                _stop(p)
    print(f"\nlqg SIGKILL -> valves vented, {TRIALS} trials: max {max(vent_ms):.1f} ms, "
          f"median {sorted(vent_ms)[TRIALS // 2]:.1f} ms, min {min(vent_ms):.1f} ms")
    assert max(vent_ms) <= WATCHDOG_MS + 50.0


def test_fusion_and_router_killed_under_the_supervisor_recover(tmp_path):
    """In a running softfuse sim: SIGKILL of fusion, of the router, of imu and of wire, one
    after the other: each is restarted by the supervisor, every other service reconnects by
    itself, and the estimate stays accurate."""
    port = free_port()
    robot = f"fault{port}"
    hosts = tmp_path / "hosts.toml"
    hosts.write_text(default_hosts_text().replace("127.0.0.1:7447", f"127.0.0.1:{port}")
                     .replace('robot = "trunk"', f'robot = "{robot}"'))
    scenarios = tmp_path / "short.toml"
    scenarios.write_text(default_scenarios_path().read_text()
                         .replace("duration_s = 60.0", "duration_s = 45.0"))
    sim = subprocess.Popen(
        [sys.executable, "-m", "orchestration.cli", "sim", "--scenarios", str(scenarios),
         "--hosts", str(hosts), "--duration", "45", "--json"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    arrivals: list[float] = []
    lock = threading.Lock()

    def on_estimate(sample: zenoh.Sample) -> None:
        try:
            decode(str(sample.key_expr), sample.payload.to_bytes())
        except SchemaError:
            return
        with lock:
            arrivals.append(time.monotonic())

    def gap_after(t0: float) -> float:
        """Seconds from t0 to the first estimate after the longest silence that follows."""
        with lock:
            later = [t for t in arrivals if t >= t0]
        return later[0] - t0 if later else float("inf")

    def pid_of(pattern: str) -> int:
        out = subprocess.run(["pgrep", "-f", pattern], capture_output=True, text=True)
        pids = [int(p) for p in out.stdout.split()]
        assert len(pids) == 1, (pattern, pids)
        return pids[0]

    try:
        endpoint = f"tcp/127.0.0.1:{port}"
        with open_session(ZenohSettings(mode="client", connect=[endpoint]),
                          threading.Event()) as session:
            sub = session.declare_subscriber(keys.full_key(robot, keys.STATE_ESTIMATE),
                                             on_estimate)
            assert wait_until(lambda: len(arrivals) > 300, 40.0)
            resumed: dict[str, float] = {}
            targets = [("fusion", f"run fusion --robot {robot}"),
                       ("router", f"router --listen {endpoint}"),
                       ("imu", f"run imu --robot {robot}"),
                       ("wire", f"run wire --robot {robot}")]
            for name, pattern in targets:
                os.kill(pid_of(pattern), signal.SIGKILL)
                killed = time.monotonic()
                time.sleep(0.3)
                assert wait_until(lambda k=killed: gap_after(k + 0.3) < float("inf"), 20.0), name
                # the first estimate after the dead process's last one: the fusion keeps
                # estimating from the other sensors while imu or wire are down
                resumed[name] = gap_after(killed + 0.3) + 0.3
                time.sleep(3.0)
            sub.undeclare()
        out, err = sim.communicate(timeout=120)
    finally:
        if sim.poll() is None:
            sim.kill()
    assert sim.returncode == 0, err[-3000:]
    result = json.loads(out.strip().splitlines()[-1])
    print(f"\nSIGKILL -> estimates flowing again after {resumed} s; restarts "
          f"{result['restarts']}; RMSE over the run {result['rmse_deg']}")
    assert resumed["fusion"] <= 2.0 + 0.5  # the supervisor's first back-off is 0.5 s
    assert resumed["router"] <= 10.0
    # nothing but what was killed went down, and each came back once
    assert result["restarts"] == {"fusion": 1, "router": 1, "imu": 1, "wire": 1}
    # the restarted imu and wire took their rest calibration along instead of re-zeroing on
    # a bent robot: the estimate stays accurate over the whole run
    assert result["rmse_deg"]["rekf"] < 0.5
