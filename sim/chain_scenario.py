"""Arm scenarios (sim/scenarios_arm.toml; its header documents the format): N segments in 3-D,
open loop (per-segment pressure patterns) or closed loop (a tip reference).

``load_chain_scenarios`` reads a file into ``ChainScenario``s; each names a robot file
(services.runtime.robot_file) whose arm, scaled by the scenario's ``truth``, is the simulated one
(``true_robot``). ``pressure_schedule`` samples an open loop's set points for
sim.chain_plant.ChainPlant; ``tip_reference`` is a closed loop's reference; ``simulate`` runs the
plant (and, if asked, the sensors) through an open-loop scenario, ``simulate_chunks`` the same
in pieces of true time (analysis.chain_pipeline sends them from a world process to the fusion),
``join_runs`` puts the pieces back together.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from importlib import resources
from pathlib import Path
from typing import Literal

import msgspec
import numpy as np
import tomli_w

from model.chain_dynamics import forward_kinematics
from model.chain_parameters import ChainParameters, SegmentParameters
from model.chamber_lag import PneumaticLag
from model.parameters import PSI_TO_PA
from schemas.config_files import ConfigError, convert_config, read_toml
from services.runtime.robot_file import Robot, load_robot
from sim.chain_faults import ChainFault
from sim.chain_plant import ChainPlant
from sim.chain_sensors import (
    ChainMocapErrors,
    ChainSensorSuite,
    ChainTrueStates,
)
from sim.scenario import ImuErrors, Timing, WireErrors, check_file_keys, merge_tables
from sim.waveforms import CommandSchedule

SUPPORTED_FORMAT = 1


class _Strict(msgspec.Struct, kw_only=True, forbid_unknown_fields=True, frozen=True):
    pass


class ChainTruth(_Strict):
    """How the simulated arm differs from its robot file (every segment, every chamber)."""

    stiffness_scale: float
    damping_scale: float
    alpha_scale: float
    inflate_tau_scale: float = 1.0
    deflate_tau_scale: float = 1.0


class TwistPattern(_Strict):
    """Open loop: per-segment pressures whose bend passes through 0 along lines that turn by
    ``step_deg`` around every peak (the file's header has the formulas)."""

    pattern: Literal["twist"]
    period_s: float
    amplitude_psi: list[float]
    direction0_deg: float = 0.0
    step_deg: float = 60.0

    def __post_init__(self) -> None:
        if not (self.period_s > 0.0 and math.isfinite(self.period_s)):
            raise ValueError(f"period_s must be > 0, got {self.period_s!r}")
        if not all(math.isfinite(a) for a in self.amplitude_psi):
            raise ValueError(f"amplitude_psi must be finite, got {self.amplitude_psi!r}")


class TipCircle(_Strict):
    """Closed loop: the tip on a circle about the base's z axis."""

    center_m: tuple[float, float, float]
    radius_m: float
    frequency_hz: float
    ramp_s: float

    def __post_init__(self) -> None:
        for name in ("radius_m", "frequency_hz", "ramp_s"):
            value = getattr(self, name)
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


class ChainScenario(_Strict):
    """One fully merged arm scenario."""

    name: str
    robot: str
    seed: int
    duration_s: float
    settle_s: float
    rest_s: float
    fusion_rate_hz: float
    control_rate_hz: float
    p_max_psi: float
    wires: bool
    input: Literal["pressure", "tip"]
    truth: ChainTruth
    imu: ImuErrors
    wire: WireErrors
    mocap: ChainMocapErrors
    timing: Timing
    pressure: TwistPattern | None = None
    tip: TipCircle | None = None
    #: the sensors' faults (sim.chain_faults), none by default
    faults: tuple[ChainFault, ...] = ()

    def __post_init__(self) -> None:
        for name in ("duration_s", "fusion_rate_hz", "control_rate_hz", "p_max_psi"):
            value = getattr(self, name)
            if not (value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be > 0, got {value!r}")
        if not 0 <= self.settle_s < self.duration_s:
            raise ValueError(f"settle_s must be in [0, duration_s), got {self.settle_s!r}")
        if self.input == "pressure" and self.pressure is None:
            raise ValueError("pressure: an open-loop scenario (input = \"pressure\") needs a "
                             "[pressure] table")
        if self.input == "tip" and self.tip is None:
            raise ValueError("tip: a closed-loop scenario (input = \"tip\") needs a [tip] table")

    def model_robot(self, source: str | None = None) -> Robot:
        """The robot file's arm (the model the estimator and controller are given)."""
        return _robot(self.robot, source)

    def true_robot(self, source: str | None = None) -> Robot:
        """The simulated arm: the robot file's scaled by ``truth``."""
        robot = self.model_robot(source)
        t = self.truth
        segments = tuple(msgspec.structs.replace(
            s, stiffness_nm_per_rad=s.stiffness_nm_per_rad * t.stiffness_scale,
            damping_nms_per_rad=s.damping_nms_per_rad * t.damping_scale,
            alpha_nm_per_pa=s.alpha_nm_per_pa * t.alpha_scale) for s in robot.chain.segments)
        lags = tuple(PneumaticLag(inflate_tau_s=lag.inflate_tau_s * t.inflate_tau_scale,
                                  deflate_tau_s=lag.deflate_tau_s * t.deflate_tau_scale)
                     for lag in robot.lags)
        chain = msgspec.structs.replace(robot.chain, segments=segments)
        return msgspec.structs.replace(robot, chain=chain, lags=lags)


def _robot(name_or_path: str, source: str | None) -> Robot:
    """A scenario's robot: a packaged name, or a path relative to the scenario file."""
    if source is not None and ("/" in name_or_path or name_or_path.endswith(".toml")):
        path = Path(name_or_path)
        if not path.is_absolute():
            path = Path(source).parent / path
        return load_robot(path)
    return load_robot(name_or_path)


def default_chain_scenarios_path() -> Path:
    """The project's arm scenarios (package data)."""
    return Path(str(resources.files("sim").joinpath("scenarios_arm.toml")))



def load_chain_scenarios(path: str | Path | None = None) -> dict[str, ChainScenario]:
    """Every scenario of an arm scenario file, by name (robot files are checked too: a
    scenario whose robot has not as many amplitudes as segments is an error naming it)."""
    path = Path(path) if path is not None else default_chain_scenarios_path()
    source = str(path)
    data = read_toml(path)
    check_file_keys(data, source, ("defaults", "scenario"), SUPPORTED_FORMAT)
    defaults = data.get("defaults", {})
    out: dict[str, ChainScenario] = {}
    for name, table in data.get("scenario", {}).items():
        scenario = convert_config(dict(merge_tables(defaults, table), name=name), ChainScenario,
                                  source, prefix=f"{name}: ")
        robot = scenario.model_robot(source)
        for i, fault in enumerate(scenario.faults):
            if fault.segment is not None and fault.segment > robot.chain.n_segments:
                raise ConfigError(source, f"{name}: faults[{i}].sensor", f"{robot.name} has "
                                  f"{robot.chain.n_segments} segments, got {fault.sensor!r}")
        if scenario.pressure is not None and (
                len(scenario.pressure.amplitude_psi) != robot.chain.n_segments):
            raise ConfigError(source, f"{name}: pressure.amplitude_psi", "expected one "
                              f"amplitude per segment of {robot.name} "
                              f"({robot.chain.n_segments}), got "
                              f"{len(scenario.pressure.amplitude_psi)}")
        out[name] = scenario
    return out


def write_chain_scenarios(path: Path, scenarios: dict[str, dict]) -> Path:
    """A scenario file at ``path`` of the packaged one's format and [defaults] (its header's
    terms) with the scenarios given (name -> its table, merged onto the defaults when
    loaded): the way a benchmark or a test makes an arm scenario of its own."""
    data = read_toml(default_chain_scenarios_path())
    path.write_text(tomli_w.dumps({"format": data["format"], "defaults": data["defaults"],
                                   "scenario": scenarios}))
    return path


def chain_scenario_named(name: str, path: str | Path | None = None) -> ChainScenario:
    """One arm scenario by name; an unknown name is a ConfigError listing the known ones."""
    scenarios = load_chain_scenarios(path)
    if name not in scenarios:
        source = str(path) if path else str(default_chain_scenarios_path())
        raise ConfigError(source, "scenario", f"no scenario {name!r} (known: "
                          f"{', '.join(scenarios)})")
    return scenarios[name]


def twist_direction_rad(tau_s: np.ndarray, pattern: TwistPattern) -> np.ndarray:
    """phi(tau) of the twist pattern [rad]: held near each zero crossing, turned by step_deg
    around each peak."""
    u = 2.0 * np.asarray(tau_s, dtype=float) / pattern.period_s
    k = np.floor(u)
    x = np.clip((u - k - 0.25) * 2.0, 0.0, 1.0)
    ramp = 0.5 * (1.0 - np.cos(math.pi * x))
    return np.radians(pattern.direction0_deg + pattern.step_deg * (k + ramp))


def twist_pressures_pa(t_s: np.ndarray, scenario: ChainScenario,
                       chamber_angles_rad: np.ndarray) -> np.ndarray:
    """(len(t), N, 3) [Pa]: the twist pattern's set points, 0 before rest_s, clipped to
    [0, p_max]. ``chamber_angles_rad`` (N, 3): each segment's chamber angles."""
    pattern = scenario.pressure
    if pattern is None:
        raise ValueError(f"{scenario.name}: not an open-loop scenario")
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    tau = t - scenario.rest_s
    s = np.sin(2.0 * math.pi * tau / pattern.period_s)
    phi = twist_direction_rad(tau, pattern)
    amplitude = np.asarray(pattern.amplitude_psi) * PSI_TO_PA          # (N,)
    cosines = np.cos(phi[:, None, None] - chamber_angles_rad[None])    # (T, N, 3)
    p = np.abs(amplitude)[None, :, None] + (amplitude[None, :, None] * s[:, None, None]
                                             * cosines)
    p[tau < 0.0] = 0.0
    return np.clip(p, 0.0, scenario.p_max_psi * PSI_TO_PA)


def pressure_schedule(scenario: ChainScenario, robot: Robot, t0_s: float, t1_s: float,
                      dt_s: float = 1e-3) -> CommandSchedule:
    """The open loop's set points from t0_s to t1_s every dt_s, for ChainPlant.advance."""
    n = max(int(math.ceil((t1_s - t0_s) / dt_s - 1e-9)), 0) + 1
    angles = np.array([s.chamber_angles_rad for s in robot.chain.segments])
    t = t0_s + dt_s * np.arange(n)
    return CommandSchedule(t0_s, dt_s, twist_pressures_pa(t, scenario, angles))


def tip_reference(t_s: float, scenario: ChainScenario, robot: Robot,
                  ) -> tuple[np.ndarray, np.ndarray]:
    """A closed loop's tip reference at t_s: (position (3,) [m], velocity (3,) [m/s]) in the
    base frame (the file's header has the formula)."""
    circle = scenario.tip
    if circle is None:
        raise ValueError(f"{scenario.name}: not a closed-loop (input = \"tip\") scenario")
    n = robot.chain.n_segments
    straight = forward_kinematics(np.zeros(2 * n), robot.chain)[-1][1]
    tau = t_s - scenario.rest_s
    if tau <= 0.0:
        return straight.copy(), np.zeros(3)
    ramping = circle.ramp_s > 0.0 and tau < circle.ramp_s
    blend = tau / circle.ramp_s if ramping else 1.0
    blend_rate = 1.0 / circle.ramp_s if ramping else 0.0
    w = 2.0 * math.pi * circle.frequency_hz
    c, s = math.cos(w * tau), math.sin(w * tau)
    center = np.asarray(circle.center_m)
    r, r_dot = circle.radius_m * blend, circle.radius_m * blend_rate
    z = straight[2] + (center[2] - straight[2]) * blend
    position = np.array([center[0] + r * c, center[1] + r * s, z])
    velocity = np.array([r_dot * c - r * w * s, r_dot * s + r * w * c,
                         (center[2] - straight[2]) * blend_rate])
    return position, velocity


class OpenLoopRun(msgspec.Struct, frozen=True, kw_only=True):
    """The true state of an open-loop run at the sample times ``t_s`` (T,):
    q (T, 2N) [rad], qd (T, 2N) [rad/s], pressure (T, N, 3) [Pa], and the sensor readings
    (lists, None for a dropped sample) if asked for."""

    t_s: np.ndarray
    q_rad: np.ndarray
    qd_rad_per_s: np.ndarray
    pressure_pa: np.ndarray
    imu: list | None = None
    wire: list | None = None
    mocap: list | None = None


def simulate(scenario: ChainScenario, *, sample_hz: float = 100.0, sensors: bool = False,
             source: str | None = None) -> OpenLoopRun:
    """Run the true arm through an open-loop scenario, sampled at ``sample_hz``; with
    ``sensors``, the IMUs, wires (if the scenario has them) and mocap at their own rates.

    The world in one piece: ``OpenLoopWorld``'s with an infinite chunk (its docstring has
    how the events are ordered and run)."""
    return join_runs(list(simulate_chunks(scenario, chunk_s=math.inf, sample_hz=sample_hz,
                                          sensors=sensors, source=source)))


def simulate_chunks(scenario: ChainScenario, *, chunk_s: float, sample_hz: float = 100.0,
                    sensors: bool = False, source: str | None = None,
                    ) -> Iterator[OpenLoopRun]:
    """``simulate``'s run in pieces of true time [i chunk_s, (i + 1) chunk_s), in order: each
    an OpenLoopRun of the state samples and sensor samples whose true time falls in it (a
    piece with none is skipped); ``join_runs`` of them is simulate's run, to the last bit.
    ``OpenLoopWorld(...).pieces(chunk_s)`` (its docstring has how the world runs).

    Raises
    ------
    ValueError
        A closed-loop scenario, or chunk_s not > 0.
    """
    return OpenLoopWorld(scenario, sample_hz=sample_hz, sensors=sensors,
                         source=source).pieces(chunk_s)


class OpenLoopWorld:
    """An open-loop scenario's world, set up: the true plant (its substeps chosen), the set
    points, the sensors with their seeded errors, and every event in order; ``pieces`` runs
    it (once).

    The events, the state samples at k / sample_hz and every stream's samples at k / rate,
    run in time order, ties by stream (state, imu, wire, mocap) then sample. The plant is
    advanced to every event by ChainPlant.advance_through (advance's steps, one compiled loop
    per piece), q_ddot evaluated at the sensors' events, and each sensor reads a piece's
    samples in one pass (``read_all``: the wires' lag carried from piece to piece).

    Parameters
    ----------
    scenario : ChainScenario
        An open-loop one (``input = "pressure"``).
    sample_hz : float
        The state samples' rate [Hz].
    sensors : bool
        Whether to read the IMUs, wires (if the scenario has them) and mocap.
    source : str, optional
        The scenario file (its robot's path is relative to it).

    Attributes
    ----------
    suite : ChainSensorSuite or None
        The sensors (None without ``sensors``): their streams' stamps and drops are known
        before anything runs.

    Raises
    ------
    ValueError
        A closed-loop scenario.
    """

    def __init__(self, scenario: ChainScenario, *, sample_hz: float = 100.0,
                 sensors: bool = False, source: str | None = None) -> None:
        if scenario.input != "pressure":
            raise ValueError(f"{scenario.name}: simulate runs open-loop scenarios; a closed "
                             "loop needs its controller")
        robot = scenario.true_robot(source)
        self.n_segments = robot.chain.n_segments
        self.plant = ChainPlant(robot.chain, robot.lags)
        self.schedule = pressure_schedule(scenario, robot, 0.0, scenario.duration_s + 0.1,
                                          self.plant.substep_s)
        self.suite = (ChainSensorSuite(scenario.imu, scenario.wire if scenario.wires else None,
                                       scenario.mocap, scenario.timing, scenario.duration_s,
                                       scenario.seed, robot.chain, scenario.faults)
                      if sensors else None)
        self.models = ({} if self.suite is None else
                       {"imu": self.suite.imu, "wire": self.suite.wire,
                        "mocap": self.suite.mocap})
        # the events: the state samples (order 0) and every sensor's samples (order 1, 2, 3),
        # in time order, ties by order then sample (the sort of (t, order, k) tuples)
        count = int(math.floor(scenario.duration_s * sample_hz)) + 1
        times, orders, samples = [np.arange(count) / sample_hz], [np.zeros(count, int)], [
            np.arange(count)]
        for order, model in enumerate(self.models.values(), start=1):
            if model is not None:
                k = np.arange(model.stream.count)
                times.append(k * model.stream.period_s)   # SampleStream.time_s(k)
                orders.append(np.full(k.size, order))
                samples.append(k)
        t_all, order_all, k_all = (np.concatenate(a) for a in (times, orders, samples))
        sequence = np.lexsort((k_all, order_all, t_all))
        self.event_t_s, self.event_order = t_all[sequence], order_all[sequence]
        self._ran = False

    def pieces(self, chunk_s: float) -> Iterator[OpenLoopRun]:
        """The run in pieces of ``chunk_s`` [s] of true time (> 0; math.inf: one piece), as
        ``simulate_chunks`` describes. A world runs once: a second call is a RuntimeError."""
        if not chunk_s > 0.0:
            raise ValueError(f"chunk_s must be > 0, got {chunk_s!r}")
        if self._ran:
            raise RuntimeError("this OpenLoopWorld has run: set up another")
        self._ran = True
        return self._pieces(chunk_s)

    def _pieces(self, chunk_s: float) -> Iterator[OpenLoopRun]:
        t_all, order_all, n = self.event_t_s, self.event_order, self.n_segments
        first = dict.fromkeys(self.models, 0)    # each stream's next sample
        start, piece = 0, 1
        while start < t_all.size:
            stop = (t_all.size if math.isinf(chunk_s) else
                    int(np.searchsorted(t_all, piece * chunk_s, side="left")))
            piece += 1
            if stop == start:
                continue
            t, order_of = t_all[start:stop], order_all[start:stop]
            states, qdd = self.plant.advance_through(t, self.schedule, want_qdd=order_of > 0)
            readings: dict[str, list | None] = {"imu": None, "wire": None, "mocap": None}
            for order, (name, model) in enumerate(self.models.items(), start=1):
                if model is None:
                    continue
                at = order_of == order   # this stream's samples first, first + 1, ... in order
                readings[name] = model.read_all(ChainTrueStates(
                    t[at], states[at, :2 * n], states[at, 2 * n:4 * n], qdd[at]), first[name])
                first[name] += int(np.count_nonzero(at))
            at = order_of == 0
            yield OpenLoopRun(t_s=t[at], q_rad=states[at, :2 * n],
                              qd_rad_per_s=states[at, 2 * n:4 * n],
                              pressure_pa=states[at, 4 * n:].reshape(-1, n, 3), **readings)
            start = stop


_MACHINE_CODE_LOADED = False


def load_chain_machine_code() -> None:
    """Load (or, the first time on a machine, compile) the open-loop world's kernels now
    (ChainPlant.advance_through, the sensors' read_all), once per process: a process about to
    fork a world process (analysis.chain_pipeline) does it for all of them."""
    global _MACHINE_CODE_LOADED
    if _MACHINE_CODE_LOADED:
        return
    params = ChainParameters(segments=(SegmentParameters(),))
    timing = Timing(jitter_s=0.0, drop_probability=0.0)
    imu = ImuErrors(rate_hz=100.0, accel_noise_mps2=0.0, tip_misalignment_deg=0.0,
                    tip_mount_yaw_deg=0.0, spike_probability=0.0, spike_mps2=0.0,
                    gyro_noise_rps=0.0, gyro_bias_rps=0.0, gyro_bias_walk_rps_per_sqrt_s=0.0,
                    gyro_scale_error=0.0)
    wire = WireErrors(rate_hz=100.0, radial_distance_m=0.02, noise_m=0.0, backlash_m=0.0,
                      lag_s=0.1)
    suite = ChainSensorSuite(imu, wire, ChainMocapErrors(rate_hz=100.0, noise_deg=0.0,
                                                         position_noise_m=0.0),
                             timing, 0.0, 0, params)
    plant = ChainPlant(params, (PneumaticLag(),))
    states, qdd = plant.advance_through(np.array([1e-3]), CommandSchedule(0.0, 1e-3,
                                                                          np.zeros((1, 3))))
    truth = ChainTrueStates(np.array([1e-3]), states[:, :2], states[:, 2:4], qdd)
    for model in (suite.imu, suite.wire, suite.mocap):
        model.read_all(truth)
    _MACHINE_CODE_LOADED = True


def join_runs(pieces: list[OpenLoopRun]) -> OpenLoopRun:
    """One OpenLoopRun of consecutive pieces (``simulate_chunks``'): arrays concatenated,
    readings lists joined (None where the pieces have none)."""
    if not pieces:
        raise ValueError("join_runs: no pieces")
    if len(pieces) == 1:
        return pieces[0]

    def joined(kind: str) -> list | None:
        lists = [getattr(p, kind) for p in pieces]
        return None if lists[0] is None else [r for readings in lists for r in readings]

    return OpenLoopRun(
        t_s=np.concatenate([p.t_s for p in pieces]),
        q_rad=np.concatenate([p.q_rad for p in pieces]),
        qd_rad_per_s=np.concatenate([p.qd_rad_per_s for p in pieces]),
        pressure_pa=np.concatenate([p.pressure_pa for p in pieces]),
        imu=joined("imu"), wire=joined("wire"), mocap=joined("mocap"))
