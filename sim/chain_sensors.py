"""The readings of an arm's sensors: IMUs at the base and at every segment's end, draw wires
(three per segment, at the chambers' angles) and a mocap body on every segment's end.

The planar sim.sensors in 3-D, with the same error terms (sim.scenario's ImuErrors, WireErrors
and Timing tables) and the same streams (sim.sensors' sample grid, jitter, host clock offset and
drops: its ``SampleStream``). An arm's faults are per device (sim.chain_faults: one IMU, one
segment's wires, or all of them, stuck or silent), applied by the IMU and wire models to the
readings they compute (``FaultWindow``), one by one or many at once alike.

Kinematics, exactly: every segment end's pose T_j = [R_j | p_j], its first time derivative and
its second come from the chain's compiled recursion (sim.chain_plant.tip_kinematics: the
generated partial derivatives of model.chain_generated chained along the arm, plus
dT/dq q_ddot), no finite differences. For IMU j (0 the base, still; j >= 1 on segment j's end),
whose axes are the end frame turned by the mount R_m = R_x(misalignment) R_z(mount yaw):

    specific force  f = (R_j R_m)^T (p_j'' - g)           [m/s^2]
    angular rate    w = R_m^T vee(R_j^T R_j')              [rad/s]

so an IMU at rest reads -g in its own axes and zero rate (the base reads -g's base-frame
components). Error terms per IMU, drawn per sample from the stream's seeded generator:

* ``accel_noise_mps2``, ``gyro_noise_rps``: white, per axis;
* ``spike_probability``, ``spike_mps2``: a sample's accelerometer jumps by N(0, spike^2) per axis;
* ``tip_misalignment_deg`` (about the end frame's x) and ``tip_mount_yaw_deg`` (about its z, the
  arm's axis): every end IMU's mount R_m (the base IMU is aligned with the base frame);
* ``gyro_bias_rps``: every end IMU's bias at t = 0, about its end frame's -x (the planar
  model's bending axis: a bias relative to the base), plus ``gyro_bias_walk_rps_per_sqrt_s``
  as a random walk on each axis; ``gyro_scale_error``: w (1 + scale).

Wires: chain_dynamics.chamber_lengths_m with the wire's radius (``radial_distance_m``) for the
chambers' (L + d_r (Dx cos a_i + Dy sin a_i)), each through the planar wire's first-order lag,
backlash and noise. Mocap: each end's position with N(0, position_noise_m^2) per axis and its
rotation turned by a rotation vector of N(0, noise_deg^2) per axis.

Deterministic: the three streams' generators are spawned from the scenario's seed.

Each model reads one sample (``read(k, ChainTrueState)``: the closed loop's way) or a run of
consecutive samples in one pass (``read_all(ChainTrueStates, first)``: the kinematics compiled
over all of them, the errors added as arrays, the wires' lag in a compiled loop; the open-loop
world's way), the same readings to the last bit either way.
"""

from __future__ import annotations

import math
import types
from dataclasses import dataclass

import msgspec
import numba
import numpy as np

from model.chain_dynamics import chamber_lengths_m
from model.chain_parameters import ChainParameters
from model.chamber_lag import PneumaticLag
from sim.chain_faults import ChainFault, FaultWindow
from sim.chain_plant import segment_constants, tip_kinematics, tip_kinematics_many
from sim.scenario import ImuErrors, Timing, WireErrors
from sim.sensors import SampleStream

CHAIN_STREAMS = ("imu", "wire", "mocap")


class ChainMocapErrors(msgspec.Struct, kw_only=True, forbid_unknown_fields=True, frozen=True):
    """The mocap bodies on the segments' ends: sample rate and noise."""

    rate_hz: float
    noise_deg: float
    position_noise_m: float


@dataclass(frozen=True, slots=True)
class ChainTrueState:
    """The arm at one instant: q, q_dot, q_ddot (2N,) [rad, rad/s, rad/s^2], chamber
    pressures (N, 3) [Pa]."""

    t_s: float
    q_rad: np.ndarray
    qd_rad_per_s: np.ndarray
    qdd_rad_per_s2: np.ndarray
    pressure_pa: np.ndarray


@dataclass(frozen=True, slots=True)
class ChainTrueStates:
    """The arm at K consecutive samples of one sensor stream, at their true times t_s (K,)
    [s]: q, q_dot, q_ddot (K, 2N) [rad, rad/s, rad/s^2] (a run of ChainTrueState; what the
    models' ``read_all`` take)."""

    t_s: np.ndarray
    q_rad: np.ndarray
    qd_rad_per_s: np.ndarray
    qdd_rad_per_s2: np.ndarray


@dataclass(slots=True)
class ChainImuReading:
    """All N + 1 IMUs' sample: row 0 the base, row j segment j's end, each in its own axes."""

    t_stamp_s: float
    accel_mps2: np.ndarray  # (N + 1, 3)
    gyro_rps: np.ndarray    # (N + 1, 3)


@dataclass(slots=True)
class ChainWireReading:
    t_stamp_s: float
    lengths_m: np.ndarray   # (N, 3): segment j's wire i, at chamber i's angle


@dataclass(slots=True)
class ChainMocapReading:
    t_stamp_s: float
    rotation: np.ndarray    # (N, 3, 3): each segment end's orientation in the base frame
    position_m: np.ndarray  # (N, 3)


def rot_x(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_vector_matrices(v: np.ndarray) -> np.ndarray:
    """exp([v]x) of every row of v (..., 3): (..., 3, 3), Rodrigues vectorised."""
    v = np.asarray(v, dtype=float)
    angle = np.linalg.norm(v, axis=-1)
    safe = np.where(angle < 1e-12, 1.0, angle)
    k = v / safe[..., None]
    kx = np.zeros((*v.shape[:-1], 3, 3))
    kx[..., 0, 1], kx[..., 0, 2], kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    kx[..., 1, 0], kx[..., 2, 0], kx[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    sin, one_minus_cos = np.sin(angle)[..., None, None], (1.0 - np.cos(angle))[..., None, None]
    return np.eye(3) + sin * kx + one_minus_cos * (kx @ kx)


@numba.njit(cache=True)
def _imu_truth(ends, mount, gravity, accel, gyro):  # noqa: ANN001
    """accel[j + 1] = (R_j R_m)^T (p_j'' - g), gyro[j + 1] = R_m^T vee(R_j^T R_j') for the
    ends (N, 3, 3, 4) of sim.chain_plant.tip_kinematics; row 0 the base (-g, 0)."""
    for i in range(3):
        accel[0, i] = -gravity[i]
        gyro[0, i] = 0.0
    for j in range(ends.shape[0]):
        rot, rot_dot = ends[j, 0, :, :3], ends[j, 1, :, :3]
        body = np.empty(3)  # R_j^T (p'' - g)
        for c in range(3):
            body[c] = (rot[0, c] * (ends[j, 2, 0, 3] - gravity[0])
                       + rot[1, c] * (ends[j, 2, 1, 3] - gravity[1])
                       + rot[2, c] * (ends[j, 2, 2, 3] - gravity[2]))
        w = np.empty((3, 3))  # R_j^T R_j' = [w]x in the end frame (skew up to rounding)
        for a in range(3):
            for b in range(3):
                w[a, b] = rot[0, a] * rot_dot[0, b] + rot[1, a] * rot_dot[1, b] + rot[
                    2, a] * rot_dot[2, b]
        rate = np.array([0.5 * (w[2, 1] - w[1, 2]), 0.5 * (w[0, 2] - w[2, 0]),
                         0.5 * (w[1, 0] - w[0, 1])])
        for c in range(3):
            accel[j + 1, c] = mount[0, c] * body[0] + mount[1, c] * body[1] + mount[2, c] * body[2]
            gyro[j + 1, c] = mount[0, c] * rate[0] + mount[1, c] * rate[1] + mount[2, c] * rate[2]


@numba.njit(cache=True)
def _imu_truth_many(ends, mount, gravity, accel, gyro):  # noqa: ANN001
    """``_imu_truth`` for every row k of ends (K, N, 3, 3, 4) into accel, gyro (K, N + 1, 3)."""
    for k in range(ends.shape[0]):
        _imu_truth(ends[k], mount, gravity, accel[k], gyro[k])


@numba.njit(cache=True)
def _wire_lag(lengths, gains, half_play, lagged, output, outputs):  # noqa: ANN001
    """ChainWireModel.read's lag and dead band over samples k (lengths (K, N, 3) [m], gains
    (K,)): lagged += gain (l - lagged); output = clip(output, lagged -+ half_play), the
    element-wise operations of its numpy; outputs[k] the output after sample k. lagged and
    output (N, 3) are advanced in place."""
    for k in range(lengths.shape[0]):
        for j in range(lengths.shape[1]):
            for i in range(3):
                lagged[j, i] += gains[k] * (lengths[k, j, i] - lagged[j, i])
                low, high = lagged[j, i] - half_play, lagged[j, i] + half_play
                value = output[j, i]
                value = low if value < low else value   # np.clip: min(max(x, low), high)
                output[j, i] = high if value > high else value
                outputs[k, j, i] = output[j, i]


def _streams_scenario(duration_s: float, timing: Timing) -> types.SimpleNamespace:
    """What sim.sensors.SampleStream reads of a scenario (no faults: not simulated on the arm)."""
    return types.SimpleNamespace(duration_s=duration_s, timing=timing, faults=[])


def chain_stream_rng(seed: int, sensor: str) -> np.random.Generator:
    """The random stream of one of the arm's sensors, fixed by the seed."""
    seeds = np.random.SeedSequence(seed).spawn(len(CHAIN_STREAMS))
    return np.random.default_rng(seeds[CHAIN_STREAMS.index(sensor)])


class ChainKinematics:
    """Every segment end's exact pose and its time derivatives for a chain (compiled)."""

    def __init__(self, params: ChainParameters) -> None:
        self.params = params
        self._seg = segment_constants(params, (PneumaticLag(),) * params.n_segments)
        self._gravity = np.asarray(params.gravity_mps2, dtype=float)

    def ends(self, truth: ChainTrueState) -> np.ndarray:
        """(N, 3, 3, 4): [T, dT/dt, d^2T/dt^2] of each segment end, base frame."""
        return tip_kinematics(truth.q_rad, truth.qd_rad_per_s, truth.qdd_rad_per_s2, self._seg)

    def imu_truth(self, truth: ChainTrueState, mount: np.ndarray) -> tuple[np.ndarray,
                                                                          np.ndarray]:
        """Error-free (specific force (N + 1, 3) [m/s^2], angular rate (N + 1, 3) [rad/s]) of
        the base IMU and of an IMU on each end, mounted by ``mount`` (3, 3)."""
        n = self.params.n_segments
        accel, gyro = np.empty((n + 1, 3)), np.empty((n + 1, 3))
        _imu_truth(self.ends(truth), np.ascontiguousarray(mount), self._gravity, accel, gyro)
        return accel, gyro

    def ends_many(self, states: ChainTrueStates) -> np.ndarray:
        """``ends`` at every sample of ``states``: (K, N, 3, 3, 4), the same floats."""
        return tip_kinematics_many(states.q_rad, states.qd_rad_per_s, states.qdd_rad_per_s2,
                                   self._seg)

    def imu_truth_many(self, states: ChainTrueStates, mount: np.ndarray) -> tuple[np.ndarray,
                                                                                 np.ndarray]:
        """``imu_truth`` at every sample of ``states``: (K, N + 1, 3) twice, the same floats."""
        k, n = states.t_s.size, self.params.n_segments
        accel, gyro = np.empty((k, n + 1, 3)), np.empty((k, n + 1, 3))
        _imu_truth_many(self.ends_many(states), np.ascontiguousarray(mount), self._gravity,
                        accel, gyro)
        return accel, gyro


class ChainImuModel:
    """The N + 1 BNO055s of an arm (base and every segment's end)."""

    def __init__(self, spec: ImuErrors, timing: Timing, duration_s: float,
                 params: ChainParameters, rng: np.random.Generator,
                 faults: tuple[ChainFault, ...] = ()) -> None:
        self.spec = spec
        self.kinematics = ChainKinematics(params)
        self.stream = SampleStream("imu", spec.rate_hz, _streams_scenario(duration_s, timing), rng)
        self.faults = FaultWindow(faults, "imu", self.stream.period_s, params.n_segments)
        count, devices = self.stream.count, params.n_segments + 1
        self.accel_noise = rng.normal(0.0, spec.accel_noise_mps2, (count, devices, 3))
        self.gyro_noise = rng.normal(0.0, spec.gyro_noise_rps, (count, devices, 3))
        spikes = rng.random((count, devices)) < spec.spike_probability
        self.accel_spikes = rng.normal(0.0, spec.spike_mps2, (count, devices, 3)) * spikes[
            :, :, None]
        self.mount = (rot_x(math.radians(spec.tip_misalignment_deg))
                      @ rot_z(math.radians(spec.tip_mount_yaw_deg)))
        steps = rng.normal(0.0, spec.gyro_bias_walk_rps_per_sqrt_s
                           * math.sqrt(self.stream.period_s), (count, devices, 3))
        steps[0] = 0.0
        steps[:, 0] = 0.0  # the base: the biases are relative to it, as the planar model's
        initial = np.zeros((devices, 3))
        initial[1:] = spec.gyro_bias_rps * (self.mount.T @ np.array([-1.0, 0.0, 0.0]))
        self.bias_rps = initial + np.cumsum(steps, axis=0)

    def read(self, k: int, truth: ChainTrueState) -> ChainImuReading | None:
        """Sample k (at true time k / rate_hz = truth.t_s), or None if dropped."""
        accel, gyro = self.kinematics.imu_truth(truth, self.mount)
        scale = 1.0 + self.spec.gyro_scale_error
        accel = (accel + self.accel_noise[k] + self.accel_spikes[k])[None]
        gyro = (scale * gyro + self.bias_rps[k] + self.gyro_noise[k])[None]
        silent = self.faults.apply(range(k, k + 1), (accel, gyro))
        if self.stream.dropped[k] or (silent is not None and silent[0]):
            return None
        return ChainImuReading(self.stream.stamp_s(k), accel[0], gyro[0])

    def read_all(self, states: ChainTrueStates, first: int = 0) -> list[ChainImuReading | None]:
        """``read(k, state)`` for the samples k = first..first + K - 1 of ``states`` (K), in
        one pass: the same readings (the compiled kinematics once over all K; the errors added
        as arrays)."""
        ks = slice(first, first + states.t_s.size)
        accel, gyro = self.kinematics.imu_truth_many(states, self.mount)
        accel = accel + self.accel_noise[ks] + self.accel_spikes[ks]
        gyro = (1.0 + self.spec.gyro_scale_error) * gyro + self.bias_rps[ks] + (
            self.gyro_noise[ks])
        silent = self.faults.apply(range(ks.start, ks.stop), (accel, gyro))
        dropped, stamp = self.stream.dropped, self.stream.stamp_s
        return [None if dropped[k] or (silent is not None and silent[i])
                else ChainImuReading(stamp(k), accel[i], gyro[i])
                for i, k in enumerate(range(ks.start, ks.stop))]


class ChainWireModel:
    """Three draw wires per segment at its chambers' angles: lag, backlash, noise."""

    def __init__(self, spec: WireErrors, timing: Timing, duration_s: float,
                 params: ChainParameters, rng: np.random.Generator,
                 faults: tuple[ChainFault, ...] = ()) -> None:
        self.spec = spec
        # the wires' geometry: the chambers' at the wire's radius
        self.geometry = msgspec.structs.replace(params, segments=tuple(
            msgspec.structs.replace(s, chamber_radius_m=spec.radial_distance_m)
            for s in params.segments))
        self.stream = SampleStream("wire", spec.rate_hz, _streams_scenario(duration_s, timing), rng)
        self.faults = FaultWindow(faults, "wire", self.stream.period_s, params.n_segments)
        self.noise = rng.normal(0.0, spec.noise_m, (self.stream.count, params.n_segments, 3))
        rest = chamber_lengths_m(np.zeros(params.n_coordinates), self.geometry)
        self.lagged = rest.copy()
        self.output = rest.copy()
        self.last_t_s = 0.0

    def true_lengths_m(self, q_rad: np.ndarray) -> np.ndarray:
        """(N, 3) [m]: every wire's true length at q."""
        return chamber_lengths_m(q_rad, self.geometry)

    def read(self, k: int, truth: ChainTrueState) -> ChainWireReading | None:
        spec = self.spec
        dt = truth.t_s - self.last_t_s
        self.last_t_s = truth.t_s
        gain = 1.0 - math.exp(-dt / spec.lag_s) if spec.lag_s > 0 else 1.0
        self.lagged += gain * (self.true_lengths_m(truth.q_rad) - self.lagged)
        # dead band: the output only moves when the lagged length pushes past the play
        half_play = 0.5 * spec.backlash_m
        self.output = np.clip(self.output, self.lagged - half_play, self.lagged + half_play)
        value = (self.output + self.noise[k])[None]
        silent = self.faults.apply(range(k, k + 1), (value,))
        if self.stream.dropped[k] or (silent is not None and silent[0]):
            return None
        return ChainWireReading(self.stream.stamp_s(k), value[0])

    def true_lengths_many_m(self, q_rad: np.ndarray) -> np.ndarray:
        """(K, N, 3) [m]: ``true_lengths_m`` at every row of q_rad (K, 2N), the same
        element-wise operations (model.chain_dynamics.chamber_lengths_m's
        L + r (Dx cos a_i + Dy sin a_i))."""
        q = np.asarray(q_rad, dtype=float)
        out = np.empty((q.shape[0], self.geometry.n_segments, 3))
        for j, segment in enumerate(self.geometry.segments):
            a = np.asarray(segment.chamber_angles_rad)
            out[:, j] = segment.length_m + segment.chamber_radius_m * (
                q[:, 2 * j, None] * np.cos(a) + q[:, 2 * j + 1, None] * np.sin(a))
        return out

    def read_all(self, states: ChainTrueStates, first: int = 0,
                 ) -> list[ChainWireReading | None]:
        """``read(k, state)`` for the samples k = first..first + K - 1 of ``states`` (K) in
        turn (the lag's state advanced through all of them: the next call goes on from
        first + K), in one pass: the same readings."""
        spec = self.spec
        count = states.t_s.size
        ks = slice(first, first + count)
        times = states.t_s.tolist()
        gains = np.empty(count)
        last = self.last_t_s
        for k, t_s in enumerate(times):
            # math.exp, as read's (numpy's exp may differ from it in the last bit)
            gains[k] = 1.0 - math.exp(-(t_s - last) / spec.lag_s) if spec.lag_s > 0 else 1.0
            last = t_s
        outputs = np.empty((count, *self.output.shape))
        _wire_lag(self.true_lengths_many_m(states.q_rad), gains, 0.5 * spec.backlash_m,
                  self.lagged, self.output, outputs)
        self.last_t_s = last
        values = outputs + self.noise[ks]
        silent = self.faults.apply(range(ks.start, ks.stop), (values,))
        dropped, stamp = self.stream.dropped, self.stream.stamp_s
        return [None if dropped[k] or (silent is not None and silent[i])
                else ChainWireReading(stamp(k), values[i])
                for i, k in enumerate(range(ks.start, ks.stop))]


class ChainMocapModel:
    """A rigid body on every segment's end: its pose with noise."""

    def __init__(self, spec: ChainMocapErrors, timing: Timing, duration_s: float,
                 params: ChainParameters, rng: np.random.Generator) -> None:
        self.kinematics = ChainKinematics(params)
        self.stream = SampleStream("mocap", spec.rate_hz, _streams_scenario(duration_s, timing),
                              rng)
        n = params.n_segments
        self.rotation_noise = rotation_vector_matrices(
            rng.normal(0.0, math.radians(spec.noise_deg), (self.stream.count, n, 3)))
        self.position_noise = rng.normal(0.0, spec.position_noise_m, (self.stream.count, n, 3))

    def read(self, k: int, truth: ChainTrueState) -> ChainMocapReading | None:
        if self.stream.dropped[k]:
            return None
        ends = self.kinematics.ends(truth)
        rotation = self.rotation_noise[k] @ ends[:, 0, :, :3]
        return ChainMocapReading(self.stream.stamp_s(k), rotation,
                                 ends[:, 0, :, 3] + self.position_noise[k])

    def read_all(self, states: ChainTrueStates, first: int = 0,
                 ) -> list[ChainMocapReading | None]:
        """``read(k, state)`` for the samples k = first..first + K - 1 of ``states`` (K), in
        one pass: the same readings (the compiled kinematics once over all K; the same
        stacked products)."""
        ks = slice(first, first + states.t_s.size)
        ends = self.kinematics.ends_many(states)
        rotation = self.rotation_noise[ks] @ ends[:, :, 0, :, :3]
        position = ends[:, :, 0, :, 3] + self.position_noise[ks]
        dropped, stamp = self.stream.dropped, self.stream.stamp_s
        return [None if dropped[k] else ChainMocapReading(stamp(k), rotation[i], position[i])
                for i, k in enumerate(range(ks.start, ks.stop))]


class ChainSensorSuite:
    """Every sensor of the arm for one run, with independent seeded random streams.

    ``wire`` is None when the scenario has no wires (they are optional on an arm)."""

    def __init__(self, imu: ImuErrors, wire: WireErrors | None, mocap: ChainMocapErrors,
                 timing: Timing, duration_s: float, seed: int, params: ChainParameters,
                 faults: tuple[ChainFault, ...] = ()) -> None:
        self.imu = ChainImuModel(imu, timing, duration_s, params, chain_stream_rng(seed, "imu"),
                                 faults)
        self.wire = (None if wire is None else
                     ChainWireModel(wire, timing, duration_s, params,
                                    chain_stream_rng(seed, "wire"), faults))
        self.mocap = ChainMocapModel(mocap, timing, duration_s, params,
                                     chain_stream_rng(seed, "mocap"))
