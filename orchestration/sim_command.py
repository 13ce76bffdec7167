"""``softfuse sim``: the whole system on this machine against the simulated robot.

Starts the embedded router (tcp/127.0.0.1:7447, so other ``softfuse`` commands find it with no
flags) and every service of hosts.toml's ``sim`` host as separate processes, the same processes
``softfuse up`` starts on the robot; prints what flows every few seconds and a final table.

The host is ``emulated``: each process is started by ``python -m sim.emulated_host``, which hands
the real services the simulated robot's devices (``sim.emulation``). The router; imu, wire and
mocap (their drivers reading emulated chips and a NatNet server fed by the plant through the
scenario's sensor error models); valves (safety logic, emulated DAC and monitor ADC); fusion;
the monitor; lqg, following the reference that the simulator's reference player publishes on
control/reference as an operator's tool would; and the plant, whose chambers follow the valves'
emulated DAC.

``--joint FILE`` (a parameter file as ``softfuse sysid -o`` writes it) makes that joint the
robot: the fusion's and lqg's [params.joint], and, through a copy of the scenario file whose
scenarios carry it (``scenarios_with_joint``), the plant's and the emulated sensors' truth
(scaled by the scenario's ``truth``).
"""

from __future__ import annotations

import json
import logging
import math
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import zenoh

from model.metrics import errors_against, rms_deg
from model.parameters import NOMINAL, JointParameters
from orchestration.hosts import (
    Deployment,
    HostSpec,
    host_processes,
    host_spec,
    load_deployment,
)
from orchestration.supervisor import Supervisor, supervisor_for
from schemas import (
    Health,
    Message,
    MocapAngle,
    PressureCommand,
    Reference,
    ReferenceMode,
    SchemaError,
    SimTruth,
    StateEstimate,
    decode,
    keys,
)
from schemas.config_files import read_toml, toml_text
from services.fusion.core import FusionSettings
from services.runtime.config import ZenohSettings
from services.runtime.session import open_session
from services.runtime.signals import stop_event
from sim.scenario import Scenario, default_scenarios_path, joint_from_file, scenario_named

STARTUP_S = 4.0  # services start and the IMUs reset (0.65 s) well within this


def decoded_or_counted(observer, sample: zenoh.Sample) -> Message | None:  # noqa: ANN001
    """The sample's message, or None with ``observer.undecodable`` (under ``observer.lock``)
    counted: what softfuse sim's observers do with what they hear."""
    try:
        return decode(str(sample.key_expr), sample.payload.to_bytes())
    except SchemaError:
        with observer.lock:
            observer.undecodable += 1
        return None


class Latencies:
    """The loop's latencies as ``softfuse sim`` reports them [ms] (``percentiles``):
    ``estimate`` (acquisition of the newest sample behind an estimate -> it was published),
    ``estimate_beyond_lag`` (published - the estimate's own time, less the fusion's lag) and
    ``command`` (acquisition of the newest sample behind a command -> a valve service's first
    DAC write of it: everything included); and the longest silence between two estimates as
    heard here (``estimate_silence_max``: a stall of the router or of the machine, which the
    percentiles would hide). The caller holds its own lock."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock  # [s], when an estimate is heard
        self.estimate_ms: list[float] = []
        self.beyond_lag_ms: list[float] = []
        self.command_ms: list[float] = []
        self._last_source_ns: dict[str, int] = {}  # per valves/applied key: its newest source
        self._heard_s: float | None = None
        self.silence_max_ms = 0.0

    def on_estimate(self, t_ns: int, t_newest_sample_ns: int, t_published_ns: int) -> None:
        """A StateEstimate's or ChainEstimate's stamps (unstamped ones are left out)."""
        now = self.clock()
        if self._heard_s is not None:
            self.silence_max_ms = max(self.silence_max_ms, (now - self._heard_s) * 1e3)
        self._heard_s = now
        if t_newest_sample_ns and t_published_ns:
            self.estimate_ms.append((t_published_ns - t_newest_sample_ns) * 1e-6)
            self.beyond_lag_ms.append((t_published_ns - t_ns) * 1e-6)

    def on_applied(self, key: str, m: PressureCommand) -> None:
        """A valve service's DAC write on ``key`` (``valves/applied`` or a segment's): its
        first write of a new command (t_ns = when written) counts."""
        if m.t_source_ns == self._last_source_ns.get(key, 0):
            return
        self._last_source_ns[key] = m.t_source_ns
        if m.t_source_ns:
            self.command_ms.append((m.t_ns - m.t_source_ns) * 1e-6)

    def percentiles(self, lag_ms: float | None) -> dict[str, float]:
        """p50 and p99 of each latency heard [ms] (``estimate_beyond_lag`` only with the
        fusion's ``lag_ms``)."""
        series = [("estimate", self.estimate_ms, 0.0), ("command", self.command_ms, 0.0)]
        if lag_ms is not None:
            series.insert(1, ("estimate_beyond_lag", self.beyond_lag_ms, lag_ms))
        latency: dict[str, float] = {}
        for name, values, minus in series:
            arr = np.array(values) - minus
            if arr.size:
                latency[f"{name}_p50"] = round(float(np.percentile(arr, 50)), 3)
                latency[f"{name}_p99"] = round(float(np.percentile(arr, 99)), 3)
                latency[f"{name}_max"] = round(float(arr.max()), 3)
        if self._heard_s is not None:
            latency["estimate_silence_max"] = round(self.silence_max_ms, 3)
        return latency


class Observer:
    """Collects sim/truth and every Health over a client session."""

    def __init__(self, start_epoch_s: float | None = None) -> None:
        self.lock = threading.Lock()
        self.start_epoch_s = start_epoch_s
        self.truth: SimTruth | None = None
        self.health: dict[str, Health] = {}
        self.undecodable = 0
        self.truth_t: list[float] = []
        self.truth_q: list[float] = []
        self.mocap_t: list[float] = []
        self.mocap_q: list[float] = []
        self.est_t: list[float] = []
        self.est_q: list[float] = []
        self.estimator = ""
        self.latencies = Latencies()
        self.ref_t: list[float] = []
        self.ref_q: list[float] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        message = decoded_or_counted(self, sample)
        if message is None:
            return
        with self.lock:
            if isinstance(message, SimTruth):
                self.truth = message
                self.truth_t.append(message.t_ns * 1e-9)
                self.truth_q.append(message.theta_rad)
            elif isinstance(message, Health):
                self.health[message.service] = message
            elif isinstance(message, MocapAngle) and message.tracking_valid:
                self.mocap_t.append(message.t_ns * 1e-9)
                self.mocap_q.append(message.theta_rad)
            elif isinstance(message, StateEstimate):
                self.est_t.append(message.t_ns * 1e-9)
                self.est_q.append(message.theta_rad)
                self.estimator = message.estimator.value
                # stamped by the fusion service itself: acquisition of the newest sample ->
                # published, and published - (estimate time + lag) = its delay beyond the lag
                self.latencies.on_estimate(message.t_ns, message.t_newest_sample_ns,
                                           message.t_published_ns)
            elif isinstance(message, Reference) and message.mode == ReferenceMode.ANGLE:
                self.ref_t.append(message.t_ns * 1e-9)
                self.ref_q.append(message.theta_ref_rad)
            elif isinstance(message, PressureCommand) and str(sample.key_expr).endswith(
                    keys.VALVES_APPLIED):
                self.latencies.on_applied(str(sample.key_expr), message)

    def line(self, elapsed_s: float) -> str:
        with self.lock:
            truth, health = self.truth, dict(self.health)
        parts = [f"t = {elapsed_s:5.1f} s"]
        if truth is not None:
            parts.append(f"q = {math.degrees(truth.theta_rad):6.2f} deg")
            parts.append(f"p3 = {truth.pressure_pa[2] / 6894.757:5.1f} psi")
        rmse = self.rmse_deg(window_s=2.0)
        if rmse is not None:
            parts.append(f"{self.estimator} error {rmse:.2f} deg RMS (last 2 s)")
        rmse_mocap = self.rmse_deg(window_s=2.0, against="mocap")
        if rmse_mocap is not None:
            parts.append(f"vs mocap {rmse_mocap:.2f} deg")
        for name, h in sorted(health.items()):
            rate = sum(h.rate_hz.values())
            parts.append(f"{name}: {rate:.0f} msg/s")
        return " | ".join(parts)

    def start_s(self) -> float:
        """The experiment's t = 0: given, or the first sim/truth."""
        if self.start_epoch_s is not None:
            return self.start_epoch_s
        with self.lock:
            return self.truth_t[0] if self.truth_t else math.inf

    def plant_time_s(self) -> float:
        """How long the simulated experiment has run (t = 0 to the newest sim/truth)."""
        with self.lock:
            newest = self.truth_t[-1] if self.truth_t else -math.inf
        return max(newest - self.start_s(), 0.0)

    def rmse_deg(self, window_s: float | None = None, skip_s: float = 0.0,
                 until_s: float = math.inf, against: str = "truth") -> float | None:
        """RMSE of the estimates against sim/truth (or mocap/angle) interpolated at their
        times, over [skip_s, until_s] of the experiment (or its last ``window_s``)."""
        start = self.start_s()
        with self.lock:
            if against == "mocap":
                tt, tq = np.array(self.mocap_t), np.array(self.mocap_q)
            else:
                tt, tq = np.array(self.truth_t), np.array(self.truth_q)
            et, eq = np.array(self.est_t), np.array(self.est_q)
        if len(tt) < 2 or len(et) == 0:
            return None
        lo = start + skip_s if window_s is None else max(start + skip_s, et[-1] - window_s)
        err = errors_against(et, eq, tt, tq, lo, start + until_s)
        return rms_deg(err) if err.size else None

    def tracking_rmse_deg(self, skip_s: float, until_s: float) -> float | None:
        """Closed loop: RMSE of sim/truth's q against control/reference over the window."""
        start = self.start_s()
        with self.lock:
            rt, rq = np.array(self.ref_t), np.array(self.ref_q)
            tt, tq = np.array(self.truth_t), np.array(self.truth_q)
        if len(rt) == 0 or len(tt) < 2:
            return None
        err = errors_against(rt, rq, tt, tq, start + skip_s, start + until_s)
        return rms_deg(err) if err.size else None

    def decode_errors(self) -> dict[str, dict[str, int]]:
        """Per service and key: bytes that did not decode (from each service's last Health)."""
        with self.lock:
            return {name: dict(h.decode_errors) for name, h in self.health.items()
                    if h.decode_errors}

    def messages(self) -> dict[str, dict[str, int]]:
        """Per key: sent (publishers' Health), received and dropped (the monitor's)."""
        with self.lock:
            health = dict(self.health)
        table: dict[str, dict[str, int]] = {}
        for h in health.values():
            for key, n in h.published.items():
                if "/health/" not in key:
                    table.setdefault(key, {"sent": 0, "received": 0, "dropped": 0})["sent"] += n
        monitor = health.get("monitor")
        if monitor is not None:
            for key, n in monitor.received.items():
                if "/health/" in key:
                    continue
                row = table.setdefault(key, {"sent": 0, "received": 0, "dropped": 0})
                row["received"] = n
                row["dropped"] = monitor.dropped.get(key, 0)
        return table


def simulated_host(deployment: Deployment, spec: HostSpec, scenario: Scenario,
                   scenarios_file: str | None, estimator: str | None, start_epoch_s: float,
                   power_dir: str = "") -> HostSpec:
    """hosts.toml's ``sim`` host set up for ``scenario``: the emulation's robot, the plant's
    and the reference player's scenario, the fusion's and lqg's rates; the emulated chips keep
    their registers in ``power_dir`` across a service's restarts."""
    params = {name: dict(values) for name, values in spec.params.items()}
    world = {"scenario": scenario.name, "start_epoch_s": start_epoch_s,
             **({"scenarios_file": str(scenarios_file)} if scenarios_file else {})}
    params.setdefault("plant", {}).update(
        {k: v for k, v in world.items() if k != "start_epoch_s"})
    params.setdefault("reference_player", {}).update(world)
    params.setdefault("lqg", {})["control_rate_hz"] = scenario.control_rate_hz
    params.setdefault("fusion", {})["fusion_rate_hz"] = scenario.fusion_rate_hz
    if scenario.joint != NOMINAL:  # the scenario's model is the fusion's and the lqg's
        for name in ("fusion", "lqg"):
            params[name]["joint"] = _joint_table(scenario.joint)
    if estimator:
        params["fusion"]["estimator"] = estimator
    powered = {"power_dir": power_dir} if power_dir else {}
    return msgspec.structs.replace(spec, params=params, emulated=True,
                                   emulation={**spec.emulation, **world, **powered})


@dataclass
class CpuWindow:
    """Each process's CPU over the experiment (from 1 s of plant time to the end)."""

    start: dict[str, float] = field(default_factory=dict)
    start_t: float = 0.0
    end: dict[str, float] = field(default_factory=dict)
    end_t: float = 0.0

    def sample(self, supervisor: Supervisor, plant_time_s: float, now: float) -> None:
        if plant_time_s < 1.0 or not self.start:
            self.start, self.start_t = supervisor.cpu_seconds(), now
            self.end, self.end_t = self.start, now
        else:
            self.end, self.end_t = supervisor.cpu_seconds(), now

    def percent(self) -> dict[str, float]:
        span = self.end_t - self.start_t
        if span <= 1.0:
            return {}
        return {name: round(100.0 * (self.end[name] - self.start[name]) / span, 1)
                for name in self.end if name in self.start}


def _watch(supervisor: Supervisor, observer: Observer, cpu: CpuWindow, duration_s: float,
           started: float, as_json: bool) -> None:
    """Supervise until the plant has run ``duration_s`` (or Ctrl-C), printing every 2 s."""
    next_print = started + 2.0
    while not supervisor.stop.wait(0.1):
        supervisor.poll()
        now = time.monotonic()
        if now >= next_print and not as_json:
            print(observer.line(now - started), flush=True)
            next_print += 2.0
        # the experiment's clock is the plant's: it starts last, after the services
        if observer.plant_time_s() >= duration_s or now - started > duration_s + 60:
            return
        cpu.sample(supervisor, observer.plant_time_s(), now)


def _joint_table(joint: JointParameters) -> dict:
    """``joint`` as a TOML table (fields left at None are left out: TOML has no null)."""
    return {k: v for k, v in msgspec.to_builtins(joint).items() if v is not None}


def scenarios_with_joint(scenarios_file: str | None, joint: JointParameters,
                         folder: Path) -> Path:
    """A copy of the scenario file (None: the packaged one) in ``folder`` whose every scenario's
    ``joint`` is ``joint``: the plant, the reference player and the emulated sensors, which
    read their scenario from a file, simulate that robot."""
    source = Path(scenarios_file) if scenarios_file else default_scenarios_path()
    data = read_toml(source)
    table = _joint_table(joint)
    for scenario in [data.setdefault("defaults", {}), *data.get("scenario", {}).values(),
                     *data.get("sweep", {}).values()]:
        scenario["joint"] = dict(table)
    path = folder / "scenarios.toml"
    path.write_text(toml_text(data, f"{source} with the joint of a parameter file"))
    return path


def run_sim(duration_s: float, as_json: bool, hosts_file: str | None = None,
            scenario_name: str = "sine25", scenarios_file: str | None = None,
            estimator: str | None = None, joint_file: str | None = None) -> int:
    """``softfuse sim``; ``joint_file``: a parameter file (``softfuse sysid -o``) whose joint
    the simulated robot is (scaled by the scenario's truth) and the fusion and lqg model."""
    scenario_named(scenario_name, scenarios_file)  # an unknown name: said before anything else
    joint = joint_from_file(joint_file) if joint_file else None
    with tempfile.TemporaryDirectory(prefix="softfuse-sim-") as folder:
        if joint is not None:
            scenarios_file = str(scenarios_with_joint(scenarios_file, joint, Path(folder)))
        # the simulated host's chips stay powered for the run, whichever process drives them
        power_dir = Path(folder) / "powered"
        power_dir.mkdir()
        return _run_sim(duration_s, as_json, hosts_file, scenario_name, scenarios_file,
                        estimator, str(power_dir))


def simulated_host_supervisor(deployment: Deployment, spec: HostSpec) -> Supervisor:
    """A supervisor over the ``sim`` host's processes (its router first), which SIGINT and
    SIGTERM stop; logging at WARNING for this process."""
    supervisor = supervisor_for(host_processes(deployment, "sim", spec),
                                spec.router[0] if spec.router else None, spec.restart)
    stop_event(supervisor.stop)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    return supervisor


def start_simulated_host(supervisor: Supervisor, spec: HostSpec) -> int | None:
    """Start every process; None, or the exit code if stopped meanwhile (130) or the router
    did not come up (1, said on stderr). The caller stops the supervisor in any case."""
    supervisor.start_all()
    if supervisor.stop.is_set():
        return 130
    if spec.router and not supervisor.router_up:
        print(f"softfuse sim: the router did not come up on {spec.router[0]} "
              "(is another softfuse sim or router using that port?)", file=sys.stderr)
        return 1
    return None


def _run_sim(duration_s: float, as_json: bool, hosts_file: str | None,
             scenario_name: str, scenarios_file: str | None, estimator: str | None,
             power_dir: str) -> int:
    scenario = scenario_named(scenario_name, scenarios_file)
    deployment, source = load_deployment(hosts_file)
    # the experiment's t = 0: after every process is up and the sensors have calibrated on the
    # resting robot; the open-loop waveform (rest_s, then the pressure) counts from here
    start_epoch_s = time.time() + STARTUP_S
    spec = simulated_host(deployment, host_spec(deployment, "sim", source), scenario,
                          scenarios_file, estimator, start_epoch_s, power_dir)
    supervisor = simulated_host_supervisor(deployment, spec)
    observer = Observer(start_epoch_s)
    cpu = CpuWindow()
    started = time.monotonic()
    try:
        failed = start_simulated_host(supervisor, spec)
        if failed is not None:
            return failed
        settings = ZenohSettings(mode="peer", connect=list(spec.zenoh.connect))
        with open_session(settings) as session:
            sub = session.declare_subscriber(keys.all_keys(deployment.robot), observer.on_sample)
            try:
                _watch(supervisor, observer, cpu, duration_s, started, as_json)
                # services publish a last Health when they stop: stop them, then read it
                supervisor.stop_all()
                time.sleep(0.3)
            finally:
                sub.undeclare()
    finally:
        supervisor.stop_all()
    fusion = spec.params["fusion"]
    lag_ms = 1e3 * float(fusion.get("lag_s", FusionSettings().lag_s))
    # the window softfuse eval uses: [settle_s, duration] of the experiment
    report = {
        "scenario": scenario.name,
        "duration_s": round(time.monotonic() - started, 3),
        "estimator": observer.estimator or "none",
        "rmse": observer.rmse_deg(skip_s=scenario.settle_s, until_s=duration_s),
        "rmse_mocap": observer.rmse_deg(skip_s=scenario.settle_s, until_s=duration_s,
                                        against="mocap"),
        "estimates": len(observer.est_t),
        "latency_ms": observer.latencies.percentiles(lag_ms),
        "lag_ms": lag_ms,
        "cpu_percent": cpu.percent(),
        "messages": observer.messages(),
        "decode_errors": observer.decode_errors(),
        "restarts": {c.name: c.restarts for c in supervisor.children if c.restarts},
        "tracking": observer.tracking_rmse_deg(scenario.settle_s, duration_s),
    }
    print(_json_line(report) if as_json else _text(report))
    return 0


def _json_line(r: dict) -> str:
    return json.dumps({
        "scenario": r["scenario"],
        "duration_s": r["duration_s"],
        "rmse_deg": {r["estimator"]: r["rmse"]},
        "rmse_mocap_deg": {r["estimator"]: r["rmse_mocap"]},
        "latency_ms": r["latency_ms"],
        "cpu_percent": r["cpu_percent"],
        "messages": r["messages"],
        "decode_errors": r["decode_errors"],
        "restarts": r["restarts"],
        **({"tracking_rmse_deg": r["tracking"]} if r["tracking"] is not None else {}),
    })


def _text(r: dict) -> str:
    lines: list[str] = []
    latency, name = r["latency_ms"], r["scenario"]
    if r["rmse"] is not None:
        against_mocap = f", against mocap {r['rmse_mocap']:.3f} deg" if r["rmse_mocap"] else ""
        lines.append(f"\n{name}: {r['estimator']} RMSE against truth {r['rmse']:.3f} deg"
                     f"{against_mocap} over {r['estimates']} estimates")
    if r["tracking"] is not None:
        lines.append(f"{name}: tracking RMSE (true q against q_ref) {r['tracking']:.3f} deg")
    if "estimate_p50" in latency:
        lines.append(f"acquisition -> estimate published: p50 {latency['estimate_p50']} ms, "
                     f"p99 {latency['estimate_p99']} ms; published beyond the "
                     f"{r['lag_ms']:.0f} ms alignment lag: p50 "
                     f"{latency['estimate_beyond_lag_p50']} ms, "
                     f"p99 {latency['estimate_beyond_lag_p99']} ms")
    if "command_p50" in latency:
        lines.append(f"acquisition -> DAC written (everything included): p50 "
                     f"{latency['command_p50']} ms, p99 {latency['command_p99']} ms")
    if "estimate_silence_max" in latency:
        lines.append(f"longest silence between estimates: {latency['estimate_silence_max']} ms")
    if r["cpu_percent"]:
        lines.append("CPU per process [% of one core]: " + ", ".join(
            f"{n} {v}" for n, v in sorted(r["cpu_percent"].items())))
    lines.append(f"\n{'key':44s} {'sent':>8s} {'received':>9s} {'dropped':>8s}")
    for key, row in sorted(r["messages"].items()):
        lines.append(f"{key:44s} {row['sent']:8d} {row['received']:9d} {row['dropped']:8d}")
    return "\n".join(lines)
