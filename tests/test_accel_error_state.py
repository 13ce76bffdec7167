"""The kinematic estimator's accelerometer-error state (``KinematicTuning.accel_error_tau_s``):
its scalar algebra against a plain three-state Kalman filter written with matrices, what it
buys on a slow accelerometer error, and the rig file that must say the same time constant in
its two tables."""

from __future__ import annotations

import math

import numpy as np
import pytest

from analysis.rig import load_rig, preset_path
from schemas.config_files import ConfigError
from services.fusion.estimators import ANGLE, RATE, GyroDrivenKF, KinematicTuning, Row

TAU_S = 3.0
DT_S = 0.01
GATE = 10.828


def _gm(rng: np.random.Generator, n: int, std: float, tau_s: float) -> np.ndarray:
    """A first-order Gauss-Markov sequence at DT_S, stationary from its first sample."""
    phi = math.exp(-DT_S / tau_s)
    out = np.empty(n)
    out[0] = rng.normal(scale=std)
    for k in range(1, n):
        out[k] = phi * out[k - 1] + rng.normal(scale=std * math.sqrt(1.0 - phi * phi))
    return out


def _motion(n: int) -> tuple[np.ndarray, np.ndarray]:
    t = (np.arange(n) + 1) * DT_S
    return 0.5 * np.sin(0.7 * t), 0.35 * np.cos(0.7 * t)


def test_the_error_state_is_a_three_state_kalman_filter():
    """theta, b, e with F = [[1, -dt, 0], [0, 1, 0], [0, 0, phi]], Q = diag(q_w dt, q_b dt,
    var_e (1 - phi^2)), the accelerometer's H = (1, 0, 1), R its white rest variance: the
    textbook filter, here with numpy matrices, gives the same estimate and covariance."""
    tuning = KinematicTuning(accel_error_tau_s=TAU_S, accel_error_std_rad=0.05)
    est = GyroDrivenKF(kinematic=tuning)
    est.start(0.1, 0.0)
    x = np.array([0.1, 0.0, 0.0])
    p = np.diag([est.P[0][0], est.P[1][1], tuning.accel_error_std_rad ** 2])
    phi = math.exp(-DT_S / TAU_S)
    f = np.array([[1.0, -DT_S, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, phi]])
    q = np.diag([tuning.rate_noise_psd_rad2_per_s * DT_S, tuning.bias_walk_psd_rad2_per_s3 * DT_S,
                 tuning.accel_error_std_rad ** 2 * (1.0 - phi * phi)])
    h = np.array([1.0, 0.0, 1.0])
    r = tuning.adaptive_var_min_rad2
    rng = np.random.default_rng(11)
    omega_before = 0.0
    for k in range(500):
        omega = 0.3 * math.sin(0.01 * k) + 0.01 + rng.normal(scale=0.003)
        z = 0.1 + rng.normal(scale=0.02)
        rows = [Row("accel", z, ANGLE, 0.1 ** 2, math.inf), Row("gyro_rate", omega, RATE, 1e-5)]
        est.predict((0.0, 0.0, 0.0), DT_S, rows)
        est.update(rows)
        x = f @ x + np.array([0.5 * (omega_before + omega) * DT_S, 0.0, 0.0])
        omega_before = omega
        p = f @ p @ f.T + q
        s = h @ p @ h + r
        gain = p @ h / s
        x = x + gain * (z - h @ x)
        p = p - np.outer(gain, h @ p)
        assert [est.x[0], est.x[1], est.accel_error] == pytest.approx(x, abs=1e-12)
        ours = np.array([[est.P[0][0], est.P[0][1], est.accel_error_cov[0]],
                         [est.P[1][0], est.P[1][1], est.accel_error_cov[1]],
                         [est.accel_error_cov[0], est.accel_error_cov[1],
                          est.accel_error_cov[2]]])
        np.testing.assert_allclose(ours, p, rtol=1e-9, atol=1e-15)


def _run(est: GyroDrivenKF, accel_error: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The angle errors and their variances over a motion with a gyro of bias 0.01 rad/s and
    an accelerometer angle off by ``accel_error`` plus 0.1 deg of white noise."""
    rng = np.random.default_rng(seed)
    theta, rate = _motion(len(accel_error))
    est.start(0.0, rate[0])
    errors, variances = [], []
    for k in range(len(accel_error)):
        gyro = Row("gyro_rate", rate[k] + 0.01 + rng.normal(scale=0.003), RATE, 0.003 ** 2)
        accel = Row("accel", theta[k] + accel_error[k] + rng.normal(scale=0.0017), ANGLE,
                    0.05 ** 2, GATE)
        est.predict((0.0, 0.0, 0.0), DT_S, [accel, gyro])
        est.update([accel, gyro])
        x, p = est.output()
        errors.append(x[0] - theta[k])
        variances.append(p[0][0])
    return np.array(errors), np.array(variances)


@pytest.mark.parametrize("seed", range(4))
def test_a_slow_accelerometer_error_is_carried_by_the_gyro_and_its_sigma_holds(seed):
    """300 s with the accelerometer angle off by a Gauss-Markov error of 1.5 deg over 3 s
    (a low-passed angle's slow error): as a state, the error is smaller than fused as white
    noise with its variance matched (the default), and the 2-sigma band holds the truth
    about 95 % of the time, where the white row's is overconfident (seeds 0-9: 0.43-0.72
    of the white row's error, coverage 0.89-1.00 against 0.13-0.19)."""
    rng = np.random.default_rng(100 + seed)
    slow = _gm(rng, 30000, math.radians(1.5), TAU_S)
    white_err, white_var = _run(GyroDrivenKF(), slow, seed)
    state = GyroDrivenKF(kinematic=KinematicTuning(accel_error_tau_s=TAU_S,
                                                   accel_error_std_rad=math.radians(1.5)))
    state_err, state_var = _run(state, slow, seed)
    settled = slice(3000, None)  # after 30 s: the bias learnt
    rms_white = math.degrees(float(np.sqrt(np.mean(white_err[settled] ** 2))))
    rms_state = math.degrees(float(np.sqrt(np.mean(state_err[settled] ** 2))))
    cover_white = float(np.mean(np.abs(white_err[settled]) <= 2.0 * np.sqrt(white_var[settled])))
    cover_state = float(np.mean(np.abs(state_err[settled]) <= 2.0 * np.sqrt(state_var[settled])))
    print(f"\nseed {seed}: white {rms_white:.3f} deg (2-sigma {cover_white:.2f}), "
          f"state {rms_state:.3f} deg (2-sigma {cover_state:.2f})")
    assert rms_state < 0.8 * rms_white
    assert 0.85 <= cover_state <= 1.0
    assert cover_white < 0.5


def test_the_rig_preset_low_passes_and_models_the_error_with_one_time_constant():
    rig = load_rig(preset_path("imu_hinge"))
    assert rig.imu.accel_tau_s > 0.0
    assert rig.fusion.kinematic.accel_error_tau_s == rig.imu.accel_tau_s


def test_a_rig_whose_two_time_constants_differ_is_refused_naming_the_field(tmp_path):
    text = preset_path("imu_hinge").read_text().replace(
        "accel_error_tau_s = 3.0", "accel_error_tau_s = 2.0")
    assert "accel_error_tau_s = 2.0" in text
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_rig(path)
    message = str(err.value)
    assert "fusion.kinematic.accel_error_tau_s" in message
    assert "imu.accel_tau_s (3.0)" in message
    assert str(path) in message


def test_a_bad_error_std_names_the_field():
    with pytest.raises(ValueError, match="accel_error_std_rad"):
        KinematicTuning(accel_error_std_rad=0.0)
    with pytest.raises(ValueError, match="accel_error_tau_s"):
        KinematicTuning(accel_error_tau_s=-1.0)
