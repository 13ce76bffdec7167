"""Closed loop of an arm on simulated time: the true arm, its sensors, an observer and the
chain controller (services.lqg.chain_control) in one process, deterministic per seed.

``run_closed_loop(scenario, observer)`` runs a closed-loop arm scenario (``input = "tip"`` of
sim/scenarios_arm.toml): the plant is the scenario's ``true_robot()`` (sim.chain_plant, RK4 at
1 kHz, per-chamber asymmetric lags), the controller is given ``model_robot()`` (the robot file,
not the truth) and steps at ``control_rate_hz`` toward sim.chain_scenario.tip_reference; its set
points are held between steps. The state it is fed comes from an **observer**: any callable

    observer(t_s, plant, readings) -> (q_hat (2N,) [rad], qd_hat (2N,) [rad/s])

called at every control step with the plant's true state (sim.chain_sensors.ChainTrueState:
for a truth observer and for scoring; an estimator ignores it) and the sensor readings taken
since the previous step, in time order, as ``(kind, reading)``: first ``"command"`` (a
``PressureReading`` of the set points the controller sent at the previous step, stamped
then), then ``"imu"``, ``"wire"`` and ``"mocap"`` samples (sim.chain_sensors'
ChainImuReading, ChainWireReading, ChainMocapReading, None for a dropped sample, as
sim.chain_scenario.simulate gives them) and last ``"pressure"`` (a ``PressureReading`` of the
chambers' true pressures at this step, noise-free: the arm's simulator has no
pressure-sensor model yet). ``TruthObserver`` is the truth, optionally with seeded white
noise; an estimator is wrapped in the same call, e.g. for an EKF with offer_imu / offer_wire /
offer_pressure / estimate::

    def observer(t_s, plant, readings):
        for kind, r in readings:
            if r is None or kind == "mocap":
                continue
            if kind == "imu":
                ekf.offer_imu(r.t_stamp_s, r.accel_mps2, r.gyro_rps)
            elif kind == "wire":
                ekf.offer_wire(r.t_stamp_s, r.lengths_m)
            elif kind == "command":          # or "pressure", for measured pressures
                ekf.offer_pressure(r.t_stamp_s, r.pressure_pa)
        e = ekf.estimate(t_s)
        return e.q_rad, e.qd_rad_per_s       # whatever the estimate's fields are named

``score(run, scenario)`` gives the tip's tracking RMSE (the distance from the true tip, forward
kinematics of the true q, to the reference) from ``settle_s`` and from the end of the ramp
(rest_s + ramp_s), each segment's bend tracking (true q against the controller's q_ref), the
largest pressure commanded and the share of (step, segment) pairs the pressure limits cut.

``python -m analysis.chain_closed_loop`` prints arm3_circle's scores and the controller's
command() time per call for N = 1..4.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import msgspec
import numpy as np

from model.chain_dynamics import forward_kinematics
from model.chain_parameters import ChainParameters, SegmentParameters
from model.chamber_lag import PneumaticLag
from model.parameters import PSI_TO_PA
from services.lqg.chain_control import ChainController, ChainControlSettings
from sim.chain_plant import ChainPlant
from sim.chain_scenario import ChainScenario, chain_scenario_named, tip_reference
from sim.chain_sensors import ChainSensorSuite, ChainTrueState

#: the sensor streams handed to the observer, in the order of equal-time readings
SENSOR_KINDS = ("imu", "wire", "mocap")


@dataclass(frozen=True, slots=True)
class PressureReading:
    """Chamber pressures (N, 3) [Pa] at t_stamp_s: the true ones (noise-free) or the set
    points sent (the readings' kind says which)."""

    t_stamp_s: float
    pressure_pa: np.ndarray


Observer = Callable[[float, ChainTrueState, list[tuple[str, object]]],
                    tuple[np.ndarray, np.ndarray]]


class TruthObserver:
    """The true q and q_dot, with seeded white noise of the given standard deviations.

    Parameters
    ----------
    q_noise_rad : float
        Per coordinate, per call.
    qd_noise_rad_per_s : float
        Per coordinate, per call.
    seed : int
    """

    def __init__(self, q_noise_rad: float = 0.0, qd_noise_rad_per_s: float = 0.0,
                 seed: int = 0) -> None:
        for name, value in (("q_noise_rad", q_noise_rad),
                            ("qd_noise_rad_per_s", qd_noise_rad_per_s)):
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        self.q_noise_rad = q_noise_rad
        self.qd_noise_rad_per_s = qd_noise_rad_per_s
        self.rng = np.random.default_rng(seed)

    def __call__(self, t_s: float, plant: ChainTrueState,
                 readings: list[tuple[str, object]]) -> tuple[np.ndarray, np.ndarray]:
        n = plant.q_rad.shape[0]
        q = plant.q_rad + (self.rng.normal(0.0, self.q_noise_rad, n)
                           if self.q_noise_rad > 0.0 else 0.0)
        qd = plant.qd_rad_per_s + (self.rng.normal(0.0, self.qd_noise_rad_per_s, n)
                                   if self.qd_noise_rad_per_s > 0.0 else 0.0)
        return q, qd


class ClosedLoopRun(msgspec.Struct, frozen=True, kw_only=True):
    """An arm's closed loop sampled at every control step (T steps, N segments).

    Attributes
    ----------
    t_s : (T,)
    q_rad, qd_rad_per_s : (T, 2N)
        The true state just before the step.
    q_hat_rad, qd_hat_rad_per_s : (T, 2N)
        What the observer returned.
    q_ref_rad : (T, 2N)
        The controller's reference (its inverse kinematics of the tip reference).
    tip_m, tip_ref_m : (T, 3)
        The true tip (forward kinematics of the true q) and its reference [m].
    command_pa, pressure_pa : (T, N, 3)
        The set points sent at the step and the chambers' true pressures just before it.
    saturated : (T, N) bool
        Which segments the pressure limits cut.
    p_max_pa : float
        The scenario's limit.
    """

    t_s: np.ndarray
    q_rad: np.ndarray
    qd_rad_per_s: np.ndarray
    q_hat_rad: np.ndarray
    qd_hat_rad_per_s: np.ndarray
    q_ref_rad: np.ndarray
    tip_m: np.ndarray
    tip_ref_m: np.ndarray
    command_pa: np.ndarray
    pressure_pa: np.ndarray
    saturated: np.ndarray
    p_max_pa: float


def controller_settings(scenario: ChainScenario,
                        settings: ChainControlSettings | None = None) -> ChainControlSettings:
    """``settings`` (default: ChainControlSettings()) with the scenario's control rate and
    pressure limit."""
    return msgspec.structs.replace(settings or ChainControlSettings(),
                                   control_rate_hz=scenario.control_rate_hz,
                                   p_max_psi=scenario.p_max_psi)


def run_closed_loop(scenario: ChainScenario, observer: Observer | None = None, *,
                    settings: ChainControlSettings | None = None,
                    duration_s: float | None = None, sensors: bool = True,
                    source: str | None = None) -> ClosedLoopRun:
    """Run a closed-loop arm scenario (the module's docstring).

    Parameters
    ----------
    scenario : ChainScenario
        ``input = "tip"``.
    observer : callable, optional
        ``observer(t_s, plant, readings) -> (q_hat, qd_hat)``; default TruthObserver().
    settings : ChainControlSettings, optional
        The controller's tuning; the scenario's control rate and p_max replace its own.
    duration_s : float, optional
        Stop earlier than the scenario's duration_s.
    sensors : bool
        Simulate the sensors and hand their readings to the observer (False: only the
        pressure readings, for a truth observer, faster).
    source : str, optional
        The scenario file, for a robot given by a relative path.

    Raises
    ------
    ValueError
        An open-loop scenario, or a duration outside (0, scenario.duration_s].
    """
    if scenario.input != "tip":
        raise ValueError(f"{scenario.name}: run_closed_loop needs a closed-loop scenario "
                         f"(input = \"tip\"), got input = {scenario.input!r}")
    duration = scenario.duration_s if duration_s is None else float(duration_s)
    if not 0.0 < duration <= scenario.duration_s:
        raise ValueError(f"duration_s must be in (0, {scenario.duration_s}] (the scenario's), "
                         f"got {duration_s!r}")
    observer = TruthObserver() if observer is None else observer
    truth, model = scenario.true_robot(source), scenario.model_robot(source)
    plant = ChainPlant(truth.chain, truth.lags)
    controller = ChainController(model.chain, model.lags, controller_settings(scenario, settings))
    events = _events(scenario, duration, plant, sensors)
    out: dict[str, list] = {key: [] for key in (
        "t", "q", "qd", "q_hat", "qd_hat", "q_ref", "tip_ref", "command", "pressure",
        "saturated")}
    held = np.zeros((truth.chain.n_segments, 3))
    pending: list[tuple[str, object]] = []
    for t_s, kind, k, model_or_none in events:
        plant.advance(t_s - plant.t_s, held)
        state = ChainTrueState(t_s, plant.q_rad, plant.qd_rad_per_s, plant.qdd_rad_per_s2(),
                               plant.pressure_pa)
        if kind != "control":
            pending.append((kind, model_or_none.read(k, state)))
            continue
        pending.append(("pressure", PressureReading(t_s, state.pressure_pa)))
        q_hat, qd_hat = observer(t_s, state, pending)
        pending = []
        tip_ref, tip_ref_velocity = tip_reference(t_s, scenario, model)
        held = controller.command(t_s, q_hat, qd_hat, tip_ref, tip_ref_velocity)
        pending.append(("command", PressureReading(t_s, held.copy())))
        for key, value in (("t", t_s), ("q", state.q_rad), ("qd", state.qd_rad_per_s),
                           ("q_hat", q_hat), ("qd_hat", qd_hat),
                           ("q_ref", controller.q_ref_rad), ("tip_ref", tip_ref),
                           ("command", held), ("pressure", state.pressure_pa),
                           ("saturated", controller.saturated.copy())):
            out[key].append(value)
    q = np.array(out["q"])
    tips = np.array([forward_kinematics(row, truth.chain)[-1][1] for row in q])
    return ClosedLoopRun(
        t_s=np.array(out["t"]), q_rad=q, qd_rad_per_s=np.array(out["qd"]),
        q_hat_rad=np.array(out["q_hat"]), qd_hat_rad_per_s=np.array(out["qd_hat"]),
        q_ref_rad=np.array(out["q_ref"]), tip_m=tips, tip_ref_m=np.array(out["tip_ref"]),
        command_pa=np.array(out["command"]), pressure_pa=np.array(out["pressure"]),
        saturated=np.array(out["saturated"]), p_max_pa=scenario.p_max_psi * PSI_TO_PA)


def _events(scenario: ChainScenario, duration_s: float, plant: ChainPlant,
            sensors: bool) -> list[tuple[float, str, int, object]]:
    """(t_s, kind, index, sensor model or None) in time order: every sensor sample (if
    ``sensors``) and every control step; at equal times sensors first, in SENSOR_KINDS order,
    then the control step."""
    order = {kind: i for i, kind in enumerate((*SENSOR_KINDS, "control"))}
    steps = int(math.floor(duration_s * scenario.control_rate_hz + 1e-9)) + 1
    events = [(k / scenario.control_rate_hz, "control", k, None) for k in range(steps)]
    if sensors:
        suite = ChainSensorSuite(scenario.imu, scenario.wire if scenario.wires else None,
                                 scenario.mocap, scenario.timing, scenario.duration_s,
                                 scenario.seed, plant.params, scenario.faults)
        for kind in SENSOR_KINDS:
            model = getattr(suite, kind)
            if model is None:
                continue
            events += [(t, kind, k, model) for k in range(model.stream.count)
                       if (t := model.stream.time_s(k)) <= duration_s]
    events.sort(key=lambda e: (e[0], order[e[1]], e[2]))
    return events


def _rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values)))) if len(values) else math.nan


def score(run: ClosedLoopRun, scenario: ChainScenario) -> dict:
    """The closed loop's figures (the module's docstring).

    Returns
    -------
    dict
        ``tip_tracking_rmse_mm`` (t >= settle_s), ``tip_tracking_rmse_after_ramp_mm`` and
        ``tip_tracking_max_after_ramp_mm`` (t >= rest_s + ramp_s), ``segments``: per segment
        ``bend_rmse_deg`` (|q_j - q_ref_j|, the bending components' error as an angle,
        t >= settle_s), ``max_pressure_psi`` (the largest set point of the whole run),
        ``saturation_fraction`` (of (step, segment) pairs, t >= settle_s). NaN where a window
        is empty (a run shorter than it).
    """
    ramp_s = scenario.tip.ramp_s if scenario.tip is not None else 0.0
    after_settle = run.t_s >= scenario.settle_s
    after_ramp = run.t_s >= scenario.rest_s + ramp_s
    distance_mm = 1e3 * np.linalg.norm(run.tip_m - run.tip_ref_m, axis=1)
    n = run.q_rad.shape[1] // 2
    bend_error = (run.q_rad - run.q_ref_rad).reshape(-1, n, 2)
    segments = [{"bend_rmse_deg": math.degrees(_rms(np.linalg.norm(
        bend_error[after_settle, j], axis=1)))} for j in range(n)]
    return {
        "name": scenario.name,
        "tip_tracking_rmse_mm": _rms(distance_mm[after_settle]),
        "tip_tracking_rmse_after_ramp_mm": _rms(distance_mm[after_ramp]),
        "tip_tracking_max_after_ramp_mm": (float(np.max(distance_mm[after_ramp]))
                                           if np.any(after_ramp) else math.nan),
        "segments": segments,
        "max_pressure_psi": float(np.max(run.command_pa)) / PSI_TO_PA,
        "saturation_fraction": (float(np.mean(run.saturated[after_settle]))
                                if np.any(after_settle) else math.nan),
    }


def command_time_us(n_segments: int, calls: int = 200) -> tuple[float, float]:
    """The controller's ``command`` time per call, (wall, this process's CPU) [us], for N
    segments of robots/arm3.toml's values (hanging), following a tip circle of 30 mm at the
    control rate with the arm held straight (after one warm-up call; the gain schedule's
    construction excluded; the CPU time is the fairer figure on a shared machine)."""
    segment = SegmentParameters(length_m=0.2, mass_kg=0.2, axial_inertia_kgm2=0.02,
                                alpha_nm_per_pa=1.2634e-6)
    params = ChainParameters(segments=(segment,) * n_segments, gravity_mps2=(0.0, 0.0, 9.8))
    controller = ChainController(params, (PneumaticLag(),) * n_segments)
    length = 0.2 * n_segments
    dt, w = controller.dt_s, 2.0 * math.pi * 0.1
    zeros = np.zeros(2 * n_segments)

    def reference(k: int) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(w * k * dt), math.sin(w * k * dt)
        return (np.array([0.03 * c, 0.03 * s, length - 0.002]),
                np.array([-0.03 * w * s, 0.03 * w * c, 0.0]))

    controller.command(0.0, zeros, zeros, *reference(0))
    start, start_cpu = time.perf_counter(), time.process_time()
    for k in range(1, calls + 1):
        controller.command(k * dt, zeros, zeros, *reference(k))
    return ((time.perf_counter() - start) / calls * 1e6,
            (time.process_time() - start_cpu) / calls * 1e6)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="an arm's closed loop (truth observer) and "
                                     "the controller's cost for N = 1..4")
    parser.add_argument("scenario", nargs="?", default="arm3_circle")
    parser.add_argument("--duration", type=float, default=None, help="seconds (default: all)")
    parser.add_argument("--no-sensors", action="store_true", help="skip the sensor readings")
    args = parser.parse_args(argv)
    scenario = chain_scenario_named(args.scenario)
    start = time.perf_counter()
    run = run_closed_loop(scenario, duration_s=args.duration, sensors=not args.no_sensors)
    wall = time.perf_counter() - start
    print(msgspec.json.encode(score(run, scenario)).decode())
    print(f"simulated {run.t_s[-1]:.1f} s in {wall:.1f} s wall")
    print(f"{'N':>2} {'command() wall us':>18} {'CPU us':>8}")
    for n in range(1, 5):
        wall_us, cpu_us = command_time_us(n)
        print(f"{n:>2} {wall_us:>18.0f} {cpu_us:>8.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
