"""The chain fusion (services.fusion.chain_estimator) and its evaluation (analysis.chain_eval).

Kinematics and Jacobians against the generated model and finite differences (at q = 0 too),
the lag against model.chamber_lag, one segment bending in a plane, arm2_open shortened to 25 s
against issue 17's targets and against each single sensor, the straight pose crossed without a
jump, malformed readings dropped and counted, and the rest calibration ended by a pressure that
bends the arm, not by a common mode that does not, its means robust to a spike.
"""

from __future__ import annotations

import math
import random
from pathlib import Path

import msgspec
import numpy as np
import pytest

from analysis.chain_eval import (
    EstimatorObserver,
    default_settings,
    evaluate_chain,
    max_step_ratio,
    run_estimator,
)
from model import chain_generated as gen
from model import chain_kinematics as ck
from model.chain_dynamics import forward_kinematics
from model.chamber_lag import PneumaticLag
from services.fusion import chain_estimator as ce
from services.runtime.robot_file import load_robot, robots_folder
from sim.chain_scenario import (
    chain_scenario_named,
    default_chain_scenarios_path,
    load_chain_scenarios,
    simulate,
    twist_pressures_pa,
)

STATES = [
    np.zeros(6),
    np.array([1e-7, -2e-7, 0.0, 3e-8, -1e-7, 0.0]),          # just off the straight pose
    np.array([0.3, -0.2, -0.1, 0.25, 0.4, 0.05]),
    np.array([1.2, 0.9, -0.7, 0.0, 0.0, -1.1]),              # large bends, closed forms
]
G_HAT = np.array([0.0, 0.0, 1.0])


def _rotations(q: np.ndarray) -> np.ndarray:
    return np.array([r for r, _ in forward_kinematics(q, load_robot("arm3").chain)])


@pytest.mark.parametrize("q", STATES)
def test_segment_rotation_jets_equal_the_generated_partials(q):
    s, ds, d2s = ck.segment_rotation_jets(q)
    for j in range(3):
        flat = gen.segment_poses_d2(q[2 * j], q[2 * j + 1], 0.2)
        tip = np.asarray(flat).reshape(2, 6, 3, 4)[0, :, :, :3]  # DERIVATIVES order
        np.testing.assert_allclose(s[j], tip[0], atol=1e-13)
        np.testing.assert_allclose(ds[j], tip[1:3], atol=1e-13)
        np.testing.assert_allclose(d2s[j], [[tip[3], tip[4]], [tip[4], tip[5]]], atol=1e-12)


@pytest.mark.parametrize("q", STATES)
def test_end_kinematics_against_forward_kinematics_and_finite_differences(q):
    rng = np.random.default_rng(3)
    qd = rng.normal(0.0, 0.3, 6)
    kin = ck.end_kinematics(q, qd, G_HAT)
    rot = _rotations(q)
    np.testing.assert_allclose(kin.gravity, -np.einsum("jba,b->ja", rot, G_HAT), atol=1e-13)
    # the body rate from the rotations' time derivative (central difference along q_dot)
    dt = 1e-6
    r_dot = (_rotations(q + dt * qd) - _rotations(q - dt * qd)) / (2 * dt)
    np.testing.assert_allclose(kin.rate, ck.vee(np.einsum("jba,jbc->jac", rot, r_dot)),
                               atol=1e-8)
    eps = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = eps
        plus, minus = ck.end_kinematics(q + e, qd, G_HAT), ck.end_kinematics(q - e, qd, G_HAT)
        np.testing.assert_allclose((plus.gravity - minus.gravity) / (2 * eps),
                                   kin.gravity_dq[:, :, k], atol=1e-8)
        np.testing.assert_allclose((plus.rate - minus.rate) / (2 * eps),
                                   kin.rate_dq[:, :, k], atol=1e-8)
        plus, minus = ck.end_kinematics(q, qd + e, G_HAT), ck.end_kinematics(q, qd - e, G_HAT)
        np.testing.assert_allclose((plus.rate - minus.rate) / (2 * eps),
                                   kin.rate_dqd[:, :, k], atol=1e-8)


def test_at_the_straight_pose_the_jacobians_are_the_bending_axes():
    """q = 0: dR_j/dDx_k turns about y, dR/dDy about -x (v = (-Dy, Dx, 0)) for every k <= j."""
    kin = ck.end_kinematics(np.zeros(6), np.zeros(6), G_HAT)
    for j in range(3):
        for k in range(3):
            expected_dqd = np.zeros((3, 2)) if k > j else np.array([[0, -1], [1, 0], [0, 0]])
            np.testing.assert_allclose(kin.rate_dqd[j][:, 2 * k:2 * k + 2], expected_dqd,
                                       atol=1e-15)
            # gravity (0, 0, -1) in the end frame tilts toward +x for a bend about y
            expected_g = np.zeros((3, 2)) if k > j else np.array([[1, 0], [0, 1], [0, 0]])
            np.testing.assert_allclose(kin.gravity_dq[j][:, 2 * k:2 * k + 2], expected_g,
                                       atol=1e-15)
    np.testing.assert_allclose(kin.rate_dq, 0.0, atol=1e-15)


@pytest.mark.parametrize("q", STATES[:3])
def test_imu_prediction_jacobians_against_finite_differences(q):
    rng = np.random.default_rng(5)
    qd = rng.normal(0.0, 0.3, 6)
    bias = rng.normal(0.0, 0.01, (3, 3))
    yaw = np.radians([12.0, -30.0, 170.0])
    tilt = np.array([ce.smallest_rotation(rng.normal(0, 0.02, 3) + [0, 0, -1], [0, 0, -1])
                     for _ in range(3)])
    pred = ce.predict_imus(q, qd, bias, yaw, tilt, G_HAT)
    np.testing.assert_allclose(np.linalg.norm(pred.h[:, :3], axis=1), 1.0, atol=1e-12)
    eps = 1e-6
    for k in range(6):
        e = np.zeros(6)
        e[k] = eps
        fd = (ce.predict_imus(q + e, qd, bias, yaw, tilt, G_HAT).h
              - ce.predict_imus(q - e, qd, bias, yaw, tilt, G_HAT).h) / (2 * eps)
        np.testing.assert_allclose(fd, pred.dh_dq[:, :, k], atol=1e-8)
        fd = (ce.predict_imus(q, qd + e, bias, yaw, tilt, G_HAT).h
              - ce.predict_imus(q, qd - e, bias, yaw, tilt, G_HAT).h) / (2 * eps)
        np.testing.assert_allclose(fd, pred.dh_dqd[:, :, k], atol=1e-8)
    for j in range(3):
        e = np.zeros(3)
        e[j] = eps
        fd = (ce.predict_imus(q, qd, bias, yaw + e, tilt, G_HAT).h
              - ce.predict_imus(q, qd, bias, yaw - e, tilt, G_HAT).h) / (2 * eps)
        np.testing.assert_allclose(fd[j], pred.dh_dyaw[j], atol=1e-8)
        np.testing.assert_allclose(np.delete(fd, j, axis=0), 0.0, atol=1e-12)


def test_the_chambers_lag_is_pneumatic_lags_step():
    robot = load_robot("arm2")
    lags = (PneumaticLag(inflate_tau_s=0.05, deflate_tau_s=0.4), PneumaticLag())
    est = ce.ChainEstimator(robot.chain, lags)
    rng = np.random.default_rng(2)
    pressure, command = rng.uniform(0, 2e5, (2, 3)), rng.uniform(0, 2e5, (2, 3))
    got = np.reshape(est._lagged(pressure.reshape(-1).tolist(), command.reshape(-1).tolist(),
                                 0.013), (2, 3))
    for j, lag in enumerate(lags):
        np.testing.assert_allclose(got[j], lag.advance(tuple(pressure[j]), tuple(command[j]),
                                                       0.013), rtol=1e-14)


def test_the_wires_lengths_are_the_chambers_at_the_wires_radius():
    """The fusion's wire model L + d_w (cos a_i, sin a_i) . q against model.chain_dynamics."""
    from model.chain_dynamics import chamber_lengths_m

    robot = load_robot("arm3")
    settings = ce.ChainFusionSettings(wire_radial_distance_m=0.031)
    est = ce.ChainEstimator(robot.chain, robot.lags, settings)
    at_wires = msgspec.structs.replace(robot.chain, segments=tuple(
        msgspec.structs.replace(s, chamber_radius_m=0.031) for s in robot.chain.segments))
    for q in STATES:
        model = est.wire_rest_m + np.einsum("jia,ja->ji", est.wire_geometry, q.reshape(3, 2))
        np.testing.assert_allclose(model, chamber_lengths_m(q, at_wires), atol=1e-15)


def test_settings_name_the_bad_field():
    with pytest.raises(ValueError, match="wire_lag_s"):
        ce.ChainFusionSettings(wire_lag_s=0.0)
    with pytest.raises(ValueError, match="accel_sigma"):
        ce.ChainFusionSettings(accel_sigma=(0.01, 0.02, 0.1))


# ---- whole runs --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def arm2_short():
    scenario = msgspec.structs.replace(chain_scenario_named("arm2_open"), duration_s=25.0)
    run = simulate(scenario, sample_hz=scenario.fusion_rate_hz, sensors=True)
    return scenario, run


def test_arm2_meets_the_targets_and_beats_each_sensor_alone(arm2_short):
    scenario, run = arm2_short
    result = evaluate_chain(scenario, run=run)
    for j, seg in enumerate(result["segments"]):
        assert seg["bend_rmse_deg"] <= 0.5, (j, seg)
        assert seg["direction_rmse_deg"] <= 3.0, (j, seg)
        assert seg["direction_scored_share"] > 0.3, (j, seg)  # the direction was scored
        for name in ("wires", "accel"):
            alone = result["baselines"][name]["segments"][j]
            assert seg["bend_rmse_deg"] < alone["bend_rmse_deg"], (name, j)
            assert seg["direction_rmse_deg"] < alone["direction_rmse_deg"], (name, j)
    assert result["tip_rmse_mm"] <= 3.0
    for name in ("wires", "accel"):
        assert result["tip_rmse_mm"] < result["baselines"][name]["tip_rmse_mm"]
    # the fusion saw every end IMU's spikes (spike_probability 0.002) and rejected some
    assert sum(result["counters"]["accel"]["rejected"]) > 0
    assert result["counters"]["dropped"] == {"pressure": 0, "imu": 0, "wire": 0}


def test_the_straight_pose_is_crossed_without_a_jump(arm2_short):
    scenario, run = arm2_short
    ticks, q, sigma, _, _ = run_estimator(scenario, run)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(sigma))
    true = np.stack([np.interp(ticks, run.t_s, c) for c in run.q_rad.T], axis=1)
    bend = np.hypot(true[:, 0::2], true[:, 1::2])
    # the run crosses the straight pose (after the rest) on both segments
    after = ticks > scenario.rest_s + 1.0
    for j in range(2):
        crossing = after & (bend[:, j] < math.radians(0.5))
        assert crossing.any(), j
        # and there the estimate is as good as anywhere: no lost direction, no divergence
        err = np.abs(np.hypot(q[crossing, 2 * j], q[crossing, 2 * j + 1]) - bend[crossing, j])
        assert np.degrees(err.max()) < 0.5, j
    # the estimate's largest step between ticks is no larger than the truth's plus noise
    assert max_step_ratio(ticks, q, true, math.radians(0.05)) < 1.5


def _one_segment_files(tmp_path: Path) -> Path:
    """A one-segment robot (arm2's segment) and a scenario bending it in the x-z plane."""
    robot_text = (robots_folder() / "arm2.toml").read_text()
    robot_text = robot_text.replace("n_segments = 2", "n_segments = 1")
    robot_text = robot_text[:robot_text.rindex("[[segment]]")].rstrip() + "\n"
    robot = tmp_path / "arm1.toml"
    robot.write_text(robot_text)
    text = default_chain_scenarios_path().read_text()
    text = text[:text.index("# ---- open loop")].replace('robot = "arm3"', f'robot = "{robot}"')
    text += """
[scenario.arm1_plane]
input = "pressure"
duration_s = 16.0
[scenario.arm1_plane.pressure]
pattern = "twist"
period_s = 10.0
amplitude_psi = [25.0]
direction0_deg = 0.0
step_deg = 0.0
"""
    path = tmp_path / "scenarios_arm1.toml"
    path.write_text(text)
    return path


def test_one_segment_in_a_plane(tmp_path):
    scenario = load_chain_scenarios(_one_segment_files(tmp_path))["arm1_plane"]
    run = simulate(scenario, sample_hz=scenario.fusion_rate_hz, sensors=True)
    assert np.max(np.abs(run.q_rad[:, 1])) < 1e-9  # the truth stays in the plane
    assert np.degrees(np.max(np.abs(run.q_rad[:, 0]))) > 8.0
    result = evaluate_chain(scenario, run=run, baselines=False)
    seg = result["segments"][0]
    assert seg["bend_rmse_deg"] <= 0.5
    assert seg["direction_rmse_deg"] <= 3.0
    ticks, q, _, _, est = run_estimator(scenario, run)
    scored = ticks > scenario.settle_s
    assert np.degrees(np.sqrt(np.mean(q[scored, 1] ** 2))) < 0.3  # out of the plane
    assert abs(math.degrees(est.x[est.iy][0]) - 12.0) < 3.0  # the mount's yaw was learnt


def test_malformed_readings_are_dropped_and_counted():
    robot = load_robot("arm2")
    est = ce.ChainEstimator(robot.chain, robot.lags)
    rest_accel = np.tile([0.0, 0.0, -9.8], (3, 1))
    zeros3 = np.zeros((3, 3))
    for k in range(200):  # 2 s of rest: the calibration
        t = 0.01 * k
        est.offer_pressure(t, np.zeros((2, 3)))
        est.offer_imu(t, rest_accel, zeros3)
        est.offer_wire(t, np.full((2, 3), 0.2))
        est.estimate(t)
    assert est.calibrated
    bad_row = rest_accel.copy()
    bad_row[2] = np.nan
    est.offer_imu(2.00, bad_row, zeros3)                      # one IMU's row: left out
    est.offer_imu(2.01, np.zeros((2, 3)), zeros3)             # wrong shape
    est.offer_imu(2.02, "not numbers", zeros3)                # not numbers
    est.offer_imu(1.50, rest_accel, zeros3)                   # older than the last
    est.offer_imu(math.nan, rest_accel, zeros3)               # no stamp
    est.offer_wire(2.01, np.full((3, 3), 0.2))                # wrong shape
    est.offer_pressure(2.01, np.full((2, 3), np.nan))         # not finite
    spike = rest_accel.copy()
    spike[1] += [8.0, -8.0, 0.0]
    est.offer_imu(2.03, spike, zeros3)                        # a spike: gated
    e = est.estimate(2.1)
    assert est.counters["dropped"] == {"pressure": 1, "imu": 4, "wire": 1}
    assert est.counters["partial"]["imu"] == 1
    assert sum(est.channel_counts()["accel"]["rejected"]) >= 1
    assert np.all(np.isfinite(e.q_rad)) and np.degrees(np.max(e.bend_rad)) < 0.2
    assert np.all(np.isfinite(e.bend_sigma_rad)) and np.all(e.direction_sigma_rad <= math.pi)


def _rest_until(est: ce.ChainEstimator, pressure_pa: np.ndarray, t_end_s: float) -> None:
    """Feed ``est`` a still, straight arm (2 segments) at 100 Hz under ``pressure_pa``."""
    for k in range(int(round(100 * t_end_s)) + 1):
        t = 0.01 * k
        est.offer_pressure(t, pressure_pa)
        est.offer_imu(t, np.tile([0.0, 0.0, -9.8], (3, 1)), np.zeros((3, 3)))
        est.offer_wire(t, np.full((2, 3), 0.2))
        est.estimate(t)


@pytest.mark.parametrize("gains", [(1.0, 1.0, 1.0), (1.0, 1.3, 0.8)])
def test_a_common_mode_pressure_does_not_end_the_calibration(gains):
    robot = load_robot("arm2")
    segments = tuple(msgspec.structs.replace(s, chamber_gains=gains)
                     for s in robot.chain.segments)
    params = msgspec.structs.replace(robot.chain, segments=segments)
    d = np.array(segments[0].chamber_directions())
    null = np.cross(d[0], d[1])
    common = np.tile(2e4 * null / np.max(np.abs(null)), (2, 1))     # no torque: D n = 0
    bending = common.copy()
    bending[1, 0] += 5e3                                           # one chamber more
    floor = ce.ChainEstimator(params, robot.lags, ce.ChainFusionSettings(
        pressure_input="chamber"))
    bent = ce.ChainEstimator(params, robot.lags, ce.ChainFusionSettings(
        pressure_input="chamber"))
    _rest_until(floor, common, 1.0)
    _rest_until(bent, bending, 1.0)
    assert not floor.calibrated           # 1.5 s of rest asked for: still calibrating
    assert bent.calibrated                # ended by the first set point that bends
    assert bent._cal.imu_count[0] <= 6    # the samples of the first 50 ms step
    _rest_until(floor, common, 1.6)
    assert floor.calibrated and floor._cal.imu_count[0] >= 145


def test_the_rest_mean_leaves_out_a_spike_and_keeps_clean_samples():
    rng = np.random.default_rng(7)
    clean = rng.normal([0.1, -0.2, -9.8], 0.06, size=(150, 3))
    mean, left_out = ce.robust_rest_mean(clean)
    assert left_out <= 2                                  # 3 axes at p = 4.7e-4 each
    np.testing.assert_allclose(mean, clean.mean(axis=0), atol=0.02)
    spiked = clean.copy()
    spiked[40] += [3.0, -3.0, 0.0]                        # the scenarios' IMU spike
    mean, left_out = ce.robust_rest_mean(spiked)
    assert left_out >= 1
    np.testing.assert_allclose(mean, np.delete(spiked, 40, axis=0).mean(axis=0), atol=0.002)
    assert abs(spiked.mean(axis=0)[0] - mean[0]) > 0.015   # what the plain mean would be off
    same = np.tile([0.0, 0.0, -9.8], (20, 1))
    same[3, 0] = 1.0
    mean, left_out = ce.robust_rest_mean(same)             # MAD 0: only the odd one out
    assert left_out == 1
    np.testing.assert_allclose(mean, [0.0, 0.0, -9.8], rtol=0.0, atol=1e-12)


def test_a_spike_in_the_rest_does_not_tilt_the_mount():
    robot = load_robot("arm2")
    rng = np.random.default_rng(3)
    est = ce.ChainEstimator(robot.chain, robot.lags)
    for k in range(160):
        t = 0.01 * k
        accel = np.tile([0.0, 0.0, -9.8], (3, 1)) + rng.normal(0.0, 0.06, (3, 3))
        if k == 50:
            accel[1] += [3.0, -3.0, 0.0]
        est.offer_pressure(t, np.zeros((2, 3)))
        est.offer_imu(t, accel, np.zeros((3, 3)))
        est.offer_wire(t, np.full((2, 3), 0.2))
        est.estimate(t)
    assert est.calibrated and est.counters["calibration_outliers"]["accel"] >= 1
    # the tilt's angle: what 150 samples of 0.06 m/s^2 noise leave (0.03 deg per axis), not
    # the spike's 0.17 deg
    angle = math.degrees(math.acos(min(1.0, (np.trace(est.tilt[0]) - 1.0) / 2.0)))
    assert angle < 0.1


def test_pressures_are_lagged_set_points_or_held_chamber_pressures():
    robot = load_robot("arm2")
    held = ce.ChainEstimator(robot.chain, robot.lags,
                             ce.ChainFusionSettings(pressure_input="chamber"))
    lagged = ce.ChainEstimator(robot.chain, robot.lags)
    step = np.full((2, 3), 1e5)
    for est in (held, lagged):
        est.offer_pressure(0.0, np.zeros((2, 3)))
        est.estimate(0.0)
        est.offer_pressure(0.0, step)
        est.estimate(0.05)  # one filter step of 50 ms
    np.testing.assert_allclose(held._pressure, step)
    tau = robot.lags[0].inflate_tau_s
    np.testing.assert_allclose(lagged._pressure, step * (1.0 - math.exp(-0.05 / tau)))


def test_the_observer_feeds_the_fusion():
    robot = load_robot("arm2")
    observer = EstimatorObserver(robot)
    assert observer.estimator.settings.pressure_input == "chamber"

    class Reading:
        def __init__(self, **fields):
            self.__dict__.update(fields)

    for k in range(50):
        t = 0.01 * k
        readings = [("imu", Reading(t_stamp_s=t, accel_mps2=np.tile([0.0, 0.0, -9.8], (3, 1)),
                                    gyro_rps=np.zeros((3, 3)))),
                    ("wire", None), ("mocap", Reading(t_stamp_s=t)),
                    ("pressure", Reading(t_stamp_s=t, pressure_pa=np.zeros((2, 3))))]
        q, qd = observer(t, None, readings)
    assert q.shape == qd.shape == (4,) and np.all(np.isfinite(q))
    assert observer.estimator.counters["dropped"] == {"pressure": 0, "imu": 0, "wire": 0}


def _tilted_rest(est: ce.ChainEstimator, n: int, imu_from_s: float, until_s: float,
                 tilt_rad: float = 0.02) -> None:
    """The arm at rest, its end IMUs mounted tilted by tilt_rad about x; IMU samples only from
    imu_from_s (a chain_imu process that came up late), pressures and wires from 0."""
    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    accel = np.tile([0.0, 0.0, -9.8], (n + 1, 1))
    accel[1:] = [0.0, -9.8 * s, -9.8 * c]
    rng = np.random.default_rng(4)
    for k in range(int(until_s * 100)):
        t = 0.01 * k
        est.offer_pressure(t, np.zeros((n, 3)))
        if t >= imu_from_s:
            est.offer_imu(t, accel + rng.normal(0.0, 0.02, accel.shape), np.zeros((n + 1, 3)))
        est.offer_wire(t, np.full((n, 3), 0.2))
        est.estimate(t)


def test_the_rest_calibration_waits_for_imus_that_start_late():
    robot = load_robot("arm2")
    late = ce.ChainEstimator(robot.chain, robot.lags)
    _tilted_rest(late, 2, imu_from_s=2.0, until_s=3.0)
    assert not late.calibrated  # 1.5 s of IMU samples from 2 s on
    _tilted_rest(late := ce.ChainEstimator(robot.chain, robot.lags), 2, 2.0, 4.0)
    assert late.calibrated and late.counters["calibration_without_imus"] == 0
    # the mounts' tilts were measured: the estimate is the straight arm it is
    assert np.abs(late.estimate(4.0).bend_rad).max() < math.radians(0.1)
    on_time = ce.ChainEstimator(robot.chain, robot.lags)
    _tilted_rest(on_time, 2, imu_from_s=0.0, until_s=2.0)
    assert on_time.calibrated  # no IMU delay, no wait: calibration_s from the first sample
    never = ce.ChainEstimator(robot.chain, robot.lags,
                              ce.ChainFusionSettings(imu_wait_s=1.0))
    _tilted_rest(never, 2, imu_from_s=math.inf, until_s=3.0)
    assert never.calibrated and never.counters["calibration_without_imus"] == 1


@pytest.mark.parametrize("seed", [0, 4])
def test_after_a_stall_every_channel_is_taken_back_and_the_error_recovers(arm2_short, seed):
    """The network (or the fusion's host) stalls now and then for up to 1.5 s: every sample
    stamped in a stall comes at its end, at once and in each sensor's order (Zenoh keeps a
    publisher's), the others 1-10 ms after their stamps; the fusion ticks every 10 ms, now
    and then 0.2 or 0.8 s apart. Samples more than five steps old are left out (late) and
    the estimate runs on the model meanwhile; then every channel, silent for longer than
    take_back_after_s, is fused ungated at its first update. Before, a returning
    accelerometer and wires were gated out for up to 2.5 s (max_consecutive_rejections):
    with seed 4 segment 2's error grew from 1.4 to 3.8 deg at a sigma of 0.3 deg, with seed
    0 to 3.75 deg."""
    scenario, run = arm2_short
    rng = random.Random(seed)
    robot = scenario.model_robot()
    angles = np.array([s.chamber_angles_rad for s in robot.chain.segments])
    stalls = [(rng.uniform(3.0, 24.0), rng.uniform(0.05, 1.5))
              for _ in range(rng.randrange(0, 6))]
    readings = sorted([(r.t_stamp_s, 0, r) for r in run.imu if r is not None]
                      + [(r.t_stamp_s, 1, r) for r in run.wire or [] if r is not None],
                      key=lambda x: (x[0], x[1]))
    last = [0.0, 0.0]
    arrivals = []
    for t, kind, r in readings:
        a = t + 0.001 + rng.expovariate(1.0 / 0.002)
        for start, length in stalls:
            if start <= t < start + length:
                a = max(a, start + length + rng.uniform(0.0, 0.01))
        last[kind] = max(a, last[kind])
        arrivals.append((last[kind], kind, r))
    arrivals.sort(key=lambda x: x[0])
    est = ce.ChainEstimator(robot.chain, robot.lags, default_settings(scenario))
    i, tick, worst_after = 0, 0.0, 0.0
    settled = [(start + length + 0.5, min([s for s, _ in stalls if s > start + length]
                                          + [scenario.duration_s]))
               for start, length in stalls]
    while tick < scenario.duration_s:
        tick += rng.choice([0.01] * 20 + [0.002, 0.03, 0.2, 0.8])
        est.offer_pressure(tick, twist_pressures_pa(np.array([tick]), scenario, angles)[0])
        while i < len(arrivals) and arrivals[i][0] <= tick:
            _, kind, r = arrivals[i]
            i += 1
            if kind == 0:
                est.offer_imu(r.t_stamp_s, r.accel_mps2, r.gyro_rps)
            else:
                est.offer_wire(r.t_stamp_s, r.lengths_m)
        e = est.estimate(tick)
        assert np.all(np.isfinite(e.q_rad)) and np.all(np.isfinite(e.bend_sigma_rad))
        if any(lo <= tick < hi for lo, hi in settled):
            true = np.array([np.interp(tick, run.t_s, c) for c in run.q_rad.T])
            error = np.hypot(e.q_rad[0::2], e.q_rad[1::2]) - np.hypot(true[0::2], true[1::2])
            worst_after = max(worst_after, float(np.degrees(np.abs(error).max())))
    counts = est.channel_counts()
    print(f"\nstalls {[(round(s, 2), round(n, 2)) for s, n in stalls]}: worst bend error from "
          f"0.5 s after a stall to the next {worst_after:.2f} deg; late {est.counters['late']}; "
          f"{counts}")
    assert est.counters["late"] > 0
    for kind in ("accel", "wire"):
        assert min(counts[kind]["taken_back"]) >= 1, kind
    assert worst_after < 1.0
