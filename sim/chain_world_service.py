"""The simulated arm's world as a process: ``softfuse sim --robot-file``'s robot (issue 17).

Runs an arm scenario of sim/scenarios_arm.toml (the true arm with every chamber's lag, its
IMUs and wires with their seeded errors) on the wall clock and publishes each event when the
wall clock reaches it, on the arm's keys of the message contract. Open loop
(``input = "pressure"``), ``sim.chain_scenario.OpenLoopWorld`` runs a few tenths of a second
ahead, in a thread; closed loop (``input = "tip"``), the plant is advanced to every event as
it comes under the set points last received (held; 0 before the first), as
``analysis.chain_closed_loop`` does on simulated time: the controller's
``segment/{j}/valves/command`` (``setpoints = "commands"``), or, with a valve service per
segment (``setpoints = "valves"``, as the planar plant's), what segment j's emulated DAC tells
its regulators on ``segment/{j}/sim/regulators`` (sim.rigs.valves): then everything the valves'
safety logic does (clamp, slew limit, watchdog, e-stop) reaches the chambers. Published:

* every IMU reading round as ``imu/{device}/raw`` (devices ``base``, ``end1`` ... ``endN``,
  one ``t_ns``: the round's stamp, which carries the scenario's jitter and host offset), unless
  ``imu_source = "service"``: then the chain_imu service reads them through its drivers from
  emulated chips that follow ``sim/chain_truth`` (sim.rigs.chain_imu), as softfuse sim runs it;
* every wire reading as ``segment/{j}/wire`` (``raw_codes`` 0: no ADC in between), unless
  ``wire_source = "service"``: then the chain_wire service reads them through its ADS1263
  driver from an emulated chip whose inputs follow ``sim/chain_truth`` (sim.rigs.chain_wire),
  as softfuse sim runs it;
* the set points the arm follows, at the scenario's control rate, as
  ``segment/{j}/valves/applied`` (open loop the scenario's; closed loop those it holds),
  unless the valve services publish what they wrote there (``setpoints = "valves"``, or
  ``publish_applied = false``);
* closed loop, the tip reference (sim.chain_scenario.tip_reference) as ``chain/reference``, at
  the control rate;
* the true state as ``sim/chain_truth`` (bending components, their first two derivatives, the
  chambers' pressures and the tip): open loop at 100 Hz, closed loop at the control rate.

The experiment's t = 0 is ``start_epoch_s`` on the wall clock (0: ``start_margin_s`` after every
reader has subscribed, every chip service, chain_imu and chain_wire when they are the
sources, reads its chips and, with ``setpoints = "valves"``, every segment's valve service has
said its state on ``segment/{j}/valves/status``).
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Literal

import msgspec
import numpy as np

from model.chain_dynamics import dynamics, forward_kinematics
from schemas import (
    ChainReference,
    Health,
    ImuRaw,
    PressureCommand,
    SegmentTruth,
    SegmentWires,
    SimChainTruth,
    ValveStatus,
    keys,
)
from schemas.config_files import ConfigError
from services.runtime import Service, run_service

#: true time [s] of the world per piece computed ahead
PIECE_S = 0.25
_END = object()  # the producer's last item: the scenario is over


class ChainWorldService(Service):
    """The simulated arm: its sensors and set points on the arm's keys, its truth."""

    NAME = "chain_world"
    DESCRIPTION = ("Simulated arm: imu/*/raw, segment/*/wire, segment/*/valves/applied, "
                   "chain/reference and sim/chain_truth.")

    class Params(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
        scenario: str = "arm3_open"  # a scenario of the arm scenario file
        scenarios_file: str = ""  # "" = the packaged sim/scenarios_arm.toml
        start_epoch_s: float = 0.0  # the experiment's t = 0 on the wall clock (0: soon)
        #: who publishes the IMUs: this world, as messages, or the chain_imu service, reading
        #: its emulated chips behind a TCA9548A (sim.rigs.chain_imu), which follow
        #: sim/chain_truth
        imu_source: Literal["world", "service"] = "world"
        #: who publishes the wires: this world, as messages, or the chain_wire service, reading
        #: its emulated ADS1263 (sim.rigs.chain_wire), whose inputs follow sim/chain_truth
        wire_source: Literal["world", "service"] = "world"
        #: publish the set points the arm follows on segment/{j}/valves/applied (false when
        #: each segment has a valve service of its own, which publishes what it wrote there)
        publish_applied: bool = True
        #: the processes whose chips follow this world's truth, waited for before t = 0
        #: (their Health shows a read): by default chain_imu and chain_wire where they are
        #: the sources; an arm whose sensors sit on several hosts names each ("chain_imu",
        #: "chain_imu.2"), or a late host's IMUs would miss the rest the fusion calibrates on
        chip_readers: list[str] = []
        #: closed loop, the set points the arm follows: the controller's commands
        #: (segment/{j}/valves/command) or what each segment's valve service's emulated DAC
        #: tells its regulators (segment/{j}/sim/regulators; the world publishes no applied)
        setpoints: Literal["commands", "valves"] = "commands"
        #: with start_epoch_s 0: t = 0 this long after every reader has subscribed [s] (the
        #: IMUs' chips reset, 650 ms)
        start_margin_s: float = 1.5
        #: with start_epoch_s 0: the longest wait for the readers [s] (then it starts anyway)
        readers_timeout_s: float = 60.0

    def __init__(self, node, params: Params) -> None:  # noqa: ANN001
        super().__init__(node, params)
        from sim.chain_scenario import OpenLoopWorld, chain_scenario_named

        source = params.scenarios_file or None
        scenario = chain_scenario_named(params.scenario, source)  # unknown: a ConfigError
        self.scenario = scenario
        self.source = source
        self.robot = scenario.model_robot(source)
        self.true_robot = scenario.true_robot(source)  # what the plant simulates
        self.n = self.robot.chain.n_segments
        self.closed_loop = scenario.input == "tip"
        if params.setpoints == "valves" and not self.closed_loop:
            raise ConfigError(params.scenarios_file or "scenarios_arm", "setpoints",
                              f"scenario {scenario.name!r} is open loop (its set points are "
                              "its own): expected setpoints = \"commands\"")
        self.from_valves = params.setpoints == "valves"
        self.publish_applied = params.publish_applied and not self.from_valves
        self.world = (None if self.closed_loop else
                      OpenLoopWorld(scenario, sensors=True, source=source))
        self.lock = threading.Lock()
        self.held_pa = np.zeros((self.n, 3))  # closed loop: the set points last received
        if self.closed_loop:
            self.reference = node.publisher(keys.CHAIN_REFERENCE, ChainReference)
            for j in range(1, self.n + 1):
                node.subscribe(keys.segment_sim_regulators(j) if self.from_valves
                               else keys.segment_valves(j, "command"), self._on_set_points)
        self.devices = ["base", *(f"end{j}" for j in range(1, self.n + 1))]
        self.imus = [node.publisher(keys.imu_raw(d), ImuRaw) for d in self.devices]
        self.wires = ([] if params.wire_source == "service" else
                      [node.publisher(keys.segment_wire(j), SegmentWires)
                       for j in range(1, self.n + 1)])
        self.valves = ([node.publisher(keys.segment_valves(j, "applied"), PressureCommand)
                        for j in range(1, self.n + 1)] if self.publish_applied else [])
        self.truth = node.publisher(keys.SIM_CHAIN_TRUTH, SimChainTruth)
        self.events: queue.Queue = queue.Queue(maxsize=8)
        #: the services that read their chips for this world (chain_imu, chain_wire): set once
        #: their Health shows a read (a failed one: before t = 0 the chips have no sample)
        readers = params.chip_readers or [name for name, source in (
            ("chain_imu", params.imu_source), ("chain_wire", params.wire_source))
            if source == "service"]
        self.chips_reading = {name: threading.Event() for name in readers}
        for name in self.chips_reading:
            node.subscribe(keys.health(name), self._on_health)
        #: with setpoints = "valves": set once segment j's valve service has said its state
        self.valves_up = {j: threading.Event() for j in range(1, self.n + 1)
                          if self.from_valves}
        for j in self.valves_up:
            node.subscribe(keys.segment_valves(j, "status"), self._on_valve_status)

    def _on_valve_status(self, key: str, _m: ValveStatus) -> None:
        j = keys.segment_of(keys.relative_key(key))
        if j in self.valves_up:
            self.valves_up[j].set()

    def _on_set_points(self, key: str, m: PressureCommand) -> None:
        j = keys.segment_of(keys.relative_key(key))
        if j is not None and 1 <= j <= self.n:
            with self.lock:
                self.held_pa[j - 1] = m.pressure_pa

    def _compute(self) -> None:
        """The world's pieces, as lists of (stamp [s], order, kind, payload), in time order."""
        from sim.chain_scenario import twist_pressures_pa

        angles = np.array([s.chamber_angles_rad for s in self.robot.chain.segments])
        control_dt = 1.0 / self.scenario.control_rate_hz
        next_tick = 0
        for piece in self.world.pieces(PIECE_S):
            if self.node.stop.is_set():
                return
            events = ([] if self.params.imu_source == "service" else
                      [(r.t_stamp_s, 0, "imu", r) for r in piece.imu or [] if r is not None])
            if self.params.wire_source == "world":
                events += [(r.t_stamp_s, 1, "wire", r) for r in piece.wire or []
                           if r is not None]
            true_chain = self.true_robot.chain
            events += [(t, 3, "truth", (q, qd, dynamics(q, qd, p, true_chain), p))
                       for t, q, qd, p in zip(piece.t_s, piece.q_rad, piece.qd_rad_per_s,
                                              piece.pressure_pa, strict=True)]
            end = piece.t_s[-1] if piece.t_s.size else 0.0
            ticks = []
            while next_tick * control_dt <= end:
                ticks.append(next_tick * control_dt)
                next_tick += 1
            if ticks:
                set_points = twist_pressures_pa(np.array(ticks), self.scenario, angles)
                events += [(t, 2, "set_points", p) for t, p in
                           zip(ticks, set_points, strict=True)]
            events.sort(key=lambda e: (e[0], e[1]))
            while not self.node.stop.is_set():
                try:
                    self.events.put(events, timeout=0.1)
                    break
                except queue.Full:
                    continue
        self.events.put(_END)

    def _publish(self, t_ns: int, kind: str, payload: object) -> None:
        if kind == "imu":
            for i, pub in enumerate(self.imus):
                pub.put(ImuRaw(t_ns=t_ns, device=self.devices[i],
                               accel_mps2=tuple(map(float, payload.accel_mps2[i])),
                               gyro_rps=tuple(map(float, payload.gyro_rps[i]))))
        elif kind == "wire":
            for j, pub in enumerate(self.wires):
                pub.put(SegmentWires(t_ns=t_ns, segment=j + 1,
                                     lengths_m=tuple(map(float, payload.lengths_m[j])),
                                     raw_codes=(0, 0, 0)))
        elif kind == "set_points":
            if not self.publish_applied:
                return
            for j, pub in enumerate(self.valves):
                pub.put(PressureCommand(t_ns=t_ns, pressure_pa=tuple(map(float, payload[j])),
                                        t_source_ns=0))
        else:
            q, qd, qdd, p = payload
            tip = forward_kinematics(q, self.robot.chain)[-1][1]
            self.truth.put(SimChainTruth(
                t_ns=t_ns,
                segments=[SegmentTruth(bend_x_rad=float(q[2 * j]), bend_y_rad=float(q[2 * j + 1]),
                                       rate_x_rps=float(qd[2 * j]),
                                       rate_y_rps=float(qd[2 * j + 1]),
                                       accel_x_rps2=float(qdd[2 * j]),
                                       accel_y_rps2=float(qdd[2 * j + 1]),
                                       pressure_pa=(float(p[j][0]), float(p[j][1]),
                                                    float(p[j][2])))
                          for j in range(self.n)],
                tip_position_m=(float(tip[0]), float(tip[1]), float(tip[2]))))

    def _next_batch(self) -> list | None:
        """The next piece's events (None: the scenario's end, or stopped)."""
        while not self.node.stop.is_set():
            try:
                batch = self.events.get(timeout=0.1)
            except queue.Empty:
                continue
            return None if batch is _END else batch
        return None

    def run(self) -> None:
        if self.closed_loop:
            self._run_closed_loop()
        else:
            self._run_open_loop()

    def _epoch_s(self) -> float:
        """The experiment's t = 0 on the wall clock (the class's docstring)."""
        if self.params.start_epoch_s:
            return self.params.start_epoch_s
        readers = [*self.wires, *self.valves,
                   *([self.truth] if self.chips_reading or self.valves_up else []),
                   *([self.reference] if self.closed_loop else [])]
        ready = [*self.chips_reading.values(), *self.valves_up.values()]
        deadline = time.monotonic() + self.params.readers_timeout_s
        while not (all(p.matched for p in readers) and all(e.is_set() for e in ready)):
            if self.node.stop.wait(0.05) or time.monotonic() >= deadline:
                break
        return time.time() + self.params.start_margin_s

    def _on_health(self, _key: str, m: Health) -> None:
        if m.service in self.chips_reading and m.counters.get("read_errors", 0) > 0:
            self.chips_reading[m.service].set()

    def _run_closed_loop(self) -> None:
        """The plant advanced to each event under the held set points, as it comes."""
        from sim.chain_plant import ChainPlant
        from sim.chain_scenario import tip_reference
        from sim.chain_sensors import ChainSensorSuite, ChainTrueState

        s = self.scenario
        truth = self.true_robot
        plant = ChainPlant(truth.chain, truth.lags)
        suite = ChainSensorSuite(s.imu, s.wire if s.wires else None, s.mocap, s.timing,
                                 s.duration_s, s.seed, plant.params, s.faults)
        steps = int(s.duration_s * s.control_rate_hz + 1e-9) + 1
        events = [(k / s.control_rate_hz, 2, "control", k, None) for k in range(steps)]
        sensors = tuple((kind, model) for kind, model, source in (
            ("imu", suite.imu, self.params.imu_source),
            ("wire", suite.wire, self.params.wire_source)) if source == "world")
        for order, (kind, model) in enumerate(sensors):
            if model is not None:
                events += [(model.stream.time_s(k), order, kind, k, model)
                           for k in range(model.stream.count)]
        events.sort(key=lambda e: (e[0], e[1], e[3]))
        # a throwaway step loads the compiled steps before the clock runs
        ChainPlant(truth.chain, truth.lags).advance(1e-3, np.zeros((self.n, 3)))
        epoch_s = self._epoch_s()
        for t_s, _, kind, k, model in events:
            if t_s > s.duration_s:
                continue
            if self.node.stop.wait(max(0.0, epoch_s + t_s - self.node.now_ns() * 1e-9)):
                return
            with self.lock:
                held = self.held_pa.copy()
            plant.advance(t_s - plant.t_s, held)
            state = ChainTrueState(t_s, plant.q_rad, plant.qd_rad_per_s, plant.qdd_rad_per_s2(),
                                   plant.pressure_pa)
            if kind == "control":
                t_ns = int(round((epoch_s + t_s) * 1e9))
                position, velocity = tip_reference(t_s, s, self.robot)
                self.reference.put(ChainReference(
                    t_ns=t_ns, tip_position_m=tuple(map(float, position)),
                    tip_velocity_mps=tuple(map(float, velocity))))
                self._publish(t_ns, "set_points", held)
                self._publish(t_ns, "truth", (state.q_rad, state.qd_rad_per_s,
                                              state.qdd_rad_per_s2, state.pressure_pa))
                continue
            reading = model.read(k, state)
            if reading is not None:
                self._publish(int(round((epoch_s + reading.t_stamp_s) * 1e9)), kind, reading)
        self.node.stop.wait()  # the scenario is over: idle until stopped

    def _run_open_loop(self) -> None:
        threading.Thread(target=self._compute, name="chain-world", daemon=True).start()
        batch = self._next_batch()  # the world is set up and its first piece computed
        epoch_s = self._epoch_s()
        while batch is not None:
            for t_s, _, kind, payload in batch:
                t_ns = int(round((epoch_s + t_s) * 1e9))
                if self.node.stop.wait(max(0.0, (t_ns - self.node.now_ns()) * 1e-9)):
                    return
                self._publish(t_ns, kind, payload)
            batch = self._next_batch()
        self.node.stop.wait()  # the scenario is over: idle until stopped


def main(argv: list[str] | None = None) -> int:
    return run_service(ChainWorldService, argv)
