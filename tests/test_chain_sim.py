"""The arm's world: the compiled chain plant against model.chain_dynamics and the planar plant,
energy, the sensors' kinematics against independent constructions, the arm scenarios, the
robot files."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import assert_same_readings, varied_chain
from model import chain_dynamics as cd
from model.chain_parameters import ChainParameters
from model.chamber_lag import PneumaticLag
from model.parameters import NOMINAL
from schemas.config_files import ConfigError
from services.runtime.robot_file import load_robot
from sim.chain_plant import (
    POLE_BENDS_RAD,
    POLE_DIRECTIONS_RAD,
    ChainPlant,
    fastest_pole_rps,
    kernel_qdd,
    segment_constants,
    substeps_for,
    tip_kinematics,
    tip_kinematics_many,
    tip_positions_m,
)
from sim.chain_scenario import (
    chain_scenario_named,
    default_chain_scenarios_path,
    join_runs,
    load_chain_scenarios,
    pressure_schedule,
    simulate,
    simulate_chunks,
    tip_reference,
    twist_direction_rad,
)
from sim.chain_sensors import (
    ChainImuModel,
    ChainKinematics,
    ChainSensorSuite,
    ChainTrueState,
    ChainTrueStates,
    chain_stream_rng,
    rot_x,
    rot_z,
    rotation_vector_matrices,
)
from sim.plant import Plant
from sim.scenario import ImuErrors, Timing
from sim.waveforms import CommandSchedule

ARM3 = Path(__file__).resolve().parent.parent / "robots" / "arm3.toml"


def chain(n: int, **overrides) -> ChainParameters:
    """N segments of differing size under a slanted gravity (no hidden symmetry)."""
    return varied_chain(n, gravity_mps2=(0.3, -1.0, -9.8), **overrides)


def quiet_imu(**overrides) -> ImuErrors:
    fields = {"rate_hz": 100.0, "accel_noise_mps2": 0.0, "tip_misalignment_deg": 0.0,
              "tip_mount_yaw_deg": 0.0, "spike_probability": 0.0, "spike_mps2": 0.0,
              "gyro_noise_rps": 0.0, "gyro_bias_rps": 0.0,
              "gyro_bias_walk_rps_per_sqrt_s": 0.0, "gyro_scale_error": 0.0}
    return ImuErrors(**{**fields, **overrides})


NO_TIMING = Timing(jitter_s=0.0, drop_probability=0.0)


def axis_angle_matrix(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(axis, dtype=float) * angle_rad).as_matrix()


# -- the compiled plant --------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_kernel_equals_chain_dynamics(n):
    """The compiled q_ddot against model.chain_dynamics.dynamics at random states, bends up to
    about 2 rad and fast rates (relative to the largest entry, at least 1 rad/s^2)."""
    rng = np.random.default_rng(17 + n)
    params = chain(n)
    for _ in range(10):
        q, qd = rng.normal(0.0, 0.7, 2 * n), rng.normal(0.0, 1.5, 2 * n)
        p = rng.uniform(0.0, 2e5, (n, 3))
        expected = cd.dynamics(q, qd, p, params)
        got = kernel_qdd(q, qd, p, params)
        assert np.max(np.abs(got - expected)) <= 1e-9 * max(1.0, np.max(np.abs(expected)))
    # the straight pose, where the series of the generated code is used
    zero = np.zeros(2 * n)
    np.testing.assert_allclose(kernel_qdd(zero, zero, np.zeros((n, 3)), params),
                               cd.dynamics(zero, zero, np.zeros((n, 3)), params), atol=1e-12)


def _energy_drift(params: ChainParameters, substep_s: float) -> tuple[float, float]:
    """(largest |E(t) - E(0)|, largest kinetic energy) [J] over 3 s from a bent, moving start
    with no damping and no pressure."""
    plant = ChainPlant(params, (PneumaticLag(),) * params.n_segments, substep_s=substep_s)
    q0 = np.array([0.4, -0.2, -0.3, 0.5, 0.6, 0.1])
    plant.set_state(q0, np.array([0.5, 1.0, -1.0, 0.3, 0.0, -2.0]))

    def energy():
        return (cd.kinetic_energy(plant.q_rad, plant.qd_rad_per_s, params)
                + cd.potential_energy(plant.q_rad, params))

    e0 = energy()
    drift, kinetic = 0.0, 0.0
    for _ in range(30):
        plant.advance(0.1, np.zeros((3, 3)))
        drift = max(drift, abs(energy() - e0))
        kinetic = max(kinetic, cd.kinetic_energy(plant.q_rad, plant.qd_rad_per_s, params))
    assert np.all(np.isfinite(plant.q_rad))
    assert np.max(np.abs(plant.q_rad - q0)) > 0.1  # it moved
    return drift, kinetic


def test_energy_is_conserved_without_damping_or_pressure():
    """RK4 at 1 kHz, no damping, no pressure, an upright arm swinging at up to 28 rad/s:
    kinetic + potential energy (model.chain_dynamics's) drifts by less than 1e-4 of the largest
    kinetic energy, and by RK4's order (h^4 or faster: < 1/10 at half the step)."""
    params = chain(3, damping_nms_per_rad=0.0)
    assert substeps_for(params, 1e-3) == 1
    drift, kinetic = _energy_drift(params, 1e-3)
    assert drift < 1e-4 * kinetic
    half, _ = _energy_drift(params, 5e-4)
    assert half < drift / 10.0


def test_one_segment_follows_the_planar_plant():
    """N = 1 from the planar joint (ChainParameters.from_joint) under a planar pattern
    (p1 = p2, p3 varying) follows sim.plant.Plant: Dx = q within 1e-9 rad, Dy = 0."""
    lag = PneumaticLag(inflate_tau_s=0.08, deflate_tau_s=0.35)
    planar = Plant(NOMINAL, lag)
    arm = ChainPlant(ChainParameters.from_joint(NOMINAL), (lag,))
    for k in range(60):
        t = 0.05 * k
        p3 = 1.2e5 * (1.0 - math.cos(2.0 * math.pi * 0.7 * t))
        p12 = 4e4 * (1.0 + math.sin(2.0 * math.pi * 0.4 * t))
        planar.advance(0.05, (p12, p12, p3))
        arm.advance(0.05, np.array([[p12, p12, p3]]))
        assert arm.q_rad[0] == pytest.approx(planar.x[0], abs=1e-9)
        assert arm.qd_rad_per_s[0] == pytest.approx(planar.x[1], abs=1e-8)
        assert abs(arm.q_rad[1]) < 1e-12
        np.testing.assert_allclose(arm.pressure_pa[0], planar.pressure_pa, rtol=1e-12)
    assert abs(planar.x[0]) > 0.1


def test_every_chamber_takes_the_exact_asymmetric_lag_of_its_segment():
    """Per-segment lags: each chamber's pressure after every 1 ms substep is
    model.chamber_lag.PneumaticLag.advance's, filling and emptying."""
    lags = (PneumaticLag(inflate_tau_s=0.05, deflate_tau_s=0.4),
            PneumaticLag(inflate_tau_s=0.12, deflate_tau_s=0.3))
    plant = ChainPlant(chain(2), lags)
    expected = np.zeros((2, 3))
    for k in range(400):
        command = np.array([[2e5, 0.0, 1e5], [5e4, 1.5e5, 0.0]]) * (1.0 if k < 150 else 0.3)
        plant.advance(1e-3, command)
        expected = np.array([lag.advance(tuple(row), tuple(c), 1e-3)
                             for lag, row, c in zip(lags, expected, command, strict=True)])
        np.testing.assert_allclose(plant.pressure_pa, expected, rtol=1e-12, atol=1e-6)
    np.testing.assert_array_equal(plant.command_pa, command)


def _fastest_pole_by_the_model(params: ChainParameters) -> float:
    """fastest_pole_rps's definition with model.chain_dynamics.linearise (the reference)."""
    n, fastest = params.n_segments, 0.0
    for bend in POLE_BENDS_RAD:
        for direction in POLE_DIRECTIONS_RAD if bend > 0.0 else (0.0,):
            q = np.tile([bend * math.cos(direction), bend * math.sin(direction)], n)
            a, _ = cd.linearise(q, np.zeros(2 * n), np.zeros((n, 3)), params)
            fastest = max(fastest, float(np.max(np.abs(np.linalg.eigvals(a)))))
    return fastest


@pytest.mark.parametrize("params", [chain(1), chain(3), chain(2, damping_nms_per_rad=275.0),
                                    varied_chain(4)], ids=["1", "3", "stiff2", "varied4"])
def test_the_fastest_pole_is_the_models(params):
    """The compiled kernel's central-difference linearisation gives the fastest pole of
    model.chain_dynamics.linearise's, to 1e-6 relative, soft and stiff."""
    assert fastest_pole_rps(params) == pytest.approx(_fastest_pole_by_the_model(params),
                                                     rel=1e-6)


def test_a_stiff_chain_is_substepped_and_stays_finite():
    params = chain(2, damping_nms_per_rad=275.0)
    assert substeps_for(params, 1e-3) > 1
    plant = ChainPlant(params, (PneumaticLag(),) * 2)
    plant.set_state(np.array([0.3, 0.0, -0.2, 0.1]), np.zeros(4))
    plant.advance(0.5, np.full((2, 3), 5e4))
    assert np.all(np.isfinite(plant.q_rad))


# -- the sensors' kinematics ----------------------------------------------------------------


def test_tip_kinematics_match_finite_differences_of_forward_kinematics():
    """The compiled ends' pose, velocity and acceleration against model.chain_dynamics's
    forward_kinematics along q(t) = q0 + qd t + qdd t^2 / 2 (central differences)."""
    params = chain(3)
    rng = np.random.default_rng(3)
    q0, qd, qdd = rng.normal(0, 0.6, 6), rng.normal(0, 1.0, 6), rng.normal(0, 3.0, 6)
    kin = ChainKinematics(params)
    ends = kin.ends(ChainTrueState(0.0, q0, qd, qdd, np.zeros((3, 3))))
    h = 1e-4

    def pose(t):
        return cd.forward_kinematics(q0 + qd * t + 0.5 * qdd * t * t, params)

    before, now, after = pose(-h), pose(0.0), pose(h)
    for j in range(3):
        np.testing.assert_allclose(ends[j, 0, :, :3], now[j][0], atol=1e-12)
        np.testing.assert_allclose(ends[j, 0, :, 3], now[j][1], atol=1e-12)
        np.testing.assert_allclose(ends[j, 1, :, :3], (after[j][0] - before[j][0]) / (2 * h),
                                   atol=1e-6)
        np.testing.assert_allclose(ends[j, 2, :, 3],
                                   (after[j][1] - 2 * now[j][1] + before[j][1]) / h ** 2,
                                   atol=1e-4)


def test_imus_at_rest_read_gravity_in_their_frames_and_no_rate():
    """At rest (any pose, q_dot = q_ddot = 0) IMU j reads -(R_j R_m)^T g (R_j from
    forward_kinematics, R_m the mount) and zero rate; the base reads -g."""
    params = chain(3)
    spec = quiet_imu(tip_misalignment_deg=1.0, tip_mount_yaw_deg=12.0)
    imu = ChainImuModel(spec, NO_TIMING, 1.0, params, np.random.default_rng(0))
    q = np.array([0.3, -0.5, 0.9, 0.2, -0.4, -0.7])
    reading = imu.read(0, ChainTrueState(0.0, q, np.zeros(6), np.zeros(6), np.zeros((3, 3))))
    g = np.asarray(params.gravity_mps2)
    mount = rot_x(math.radians(1.0)) @ rot_z(math.radians(12.0))
    np.testing.assert_allclose(reading.accel_mps2[0], -g, atol=1e-12)
    for j, (rot, _) in enumerate(cd.forward_kinematics(q, params)):
        np.testing.assert_allclose(reading.accel_mps2[j + 1], -(rot @ mount).T @ g, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(reading.accel_mps2, axis=1), np.linalg.norm(g))
    np.testing.assert_allclose(reading.gyro_rps, 0.0, atol=1e-12)


@pytest.mark.parametrize("direction_deg", [0.0, 90.0, 210.0])
def test_a_bend_gives_the_relative_rotation_between_consecutive_imus(direction_deg):
    """Segment 2 of 3 bent by 30 deg toward a direction (the others straight) turns IMU 2
    relative to IMU 1 by 30 deg about (-sin phi, cos phi, 0): their gravity readings differ by
    that rotation; bending it at a rate, IMU 2's gyro reads that rate about the same axis."""
    params = chain(3, rest_bend_rad=(0.0, 0.0))
    imu = ChainImuModel(quiet_imu(), NO_TIMING, 1.0, params, np.random.default_rng(0))
    phi, bend, rate = math.radians(direction_deg), math.radians(30.0), 0.7
    q = np.zeros(6)
    q[2:4] = bend * math.cos(phi), bend * math.sin(phi)
    qd = np.zeros(6)
    qd[2:4] = rate * math.cos(phi), rate * math.sin(phi)
    axis = np.array([-math.sin(phi), math.cos(phi), 0.0])
    rotation = axis_angle_matrix(axis, bend)
    still = imu.read(0, ChainTrueState(0.0, q, np.zeros(6), np.zeros(6), np.zeros((3, 3))))
    np.testing.assert_allclose(still.accel_mps2[2], rotation.T @ still.accel_mps2[1],
                               atol=1e-12)
    np.testing.assert_allclose(still.accel_mps2[3], still.accel_mps2[2], atol=1e-12)
    moving = imu.read(0, ChainTrueState(0.0, q, qd, np.zeros(6), np.zeros((3, 3))))
    np.testing.assert_allclose(moving.gyro_rps[1], 0.0, atol=1e-12)
    # the rate about the bending axis, in IMU 2's axes (the axis is fixed by the rotation)
    np.testing.assert_allclose(moving.gyro_rps[2], rate * axis, atol=1e-12)
    np.testing.assert_allclose(moving.gyro_rps[3], rate * axis, atol=1e-12)


def test_rotation_vectors_match_scipy():
    v = np.random.default_rng(5).normal(0.0, 1.0, (4, 2, 3))
    v[0, 0] = 0.0
    np.testing.assert_allclose(rotation_vector_matrices(v),
                               Rotation.from_rotvec(v.reshape(-1, 3)).as_matrix().reshape(
                                   4, 2, 3, 3), atol=1e-14)


def test_sensors_are_deterministic_per_seed_and_carry_their_errors():
    scenario = load_chain_scenarios()["arm3_open"]
    robot = scenario.true_robot()
    q = np.array([0.2, 0.1, -0.3, 0.2, 0.4, -0.1])
    truth = ChainTrueState(0.5, q, np.zeros(6), np.zeros(6), np.full((3, 3), 1e4))

    def readings(seed):
        suite = ChainSensorSuite(scenario.imu, scenario.wire, scenario.mocap, scenario.timing,
                                 2.0, seed, robot.chain)
        return (suite.imu.read(50, truth), suite.wire.read(50, truth),
                suite.mocap.read(60, truth))

    first, again, other = readings(1), readings(1), readings(2)
    for a, b, c in zip(first, again, other, strict=True):
        assert a is not None and c is not None
        for name in a.__slots__:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.t_stamp_s != c.t_stamp_s  # jitter drawn from another stream
    imu, wire, mocap = first
    assert imu.accel_mps2.shape == (4, 3) and imu.gyro_rps.shape == (4, 3)
    assert np.max(np.abs(imu.gyro_rps)) > 0.0  # noise and bias on a still arm
    true_wires = cd.chamber_lengths_m(q, msgspec.structs.replace(robot.chain, segments=tuple(
        msgspec.structs.replace(s, chamber_radius_m=scenario.wire.radial_distance_m)
        for s in robot.chain.segments)))
    assert wire.lengths_m.shape == (3, 3)
    # one read after rest: the lag has moved the reading only part of the way to the truth
    rest = 0.2
    assert np.all(np.abs(wire.lengths_m - rest) < np.abs(true_wires - rest) + 1e-3)
    poses = cd.forward_kinematics(q, robot.chain)
    for j, (rot, pos) in enumerate(poses):
        assert np.linalg.norm(mocap.position_m[j] - pos) < 5e-3
        angle = math.acos(min(1.0, (np.trace(mocap.rotation[j] @ rot.T) - 1.0) / 2.0))
        assert angle < math.radians(1.0)
    assert chain_stream_rng(1, "imu").random() != chain_stream_rng(1, "wire").random()


# -- the batch paths: the same floats as one call per sample ------------------------------


def test_advance_through_equals_one_advance_per_time():
    """ChainPlant.advance_through against advance() called time by time: the same states and
    q_ddot to the last bit, repeated and sub-1e-12 s steps included, and the same end state."""
    params = chain(2)
    rng = np.random.default_rng(5)
    times = np.sort(rng.uniform(0.0, 0.4, 60))
    # a repeated time, and one 5e-13 s after the one before (below advance's 1e-12 s: no step)
    times = np.concatenate([[0.0], times[:20], times[19:20], times[20:], [0.4]])
    times[30] = times[29] + 5e-13
    t = np.arange(0.0, 0.6, 1e-3)
    set_points = np.zeros((t.size, 2, 3))
    set_points[:, 0, 2] = 8e4 * np.sin(2 * math.pi * 3.0 * t) ** 2
    set_points[:, 1, 0] = 6e4 * np.cos(2 * math.pi * 2.0 * t) ** 2
    schedule = CommandSchedule(0.0, 1e-3, set_points)
    one, batch = (ChainPlant(params, (PneumaticLag(),) * 2) for _ in range(2))
    want = rng.random(times.size) < 0.7
    states, qdd = batch.advance_through(times, schedule, want)
    for e, t_e in enumerate(times):
        one.advance(t_e - one.t_s, schedule)
        np.testing.assert_array_equal(states[e], np.concatenate(
            [one.q_rad, one.qd_rad_per_s, one.pressure_pa.reshape(-1)]))
        np.testing.assert_array_equal(qdd[e], one.qdd_rad_per_s2() if want[e] else 0.0)
    assert batch.t_s == one.t_s
    np.testing.assert_array_equal(batch.command_pa, one.command_pa)
    assert np.max(np.abs(states[:, :4])) > 0.02   # the arm moved
    with pytest.raises(ValueError, match="want_qdd: expected shape"):
        batch.advance_through(times, schedule, want[:-1])


def test_the_batch_kinematics_equal_one_call_per_state():
    params = chain(3)
    rng = np.random.default_rng(8)
    q, qd, qdd = rng.normal(0, 0.6, (7, 6)), rng.normal(0, 1.0, (7, 6)), rng.normal(0, 3.0, (7, 6))
    seg = segment_constants(params, (PneumaticLag(),) * 3)
    many = tip_kinematics_many(q, qd, qdd, seg)
    for k in range(7):
        np.testing.assert_array_equal(many[k], tip_kinematics(q[k], qd[k], qdd[k], seg))


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_tip_positions_match_forward_kinematics(n):
    params = chain(n)
    q = np.random.default_rng(n).normal(0, 0.7, (40, 2 * n))
    q[0] = 0.0
    expected = np.array([cd.forward_kinematics(row, params)[-1][1] for row in q])
    np.testing.assert_allclose(tip_positions_m(q, params), expected, rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match=r"q_rad: expected shape \(K, "):
        tip_positions_m(q[0], params)


def test_every_sensor_reads_the_same_in_one_pass_as_sample_by_sample():
    """read_all against read(k, state) for k = 0..K-1 on a moving arm, with every error term
    of arm3_open's sensors (noise, spikes, bias walk, mount, lag, backlash, jitter, drops):
    the same readings to the last bit, the same dropped samples, the wires' lag left in the
    same state."""
    scenario = load_chain_scenarios()["arm3_open"]
    robot = scenario.true_robot()
    timing = Timing(jitter_s=0.0005, drop_probability=0.1)
    rng = np.random.default_rng(2)

    def suite():
        return ChainSensorSuite(scenario.imu, scenario.wire, scenario.mocap, timing, 1.0, 4,
                                robot.chain)

    one, batch = suite(), suite()
    for kind in ("imu", "wire", "mocap"):
        model_one, model_batch = getattr(one, kind), getattr(batch, kind)
        count = model_one.stream.count
        t = np.arange(count) * model_one.stream.period_s
        q = 0.4 * np.sin(np.outer(t, rng.uniform(1.0, 4.0, 6)) + rng.uniform(0, 3, 6))
        qd, qdd = rng.normal(0, 1.0, (count, 6)), rng.normal(0, 3.0, (count, 6))
        batch_readings = model_batch.read_all(ChainTrueStates(t, q, qd, qdd))
        assert len(batch_readings) == count
        assert sum(r is None for r in batch_readings) > 0   # drops happened
        for k in range(count):
            expected = model_one.read(k, ChainTrueState(t[k], q[k], qd[k], qdd[k],
                                                        np.zeros((3, 3))))
            got = batch_readings[k]
            assert (got is None) == (expected is None), (kind, k)
            if got is not None:
                for name in got.__slots__:
                    np.testing.assert_array_equal(getattr(got, name), getattr(expected, name))
    np.testing.assert_array_equal(batch.wire.lagged, one.wire.lagged)
    np.testing.assert_array_equal(batch.wire.output, one.wire.output)
    assert batch.wire.last_t_s == one.wire.last_t_s


def _simulate_event_by_event(scenario, sample_hz):  # noqa: ANN001, ANN202
    """simulate's world one event at a time (the loop it replaced): advance, then read."""
    robot = scenario.true_robot()
    plant = ChainPlant(robot.chain, robot.lags)
    schedule = pressure_schedule(scenario, robot, 0.0, scenario.duration_s + 0.1,
                                 plant.substep_s)
    suite = ChainSensorSuite(scenario.imu, scenario.wire, scenario.mocap, scenario.timing,
                             scenario.duration_s, scenario.seed, robot.chain)
    models = {"imu": suite.imu, "wire": suite.wire, "mocap": suite.mocap}
    events = [(k / sample_hz, 0, "state", k)
              for k in range(int(math.floor(scenario.duration_s * sample_hz)) + 1)]
    for order, (name, model) in enumerate(models.items(), start=1):
        events += [(model.stream.time_s(k), order, name, k) for k in range(model.stream.count)]
    out = {"q": [], "imu": [], "wire": [], "mocap": []}
    for t_s, _, name, k in sorted(events):
        plant.advance(t_s - plant.t_s, schedule)
        if name == "state":
            out["q"].append(plant.q_rad)
            continue
        truth = ChainTrueState(t_s, plant.q_rad, plant.qd_rad_per_s, plant.qdd_rad_per_s2(),
                               plant.pressure_pa)
        out[name].append(models[name].read(k, truth))
    return out


def test_simulate_equals_the_world_event_by_event():
    """simulate (the plant advanced through every event in one compiled loop, each sensor
    read in one pass) against the per-event loop: the same truth and readings to the bit."""
    scenario = msgspec.structs.replace(chain_scenario_named("arm3_open"), duration_s=5.0)
    run = simulate(scenario, sample_hz=scenario.fusion_rate_hz, sensors=True)
    reference = _simulate_event_by_event(scenario, scenario.fusion_rate_hz)
    np.testing.assert_array_equal(run.q_rad, np.array(reference["q"]))
    assert np.max(np.abs(run.q_rad)) > 0.05   # past rest_s: the arm bends
    for kind in ("imu", "wire", "mocap"):
        got, expected = getattr(run, kind), reference[kind]
        assert_same_readings(got, expected)


def test_the_world_in_pieces_is_the_world_in_one():
    """simulate_chunks' pieces (0.37 s: boundaries between a stream's samples and on them)
    joined: simulate's run to the bit, every piece within its span of true time."""
    scenario = msgspec.structs.replace(chain_scenario_named("arm3_open"), duration_s=4.0)
    whole = simulate(scenario, sample_hz=scenario.fusion_rate_hz, sensors=True)
    pieces = list(simulate_chunks(scenario, chunk_s=0.37, sample_hz=scenario.fusion_rate_hz,
                                  sensors=True))
    assert len(pieces) == math.ceil(4.0 / 0.37)
    for i, piece in enumerate(pieces):
        assert np.all((piece.t_s >= 0.37 * i - 1e-12) & (piece.t_s < 0.37 * (i + 1)))
    joined = join_runs(pieces)
    for name in ("t_s", "q_rad", "qd_rad_per_s", "pressure_pa"):
        np.testing.assert_array_equal(getattr(joined, name), getattr(whole, name))
    for kind in ("imu", "wire", "mocap"):
        got, expected = getattr(joined, kind), getattr(whole, kind)
        assert_same_readings(got, expected)
    with pytest.raises(ValueError, match="chunk_s must be > 0"):
        next(simulate_chunks(scenario, chunk_s=0.0))


# -- scenarios ------------------------------------------------------------------------------


def test_the_open_loop_scenario_passes_through_the_straight_pose_with_a_twist():
    """arm3_open to just past its second zero crossing: no NaN, every segment within 0.5 deg
    of straight, and the tip's bending direction on either side of the first crossing turns
    (the twist) while the bend is large."""
    scenario = msgspec.structs.replace(load_chain_scenarios()["arm3_open"], duration_s=24.0)
    run = simulate(scenario)
    assert np.all(np.isfinite(run.q_rad))
    q = run.q_rad.reshape(len(run.t_s), 3, 2)
    bend = np.degrees(np.hypot(q[..., 0], q[..., 1]))
    moving = run.t_s > scenario.rest_s + 2.0
    assert np.all(bend[moving].max(axis=0) > 2.0)
    assert np.all(bend[moving].min(axis=0) < 0.5)
    tip_direction = np.degrees(np.arctan2(q[:, 2, 1], q[:, 2, 0]))
    at = {t: tip_direction[np.argmin(np.abs(run.t_s - t))] for t in (7.0, 11.0, 17.0, 21.0)}
    # each peak turns the bend by step_deg; the crossing flips it by 180 deg
    assert abs(((at[11.0] - at[7.0]) + 180.0) % 360.0 - 180.0) > 20.0
    assert abs(((at[21.0] - at[17.0]) + 180.0) % 360.0 - 180.0) > 20.0


def test_the_twist_turns_the_crossing_line_through_360_degrees():
    pattern = load_chain_scenarios()["arm3_open"].pressure
    half = pattern.period_s / 2.0
    crossings = twist_direction_rad(np.arange(7) * half, pattern)
    np.testing.assert_allclose(np.degrees(crossings[-1] - crossings[0]), 360.0)
    # held around each crossing
    np.testing.assert_allclose(twist_direction_rad(np.array([half - 0.2 * half, half]),
                                                   pattern), crossings[1])


def test_the_pressure_schedule_stays_within_the_limits_and_is_zero_at_rest():
    scenario = load_chain_scenarios()["arm2_open"]
    robot = scenario.model_robot()
    schedule = pressure_schedule(scenario, robot, 0.0, scenario.duration_s, 0.01)
    p = schedule.set_points_pa
    assert p.shape[1:] == (2, 3)
    assert np.all(p >= 0.0) and np.all(p <= scenario.p_max_psi * 6894.76)
    assert np.all(p[: int(scenario.rest_s / 0.01)] == 0.0)


def test_the_circle_reference_starts_straight_and_reaches_its_circle():
    scenarios = load_chain_scenarios()
    assert {"arm3_open", "arm3_circle", "arm2_open", "arm2_circle"} <= set(scenarios)
    scenario = scenarios["arm3_circle"]
    robot = scenario.model_robot()
    start, v0 = tip_reference(0.0, scenario, robot)
    np.testing.assert_allclose(start, [0.0, 0.0, 0.6], atol=1e-12)
    np.testing.assert_allclose(v0, 0.0)
    circle = scenario.tip
    for t in np.linspace(scenario.rest_s + circle.ramp_s, scenario.duration_s, 7):
        p, v = tip_reference(float(t), scenario, robot)
        assert math.hypot(p[0], p[1]) == pytest.approx(circle.radius_m)
        assert p[2] == pytest.approx(circle.center_m[2])
        assert np.linalg.norm(v) == pytest.approx(2 * math.pi * 0.1 * circle.radius_m)
        p2, _ = tip_reference(float(t) + 1e-6, scenario, robot)
        np.testing.assert_allclose((p2 - p) / 1e-6, v, atol=1e-6)


def test_a_scenario_with_the_wrong_number_of_amplitudes_is_named(tmp_path):
    text = default_chain_scenarios_path().read_text()
    bad = tmp_path / "arms.toml"
    bad.write_text(text.replace("amplitude_psi = [15.0, 15.0, 15.0]", "amplitude_psi = [15.0]"))
    with pytest.raises(ConfigError) as err:
        load_chain_scenarios(bad)
    assert err.value.field == "arm3_open: pressure.amplitude_psi"


# -- robot files ----------------------------------------------------------------------------


def test_load_robot_finds_the_packaged_arm3():
    robot = load_robot("arm3")
    assert Path(robot.source).resolve() == ARM3.resolve()
    assert robot.chain.n_segments == 3 and len(robot.lags) == 3
    assert all(s.length_m == 0.2 for s in robot.chain.segments)
    np.testing.assert_allclose(robot.chain.segments[0].chamber_angles_rad,
                               np.radians([120.0, 240.0, 0.0]))
    assert robot.lags[0] == PneumaticLag(inflate_tau_s=0.08, deflate_tau_s=0.35)
    # hanging: the straight pose is stable (every pole in the left half plane)
    a, _ = cd.linearise(np.zeros(6), np.zeros(6), np.zeros((3, 3)), robot.chain)
    assert np.max(np.linalg.eigvals(a).real) < 0.0
    assert load_robot(ARM3).chain == robot.chain


@pytest.mark.parametrize(("edit", "field"), [
    (("[[segment]]\n\n[[segment]]\n\n[[segment]]",
      "[[segment]]\n\n[[segment]]\nmass_kg = -0.2\n\n[[segment]]"), "segment[1].mass_kg"),
    (("length_m = 0.2", "length_m = 'long'"), "segment_defaults.length_m"),
    (("length_m = 0.2", "length_m = 0.2\nlenght_m = 0.2"), "segment_defaults.lenght_m"),
    (("deflate_tau_s = 0.35", "deflate_tau_s = -1.0"), "segment_defaults.lag.deflate_tau_s"),
    (("[120.0, 240.0, 0.0]", "[0.0, 180.0, 0.0]"), "segment_defaults.chamber_angles_deg"),
    (("[[segment]]\n\n[[segment]]\n\n[[segment]]",
      "[[segment]]\n\n[[segment]]\n\n[[segment]]\n[segment.lag]\ninflate_tau_s = 0.0"),
     "segment[2].lag.inflate_tau_s"),
    (("n_segments = 3", "n_segments = 2"), "segment"),
    (("n_segments = 3", "n_segments = 7"), "n_segments"),
    (("gravity_mps2 = [0.0, 0.0, 9.8]", "gravity_mps2 = [0.0, 9.8]"), "gravity_mps2"),
    (("format = 1", "format = 1\ncolour = 'red'"), "colour"),
])
def test_robot_file_errors_name_the_field(tmp_path, edit, field):
    text = ARM3.read_text()
    assert edit[0] in text
    path = tmp_path / "arm.toml"
    path.write_text(text.replace(edit[0], edit[1], 1))
    with pytest.raises(ConfigError) as err:
        load_robot(path)
    assert err.value.source == str(path)
    assert err.value.field == field, str(err.value)


def test_an_unknown_robot_name_lists_the_known_ones():
    with pytest.raises(ConfigError, match="arm3"):
        load_robot("arm99")
