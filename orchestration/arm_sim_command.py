"""``softfuse sim --robot-file FILE|NAME``: an arm of several segments, running as processes.

On hosts.toml's ``sim`` host (its router, its Zenoh settings, its restart policy): the
simulated arm (``chain_world``: a scenario of sim/scenarios_arm.toml, its set points on the
arm's keys, its truth on ``sim/chain_truth``), the arm's IMUs (``chain_imu``: the N + 1 BNO055
drivers behind the TCA9548A's, on emulated chips that follow the truth: sim.rigs.chain_imu),
the arm's wires (``chain_wire``: the ADS1263 driver scanning the 3 N wires on an emulated chip
whose inputs follow the truth: sim.rigs.chain_wire; none for a scenario without wires), the
arm's fusion
(``chain_fusion``: the robot file's chain EKF, on ``chain/estimate``) and, for a closed-loop
scenario, its controller (``chain_lqg``: the tip toward ``chain/reference``, which the world
plays) and a valve service per segment (``valves.1`` .. ``valves.N``, instances of ``valves``
with ``segment = j``: chain_lqg's ``segment/{j}/valves/command`` through the safety logic to an
emulated MCP4728 whose outputs are segment j's regulator set points on
``segment/{j}/sim/regulators``, which the world follows, ``setpoints = "valves"``; its ADS1263
reads monitors that follow segment j's chambers: sim.rigs.valves), each its own process under
the supervisor, as ``softfuse sim`` runs the planar robot.
This process watches the keys and, at the end, scores the estimates against the truth as
``softfuse eval --robot-file`` scores its own (``analysis.chain_eval.score``: per segment the
bend and direction RMSE and the bend's 2 sigma coverage after the scenario's settle time, the
tip's RMSE) and, closed loop, the true tip against the reference (``tip_tracking_rmse_mm``).
It also counts the ``segment/{j}/wire`` messages per segment (``wire_messages``) and those
among them with a raw code 0 (``wire_messages_without_codes``: no ADC behind them), the names
of the processes whose Health it heard (``health``) and, as ``softfuse sim`` does, the loop's
latencies (``latency_ms``: ``estimate`` from chain/estimate's stamps, ``command`` from every
segment's ``segment/{j}/valves/applied``, pooled: orchestration.sim_command.Latencies).
"""

from __future__ import annotations

import json
import math
import tempfile
import threading
import time

import msgspec
import numpy as np
import zenoh

from analysis.chain_eval import score
from drivers.mcp4728 import MCP4728_ADDRESS
from model.parameters import PSI_TO_PA
from orchestration.hosts import host_spec, load_deployment
from orchestration.sim_command import (
    Latencies,
    decoded_or_counted,
    simulated_host_supervisor,
    start_simulated_host,
)
from schemas import (
    ChainEstimate,
    ChainReference,
    Health,
    PressureCommand,
    SegmentWires,
    SimChainTruth,
    keys,
)
from schemas.config_files import ConfigError
from services.runtime.config import ZenohSettings
from services.runtime.robot_file import load_robot
from services.runtime.session import open_session
from sim.chain_scenario import chain_scenario_named, default_chain_scenarios_path


class ArmObserver:
    """chain/estimate and sim/chain_truth over a client session, on the experiment's time."""

    def __init__(self) -> None:
        #: the experiment's t = 0: the first sim/chain_truth's stamp (the world publishes its
        #: t = 0 first, once every process that reads it has subscribed)
        self.start_epoch_s: float | None = None
        self.lock = threading.Lock()
        self.truth_t: list[float] = []
        self.truth_q: list[list[float]] = []
        self.est_t: list[float] = []
        self.est_q: list[list[float]] = []
        self.est_sigma: list[list[float]] = []
        self.calibrated = False
        self.undecodable = 0
        self.truth_tip: dict[int, tuple[float, float, float]] = {}  # t_ns -> the true tip
        self.reference_tip: dict[int, tuple[float, float, float]] = {}  # t_ns -> its reference
        self.health: dict[str, Health] = {}  # the newest of each service
        self.wire_messages: dict[int, int] = {}  # segment j -> segment/{j}/wire messages
        self.wire_messages_without_codes = 0  # of those, with a raw code 0 (no ADC)
        self.latencies = Latencies()  # estimates' and, pooled, every segment's valves'

    def on_sample(self, sample: zenoh.Sample) -> None:
        m = decoded_or_counted(self, sample)
        if m is None:
            return
        with self.lock:
            if self.start_epoch_s is None:
                if not isinstance(m, SimChainTruth):
                    return  # before t = 0
                self.start_epoch_s = m.t_ns * 1e-9
            t = m.t_ns * 1e-9 - self.start_epoch_s
            if isinstance(m, SimChainTruth):
                self.truth_t.append(t)
                self.truth_q.append([c for s in m.segments for c in (s.bend_x_rad, s.bend_y_rad)])
                self.truth_tip[m.t_ns] = m.tip_position_m
            elif isinstance(m, ChainReference):
                self.reference_tip[m.t_ns] = m.tip_position_m
            elif isinstance(m, Health):
                self.health[m.service] = m
            elif isinstance(m, SegmentWires):
                self.wire_messages[m.segment] = self.wire_messages.get(m.segment, 0) + 1
                self.wire_messages_without_codes += 0 in m.raw_codes
            elif isinstance(m, PressureCommand):  # segment/{j}/valves/applied
                self.latencies.on_applied(str(sample.key_expr), m)
            elif isinstance(m, ChainEstimate):
                self.latencies.on_estimate(m.t_ns, m.t_newest_sample_ns, m.t_published_ns)
                self.est_t.append(t)
                self.est_q.append([c for s in m.segments for c in (s.bend_x_rad, s.bend_y_rad)])
                self.est_sigma.append([s.bend_sigma_rad for s in m.segments])
                self.calibrated = m.calibrated

    def last_truth_s(self) -> float:
        with self.lock:
            return self.truth_t[-1] if self.truth_t else -math.inf

    def tracking_rmse_mm(self, from_s: float, until_s: float) -> float | None:
        """The true tip's RMS distance to its reference [mm] over [from_s, until_s] (the
        world publishes both at each control step, with one t_ns)."""
        with self.lock:
            epoch = self.start_epoch_s
            pairs = [(self.truth_tip[t], ref) for t, ref in self.reference_tip.items()
                     if t in self.truth_tip and epoch is not None
                     and from_s <= t * 1e-9 - epoch <= until_s]
        if not pairs:
            return None
        d = np.array([np.subtract(a, b) for a, b in pairs])
        return 1e3 * math.sqrt(float(np.mean(np.sum(d ** 2, axis=1))))

    def scores(self, scenario, until_s: float) -> dict | None:  # noqa: ANN001
        """analysis.chain_eval.score of the estimates within [0, until_s] (None: too few)."""
        with self.lock:
            t_est, q_est = np.array(self.est_t), np.array(self.est_q)
            sigma = np.array(self.est_sigma)
            t_true, q_true = np.array(self.truth_t), np.array(self.truth_q)
        if t_true.size < 2 or t_est.size == 0:
            return None
        keep = (t_est >= t_true[0]) & (t_est <= min(until_s, t_true[-1]))
        if not (keep & (t_est >= scenario.settle_s)).any():
            return None
        t_est, q_est, sigma = t_est[keep], q_est[keep], sigma[keep]
        order = np.argsort(t_true)
        q_at = np.stack([np.interp(t_est, t_true[order], q_true[order, i])
                         for i in range(q_true.shape[1])], axis=1)
        return score(scenario, t_est, q_est, q_at, sigma)


def _arm_scenario(robot_file: str, scenario_name: str | None, scenarios_file: str | None):  # noqa: ANN202
    """The arm scenario to run: named, or the robot's ``<name>_open``; ConfigError if it is
    not a scenario of this robot."""
    robot = load_robot(robot_file)
    source = scenarios_file or str(default_chain_scenarios_path())
    name = scenario_name or f"{robot.name}_open"
    scenario = chain_scenario_named(name, scenarios_file)
    if scenario.model_robot(scenarios_file).source != robot.source:
        raise ConfigError(source, f"scenario.{name}.robot",
                          f"is {scenario.robot!r}, not the robot file {robot_file!r}")
    return robot, scenario


def segment_valves(n: int, p_max_psi: float) -> dict[str, dict]:
    """The parameters of the valve services of an arm of ``n`` segments on one host, by
    process name: ``valves.{j}`` drives segment j (its own emulated MCP4728, at 0x60 + j - 1
    as three chips on one Pi's bus would be), clamping at the scenario's ``p_max_psi`` as its
    controller allocates."""
    return {f"valves{keys.INSTANCE_SEPARATOR}{j}": {
        "segment": j, "dac_address": MCP4728_ADDRESS + j - 1,
        "safety": {"p_max_pa": p_max_psi * PSI_TO_PA}} for j in range(1, n + 1)}


def run_arm_sim(robot_file: str, duration_s: float, as_json: bool, hosts_file: str | None,
                scenario_name: str | None, scenarios_file: str | None) -> int:
    robot, scenario = _arm_scenario(robot_file, scenario_name, scenarios_file)
    with tempfile.TemporaryDirectory(prefix="softfuse-arm-sim-") as folder:
        # the simulated host's chips stay powered for the run, whichever process drives them
        return _run_arm_sim(robot, scenario, robot_file, duration_s, as_json, hosts_file,
                            scenarios_file, str(folder))


def _run_arm_sim(robot, scenario, robot_file: str, duration_s: float, as_json: bool,  # noqa: ANN001
                 hosts_file: str | None, scenarios_file: str | None, power_dir: str) -> int:
    duration_s = min(duration_s, scenario.duration_s)
    deployment, source = load_deployment(hosts_file)
    sim_host = host_spec(deployment, "sim", source)
    # t = 0 is the world's: once every process that reads it has subscribed (chain_world)
    world = {"scenario": scenario.name,
             **({"scenarios_file": str(scenarios_file)} if scenarios_file else {})}
    closed_loop = scenario.input == "tip"
    wires = "service" if scenario.wires else "world"  # no wires: chain_wire has none to read
    params = {"chain_world": {**world, "imu_source": "service", "wire_source": wires},
              "chain_imu": {"robot_file": str(robot_file)},
              **({"chain_wire": {"robot_file": str(robot_file)}} if scenario.wires else {}),
              "chain_fusion": {"robot_file": str(robot_file),
                               "estimate_rate_hz": scenario.control_rate_hz}}
    if closed_loop:
        params["chain_lqg"] = {"robot_file": str(robot_file), "controller": {
            "control_rate_hz": scenario.control_rate_hz, "p_max_psi": scenario.p_max_psi}}
        params.update(segment_valves(robot.chain.n_segments, scenario.p_max_psi))
        params["chain_world"]["setpoints"] = "valves"  # what the valves' DACs set
    # every process's emulated devices are the arm's (chain_imu's and chain_wire's chips
    # follow its truth)
    emulation = {"arm_scenario": scenario.name, "power_dir": power_dir,
                 **({"scenarios_file": str(scenarios_file)} if scenarios_file else {})}
    spec = msgspec.structs.replace(sim_host, services=list(params), emulated=True,
                                   params=params, emulation=emulation)
    supervisor = simulated_host_supervisor(deployment, spec)
    observer = ArmObserver()
    started = time.monotonic()
    try:
        failed = start_simulated_host(supervisor, spec)
        if failed is not None:
            return failed
        settings = ZenohSettings(mode="peer", connect=list(spec.zenoh.connect))
        with open_session(settings) as session:
            subs = [session.declare_subscriber(keys.full_key(deployment.robot, key),
                                               observer.on_sample)
                    for key in (keys.CHAIN_ESTIMATE, keys.SIM_CHAIN_TRUTH, keys.CHAIN_REFERENCE,
                                "health/*", "segment/*/wire", "segment/*/valves/applied")]
            next_print = time.monotonic() + 2.0
            try:
                while not supervisor.stop.wait(0.05):
                    supervisor.poll()
                    t = observer.last_truth_s()
                    if t >= duration_s or supervisor.given_up():
                        break
                    if not as_json and time.monotonic() >= next_print:
                        next_print += 2.0
                        s = observer.scores(scenario, t)
                        bends = ("" if s is None else "bend RMSE " + ", ".join(
                            f"{r['bend_rmse_deg']:.3f}" for r in s["segments"]) + " deg")
                        print(f"t = {max(t, 0.0):5.1f} s  {bends}", flush=True)
            finally:
                for sub in subs:
                    sub.undeclare()
    finally:
        supervisor.stop_all()
    result = observer.scores(scenario, duration_s)
    report = {"robot": robot.name, "scenario": scenario.name,
              "duration_s": round(time.monotonic() - started, 3),
              "estimates": len(observer.est_t), "calibrated": observer.calibrated,
              "decode_errors": observer.undecodable,
              "restarts": {c.name: c.restarts for c in supervisor.children if c.restarts},
              # each service's counters in its last Health (chain_fusion: dropped, partial and
              # late samples per sensor; chain_imu: read errors and rejected frames;
              # chain_wire: failed scans)
              "counters": {name: dict(h.counters) for name, h in sorted(observer.health.items())
                           if h.counters},
              "wire_messages": {str(j): n for j, n in sorted(observer.wire_messages.items())},
              "wire_messages_without_codes": observer.wire_messages_without_codes,
              "health": sorted(observer.health),
              # the chain fusion has no alignment lag: no estimate_beyond_lag
              "latency_ms": observer.latencies.percentiles(None),
              **(result or {"segments": None, "tip_rmse_mm": None})}
    if closed_loop:
        report["tip_tracking_rmse_mm"] = observer.tracking_rmse_mm(scenario.settle_s,
                                                                   duration_s)
    if as_json:
        print(json.dumps(report))
    else:
        _print_report(report)
    return 0 if result is not None else 1


def _print_report(r: dict) -> None:
    print(f"{r['robot']} on {r['scenario']}: {r['estimates']} estimates in {r['duration_s']} s")
    if r["segments"] is None:
        print("no estimate to score (did chain_fusion start? see its log above)")
        return
    for j, s in enumerate(r["segments"], 1):
        direction = ("-" if s["direction_rmse_deg"] is None
                     else f"{s['direction_rmse_deg']:.2f}")
        print(f"  segment {j}: bend RMSE {s['bend_rmse_deg']:.3f} deg, direction {direction} "
              f"deg, 2-sigma coverage {s['bend_coverage_2sigma']:.2f}")
    print(f"  tip RMSE {r['tip_rmse_mm']:.2f} mm")
    if r.get("tip_tracking_rmse_mm") is not None:
        print(f"  tip tracking RMSE {r['tip_tracking_rmse_mm']:.2f} mm (true tip - reference)")
    latency = r["latency_ms"]
    if "estimate_p50" in latency:
        print(f"  acquisition -> estimate published: p50 {latency['estimate_p50']} ms, "
              f"p99 {latency['estimate_p99']} ms")
    if "command_p50" in latency:
        print(f"  acquisition -> DAC written (every segment's valves): p50 "
              f"{latency['command_p50']} ms, p99 {latency['command_p99']} ms")
    if "estimate_silence_max" in latency:
        print(f"  longest silence between estimates: {latency['estimate_silence_max']} ms")
