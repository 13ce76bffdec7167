"""The physical readings the simulated robot produces, with every error term of the scenario.

Each sensor model is called at its own true sample times with the plant's true state and
returns what the device would deliver: the IMUs' 3-axis specific force (gravity plus the tip's
linear acceleration from the PCC kinematics) and angular rate, the two wire lengths (eq 3.8
geometry), the mocap angle and the chamber pressures. Time stamps carry the scenario's jitter
and the producing host's clock offset; samples are dropped with its drop probability; faults
(stuck, dropout, spike) apply. Every number comes from the Scenario; random draws come from
per-stream generators seeded from the scenario's seed, so a run is deterministic.

Frames: the IMU "world" frame has X along -(bending axis), Z up; a positive bend q turns the
tip about -X (so the thesis's eq 3.5-3.7 reads +q). The DH base frame of model/ maps to it as
Y = x_dh, Z = -y_dh.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from model.parameters import JointParameters
from model.sensor_geometry import tip_acceleration_mps2, wire_lengths_m
from sim.scenario import Fault, Scenario

Vec3 = tuple[float, float, float]

#: which host time-stamps each sensor's samples (DESIGN.md's hosts)
SENSOR_HOST = {"imu": "pi-high", "wire": "pi-high", "pressure": "pi-low", "mocap": "mocap"}


@dataclass(frozen=True, slots=True)
class TrueState:
    """The plant at one instant."""

    t_s: float
    q_rad: float
    qd_rps: float
    qdd_rps2: float
    pressure_pa: Vec3


@dataclass(slots=True)
class ImuReading:
    t_stamp_s: float
    accel_base_mps2: Vec3
    gyro_base_rps: Vec3
    accel_tip_mps2: Vec3
    gyro_tip_rps: Vec3


@dataclass(slots=True)
class WireReading:
    t_stamp_s: float
    l1_m: float
    l2_m: float


@dataclass(slots=True)
class ScalarReading:
    t_stamp_s: float
    value: float


@dataclass(slots=True)
class PressureReading:
    t_stamp_s: float
    pressure_pa: Vec3


def _rot_x(angle: float, v: Vec3) -> Vec3:
    c, s = math.cos(angle), math.sin(angle)
    return (v[0], c * v[1] - s * v[2], s * v[1] + c * v[2])


def _rot_z(angle: float, v: Vec3) -> Vec3:
    c, s = math.cos(angle), math.sin(angle)
    return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])


class _Stream:
    """Sample grid, time stamps, drops and faults of one sensor stream."""

    def __init__(self, name: str, rate_hz: float, scenario: Scenario, rng: np.random.Generator):
        self.name = name
        self.period_s = 1.0 / rate_hz
        self.count = int(math.floor(scenario.duration_s * rate_hz)) + 1
        timing = scenario.timing
        self.offset_s = timing.clock_offset_s.get(SENSOR_HOST[name], 0.0)
        # drawn as arrays (the random streams stay what they are), read as Python floats: a
        # simulated minute reads each of them thousands of times
        self.jitter = (rng.normal(0.0, timing.jitter_s, self.count).tolist()
                       if timing.jitter_s else None)
        self.dropped = (rng.random(self.count) < timing.drop_probability).tolist()
        self.faults: list[Fault] = [f for f in scenario.faults if f.sensor == name]

    def time_s(self, k: int) -> float:
        return k * self.period_s

    def stamp_s(self, k: int) -> float:
        jitter = self.jitter[k] if self.jitter is not None else 0.0
        return k * self.period_s + jitter + self.offset_s

    def fault_at(self, t_s: float) -> Fault | None:
        for fault in self.faults:
            if fault.kind == "spike":
                if abs(t_s - fault.from_s) < 0.5 * self.period_s:
                    return fault
            elif fault.from_s <= t_s < fault.from_s + fault.for_s:
                return fault
        return None


class ImuModel:
    """Both BNO055s: base fixed upright, tip at the end of the arc."""

    def __init__(self, scenario: Scenario, joint: JointParameters, rng: np.random.Generator):
        spec = scenario.imu
        self.spec = spec
        self.joint = joint
        self.stream = _Stream("imu", spec.rate_hz, scenario, rng)
        n = self.stream.count
        self.accel_noise = rng.normal(0.0, spec.accel_noise_mps2, (n, 2, 3)).tolist()
        self.gyro_noise = rng.normal(0.0, spec.gyro_noise_rps, (n, 2, 3)).tolist()
        spikes = rng.random((n, 2)) < spec.spike_probability
        self.accel_spikes = (rng.normal(0.0, spec.spike_mps2, (n, 2, 3))
                             * spikes[:, :, None]).tolist()
        steps = rng.normal(
            0.0, spec.gyro_bias_walk_rps_per_sqrt_s * math.sqrt(self.stream.period_s), n
        )
        steps[0] = 0.0
        self.bias_rps = (spec.gyro_bias_rps + np.cumsum(steps)).tolist()
        self.misalignment_rad = math.radians(spec.tip_misalignment_deg)
        self.yaw_rad = math.radians(spec.tip_mount_yaw_deg)
        self._held: ImuReading | None = None

    def _tip_frame(self, world: Vec3, q: float) -> Vec3:
        # tip IMU = R_x(-(q + misalignment)) R_z(yaw): world -> tip is the transpose
        return _rot_z(-self.yaw_rad, _rot_x(q + self.misalignment_rad, world))

    def read(self, k: int, truth: TrueState) -> ImuReading | None:
        s = self.stream
        if s.dropped[k]:
            return None
        fault = s.fault_at(truth.t_s)
        if fault is not None and fault.kind == "dropout":
            return None
        if fault is not None and fault.kind == "stuck" and self._held is not None:
            return ImuReading(s.stamp_s(k), self._held.accel_base_mps2, self._held.gyro_base_rps,
                              self._held.accel_tip_mps2, self._held.gyro_tip_rps)
        g = self.joint.gravity_mps2
        q, qd = truth.q_rad, truth.qd_rps
        ax_dh, ay_dh = tip_acceleration_mps2(q, qd, truth.qdd_rps2, self.joint.length_m)
        f_world = (0.0, ax_dh, g - ay_dh)  # specific force: acceleration minus gravity
        f_tip = self._tip_frame(f_world, q)
        w_tip = self._tip_frame((-qd, 0.0, 0.0), q)
        scale = 1.0 + self.spec.gyro_scale_error
        bias = self.bias_rps[k]  # tip minus base, about the bending axis (-x of the tip)
        an, gn, sp = self.accel_noise[k], self.gyro_noise[k], self.accel_spikes[k]
        if fault is not None and fault.kind == "spike":
            sp = [[v + self.spec.spike_mps2 for v in row] for row in sp]
        reading = ImuReading(
            s.stamp_s(k),
            (an[0][0] + sp[0][0], an[0][1] + sp[0][1], g + an[0][2] + sp[0][2]),
            (gn[0][0], gn[0][1], gn[0][2]),
            (f_tip[0] + an[1][0] + sp[1][0], f_tip[1] + an[1][1] + sp[1][1],
             f_tip[2] + an[1][2] + sp[1][2]),
            (scale * w_tip[0] - bias * math.cos(self.yaw_rad) + gn[1][0],
             scale * w_tip[1] + bias * math.sin(self.yaw_rad) + gn[1][1],
             scale * w_tip[2] + gn[1][2]),
        )
        if fault is None or fault.kind != "stuck":
            self._held = reading
        return reading


class WireModel:
    """Two draw-wire sensors on opposite sides: first-order lag, backlash, noise."""

    def __init__(self, scenario: Scenario, joint: JointParameters, rng: np.random.Generator):
        spec = scenario.wire
        if any(f.kind == "spike" for f in scenario.faults if f.sensor == "wire"):
            raise ValueError("fault kind 'spike' is not defined for the wire sensor")
        self.spec = spec
        self.joint = joint
        self.stream = _Stream("wire", spec.rate_hz, scenario, rng)
        self.noise = rng.normal(0.0, spec.noise_m, (self.stream.count, 2)).tolist()
        rest = wire_lengths_m(0.0, joint.length_m, spec.radial_distance_m)
        self.lagged = list(rest)
        self.output = list(rest)
        self.last_t_s = 0.0
        self._held: tuple[float, float] | None = None

    def read(self, k: int, truth: TrueState) -> WireReading | None:
        s = self.stream
        spec = self.spec
        true = wire_lengths_m(truth.q_rad, self.joint.length_m, spec.radial_distance_m)
        dt = truth.t_s - self.last_t_s
        self.last_t_s = truth.t_s
        gain = 1.0 - math.exp(-dt / spec.lag_s) if spec.lag_s > 0 else 1.0
        half_play = 0.5 * spec.backlash_m
        for i in range(2):
            self.lagged[i] += gain * (true[i] - self.lagged[i])
            # dead band: the output only moves when the lagged length pushes past the play
            if self.lagged[i] - self.output[i] > half_play:
                self.output[i] = self.lagged[i] - half_play
            elif self.output[i] - self.lagged[i] > half_play:
                self.output[i] = self.lagged[i] + half_play
        if s.dropped[k]:
            return None
        fault = s.fault_at(truth.t_s)
        if fault is not None and fault.kind == "dropout":
            return None
        if fault is not None and fault.kind == "stuck":
            if self._held is None:
                noise = self.noise[k]
                self._held = (self.output[0] + noise[0], self.output[1] + noise[1])
            return WireReading(s.stamp_s(k), *self._held)
        self._held = None
        return WireReading(
            s.stamp_s(k), self.output[0] + self.noise[k][0], self.output[1] + self.noise[k][1]
        )


class MocapModel:
    """Optical ground truth of the bending angle, with its noise."""

    def __init__(self, scenario: Scenario, rng: np.random.Generator):
        self.stream = _Stream("mocap", scenario.mocap.rate_hz, scenario, rng)
        self.noise = rng.normal(0.0, math.radians(scenario.mocap.noise_deg),
                                self.stream.count).tolist()

    def read(self, k: int, truth: TrueState) -> ScalarReading | None:
        if self.stream.dropped[k] or self.stream.fault_at(truth.t_s) is not None:
            return None
        return ScalarReading(self.stream.stamp_s(k), truth.q_rad + self.noise[k])


class PressureModel:
    """The regulators' monitor outputs as the valve service reports them (control rate)."""

    def __init__(self, scenario: Scenario, rng: np.random.Generator):
        self.stream = _Stream("pressure", scenario.control_rate_hz, scenario, rng)

    def read(self, k: int, truth: TrueState) -> PressureReading | None:
        if self.stream.dropped[k]:
            return None
        return PressureReading(self.stream.stamp_s(k), truth.pressure_pa)


STREAMS = ("imu", "wire", "mocap", "pressure")


def stream_rng(scenario: Scenario, sensor: str) -> np.random.Generator:
    """The random stream of one sensor: independent per sensor, fixed by the scenario's seed,
    the same wherever the sensor is simulated (``softfuse eval`` or a device rig)."""
    seeds = np.random.SeedSequence(scenario.seed).spawn(len(STREAMS))
    return np.random.default_rng(seeds[STREAMS.index(sensor)])


class SensorSuite:
    """Every sensor of one scenario, with independent seeded random streams."""

    def __init__(self, scenario: Scenario, joint: JointParameters):
        self.imu = ImuModel(scenario, joint, stream_rng(scenario, "imu"))
        self.wire = WireModel(scenario, joint, stream_rng(scenario, "wire"))
        self.mocap = MocapModel(scenario, stream_rng(scenario, "mocap"))
        self.pressure = PressureModel(scenario, stream_rng(scenario, "pressure"))

    def models(self) -> dict[str, ImuModel | WireModel | MocapModel | PressureModel]:
        return {"imu": self.imu, "wire": self.wire, "mocap": self.mocap, "pressure": self.pressure}
