"""The real recordings of ../shared/data/hinge-trial2 replayed offline: the motion capture's
clock offset, the lag-corrected and consistency figures, the adaptive kinematic estimator
against the gyro alone and the peers (analysis.orientation_peers), and the synthetic checks of
the pieces (lag estimator, covariance matching, the peers' geometry)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import msgspec
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from analysis.calibrate import calibrate, write_calibration
from analysis.orientation_peers import (
    complementary,
    hinge_angle_from_orientations,
    vqf_hinge_angle,
)
from analysis.replay import estimate_lag_s, replay_offline
from analysis.report import recording_series
from analysis.rig import load_rig, preset_path
from model.sensor_geometry import Mount
from recording.csv_import import import_folder
from recording.mcap_file import RecordingWriter
from services.fusion.estimators import ANGLE, RATE, GyroDrivenKF, KinematicTuning, Row

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "hinge-trial2"
HINGE_RIG = preset_path("imu_hinge")

needs_data = pytest.mark.skipif(not DATA.exists(), reason=f"{DATA} is absent: the real "
                                "recording lives beside this repository, not in it")


# ---- the two recordings, imported once ---------------------------------------------------------

@pytest.fixture(scope="module")
def hinge(tmp_path_factory):
    """{'rigid': (mcap, rig file), 'nonrigid': (mcap, calibrated rig file)}; the non-rigid
    one imported with the default mounting and calibrated as the README shows."""
    if not DATA.exists():
        pytest.skip(f"{DATA} is absent")
    folder = tmp_path_factory.mktemp("hinge")
    out = {}
    for mount, rig_file in (("rigid", HINGE_RIG), ("nonrigid", None)):
        path = folder / f"{mount}.mcap"
        with RecordingWriter(path) as writer:
            import_folder(DATA, writer, mount, load_rig(rig_file).imu if rig_file else None)
        out[mount] = (path, HINGE_RIG)
    calibrated = folder / "nonrigid_rig.toml"
    rig, report = calibrate(out["nonrigid"][0], load_rig(HINGE_RIG))
    write_calibration(calibrated, rig, report, str(out["nonrigid"][0]))
    out["nonrigid"] = (out["nonrigid"][0], calibrated)
    return out


@needs_data
def test_calibrate_writes_a_rig_that_learns_no_axis(hinge):
    """The axes ``softfuse calibrate`` identified are what the rig is to use, even from a prior
    that would learn one (the defaults): on hinge-trial2 a rig that learnt the tip's axis
    while its base turned read 3.5 deg instead of 0.96 deg."""
    path = hinge["nonrigid"][0]
    rig, _ = calibrate(path, msgspec.structs.replace(
        load_rig(HINGE_RIG), imu=msgspec.structs.replace(load_rig(HINGE_RIG).imu,
                                                         learn_tip_axis=True)))
    assert rig.imu.learn_tip_axis is False
    assert load_rig(hinge["nonrigid"][1]).imu.learn_tip_axis is False


@pytest.fixture(scope="module")
def replays(hinge):
    """Each recording replayed offline with its rig, peers included."""
    return {name: replay_offline(path, load_rig(rig), peers=True)
            for name, (path, rig) in hinge.items()}


@needs_data
@pytest.mark.parametrize("name", ["rigid", "nonrigid"])
def test_mocap_lag_is_estimated_and_lag_correction_never_hurts(replays, name):
    r = replays[name]
    print(f"\n{name}: lag {r.mocap_lag_s * 1e3:+.2f} ms; raw {r.rmse_mocap_deg}; "
          f"lag-corrected {r.rmse_mocap_deg_lag_corrected}")
    assert math.isfinite(r.mocap_lag_s)
    assert abs(r.mocap_lag_s) <= 0.05
    assert set(r.rmse_mocap_deg_lag_corrected) == set(r.rmse_mocap_deg)
    # the lag is estimated on the default estimator: there it cannot do worse than none
    assert r.rmse_mocap_deg_lag_corrected[r.default] <= r.rmse_mocap_deg[r.default]
    for series, raw in r.rmse_mocap_deg.items():
        # every series is scored with the same lag; a lag of a few ms helps or hurts by little
        assert r.rmse_mocap_deg_lag_corrected[series] <= raw + 0.01, series


@needs_data
@pytest.mark.parametrize(("name", "bound_deg"), [("rigid", 1.2), ("nonrigid", 2.5)])
def test_kinematic_estimator_beats_the_gyro_and_matches_the_complementary_filter(
        replays, name, bound_deg):
    """Within the issue's targets (1.2 deg rigid, 2.5 non-rigid; measured 0.516 and 2.204:
    0.852 and 2.379 before the rig low-passed gravity and modelled its slow error), at least
    15 % below the gyro alone as recorded and lag-corrected (73 % and 80 % below), and
    within 5 % of the complementary filter on the same low-passed angles (1.2 % and 2.0 %
    above it: the strict target is the xfail below)."""
    r = replays[name]
    assert r.default == "kinematic"
    assert "complementary" in r.peers
    rmse = r.rmse_mocap_deg
    print(f"\n{name}: {rmse}")
    assert rmse["kinematic"] <= bound_deg
    assert rmse["kinematic"] <= 0.85 * rmse["gyro"]
    assert rmse["kinematic"] <= 1.05 * rmse["complementary"]
    lag_corrected = r.rmse_mocap_deg_lag_corrected
    assert lag_corrected["kinematic"] <= 0.85 * lag_corrected["gyro"]
    assert lag_corrected["kinematic"] <= 1.05 * lag_corrected["complementary"]


@needs_data
def test_rigid_lag_corrected_error_is_within_the_target(replays):
    """Issue 14's target for hinge-trial2 rigid, lag-corrected: <= 0.5 deg (0.468; VQF with
    the hinge's heading correction 0.430)."""
    assert replays["rigid"].rmse_mocap_deg_lag_corrected["kinematic"] <= 0.5


@needs_data
@pytest.mark.parametrize("name", ["rigid", "nonrigid"])
def test_consistency_figures_are_reported(replays, name):
    r = replays[name]
    doc = r.as_json()
    json.dumps(doc, allow_nan=False)  # NaN would be null: strict JSON
    coverage = doc["coverage_2sigma"]["kinematic"]
    # the low-passed accelerometer's slow error is a state (its prior conservative): the
    # 2-sigma band holds the truth (1.00 and 0.98; fused as white noise: 0.59 and 0.27)
    assert 0.9 <= coverage <= 1.0
    nis = doc["mean_nis"]["kinematic"]
    assert set(nis) == {"accel"}  # the gyro rate is the input: no innovation, no NIS
    # one-step innovations of a smooth error are small against a Gauss-Markov model of its
    # variance (estimators.KinematicTuning.accel_error_std_rad): well below 1 (0.02 and
    # 0.18), never the tens of an overconfident row
    assert 0.005 < nis["accel"] < 1.5
    assert 0.0 <= doc["rejected_share"]["kinematic"]["accel"] < 0.1


@needs_data
def test_vqf_peer_runs_and_is_scored_like_the_estimators(replays):
    pytest.importorskip("vqf")
    for name, r in replays.items():
        assert "vqf" in r.peers, r.peers_unavailable
        print(f"\n{name}: vqf {r.rmse_mocap_deg['vqf']:.3f} deg, lag-corrected "
              f"{r.rmse_mocap_deg_lag_corrected['vqf']:.3f}")
        # far better than its own inputs' angles: the geometry (mounting, heading) is right
        assert r.rmse_mocap_deg["vqf"] < 0.5 * r.rmse_mocap_deg["gyro"]


@needs_data
def test_kinematic_estimator_beats_vqf_on_the_nonrigid_recording(replays):
    """The soft mounts: at or below VQF 6D as recorded and lag-corrected (measured 2.204
    against 2.615)."""
    pytest.importorskip("vqf")
    r = replays["nonrigid"]
    assert r.rmse_mocap_deg["kinematic"] <= r.rmse_mocap_deg["vqf"]
    assert r.rmse_mocap_deg_lag_corrected["kinematic"] <= r.rmse_mocap_deg_lag_corrected["vqf"]


@needs_data
@pytest.mark.xfail(strict=True, reason="issue 14 item 7, open: the rig now low-passes gravity "
                   "in the gyro's frame over 3 s (model.inertial_gravity, VQF's tauAcc) and the "
                   "kinematic estimator carries the low-passed angle's slow error as a "
                   "Gauss-Markov state: 0.516 deg (0.852 before), but VQF 6D gets 0.475 and "
                   "the complementary filter on the same angles 0.510. The error's variance is "
                   "a conservative prior (coverage 1.00, mean NIS 0.02): matched to the "
                   "innovations it fell too low and the estimate followed the accelerometer "
                   "(0.67-0.73 deg; estimators.KinematicTuning.accel_error_std_rad)")
def test_kinematic_estimator_beats_vqf_and_the_complementary_filter_on_the_rigid_recording(
        replays):
    pytest.importorskip("vqf")
    r = replays["rigid"]
    assert r.rmse_mocap_deg["kinematic"] <= min(r.rmse_mocap_deg["vqf"],
                                                r.rmse_mocap_deg["complementary"])


@needs_data
@pytest.mark.xfail(strict=True, reason="issue 14 item 7, open: on the non-rigid recording the "
                   "complementary filter on the same low-passed angles gets 2.160 deg, the "
                   "kinematic estimator 2.204 (VQF 6D 2.615)")
def test_kinematic_estimator_beats_the_complementary_filter_on_the_nonrigid_recording(replays):
    r = replays["nonrigid"]
    assert r.rmse_mocap_deg["kinematic"] <= r.rmse_mocap_deg["complementary"]


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "orchestration.cli", *args],
                          capture_output=True, text=True, timeout=300, check=False)


@needs_data
def test_replay_fast_picks_the_kinematic_estimator_without_pressures(hinge):
    path = hinge["rigid"][0]
    run = _cli("replay", str(path), "--fast", "--json")  # the default rig: rekf
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["default"] == "kinematic"
    assert "rekf needs the chamber pressures" in out["picked"]
    assert set(out["rmse_mocap_deg"]) >= {"kinematic", "accel", "gyro", "complementary"}
    text = _cli("replay", str(path), "--fast", "--rig", str(HINGE_RIG))
    assert text.returncode == 0, text.stderr
    assert "default estimator: kinematic" in text.stdout
    assert "lag" in text.stdout and "lag-corr." in text.stdout
    # asked for by name, an estimator that needs pressures is still refused
    run = _cli("replay", str(path), "--fast", "--estimator", "rekf", "--json")
    assert run.returncode == 2
    assert "rekf need the chamber pressures" in run.stderr
    assert "Traceback" not in run.stderr


@needs_data
def test_report_draws_the_accelerometer_with_the_rigs_mounting(hinge):
    """The non-rigid recording was imported with the default mounting (its imu/angles have
    the opposite sign); the report draws the accelerometer angle the fusion used."""
    path, rig_file = hinge["nonrigid"]
    series, estimator, replayed = recording_series(path, load_rig(rig_file))
    assert estimator == "kinematic" and replayed is not None
    et, eq = series["estimate"]
    at, aq = series["accel"]
    agreement = np.corrcoef(np.interp(at, et, eq), aq)[0, 1]
    assert agreement > 0.8


# ---- synthetic checks ------------------------------------------------------------------------

def _truth(t: np.ndarray) -> np.ndarray:
    return 0.6 * np.sin(1.3 * t) + 0.3 * np.sin(3.7 * t + 0.4) + 0.1 * np.sin(7.1 * t)


@pytest.mark.parametrize("shift_s", [0.0137, -0.0218, 0.0])
def test_lag_estimator_recovers_a_known_shift(shift_s):
    """Mocap at 30 Hz whose stamps are late by shift_s; an estimate at 100 Hz with noise and a
    slow drift (fixed seed): the lag is found within 2 ms, between grid points too."""
    rng = np.random.default_rng(11)
    truth_t = np.arange(0.0, 60.0, 1.0 / 30.0)
    truth_v = _truth(truth_t - shift_s)  # the instant t - shift is stamped t
    t = np.arange(0.5, 59.5, 0.01)
    estimate = _truth(t) + rng.normal(scale=0.01, size=t.size) + 0.002 * t / 60.0
    valid = np.ones(truth_t.size, dtype=bool)
    valid[300:320] = False  # lost tracking
    lag = estimate_lag_s(t, estimate, truth_t, truth_v, valid)
    assert lag == pytest.approx(shift_s, abs=0.002)


def test_lag_estimator_is_bounded_and_says_nan_without_truth():
    truth_t = np.arange(0.0, 20.0, 1.0 / 30.0)
    t = np.arange(1.0, 19.0, 0.01)
    lag = estimate_lag_s(t, _truth(t), truth_t, _truth(truth_t - 0.5), np.ones(truth_t.size,
                                                                               dtype=bool))
    assert abs(lag) <= 0.2 + 1e-12  # never further than the bound
    none = estimate_lag_s(t, _truth(t), truth_t, _truth(truth_t),
                          np.zeros(truth_t.size, dtype=bool))
    assert math.isnan(none)


def _kinematic_run(est: GyroDrivenKF, accel_std: np.ndarray, r_var: float = 0.1**2,
                   seed: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """theta = 0.5 sin t, gyro with bias 0.01 rad/s and noise, the accelerometer angle with
    noise of the given std per step (100 Hz), its row coming with r_var; returns the angle
    errors and the adapted variances."""
    rng = np.random.default_rng(seed)
    est.start(0.0, 0.5)
    dt = 0.01
    errors, adapted = [], []
    for k, std in enumerate(accel_std):
        t = (k + 1) * dt
        theta, rate = 0.5 * math.sin(t), 0.5 * math.cos(t)
        gyro = Row("gyro_rate", rate + 0.01 + rng.normal(scale=0.003), RATE, 0.003**2)
        accel = Row("accel", theta + rng.normal(scale=std), ANGLE, r_var, 10.828)
        est.predict((0.0, 0.0, 0.0), dt, [accel, gyro])
        est.update([accel, gyro])
        errors.append(est.output()[0][0] - theta)
        adapted.append(est.adapted_var.get("accel", math.nan))
    return np.array(errors), np.array(adapted)


def test_accelerometer_variance_follows_its_own_innovations():
    """20 s of a quiet accelerometer (0.2 deg of noise), 20 s of a shaken one (10 deg), 20 s
    quiet again. The adapted variance follows the noise; in the shaken part the estimate is
    better than with any fixed variance (the quiet one's, the row's 0.1 rad, the shaken
    one's), and its worst part is better than every fixed variance's worst part."""
    quiet_std, shaken_std = 0.0035, 0.17
    std = np.concatenate([np.full(2000, quiet_std), np.full(2000, shaken_std),
                          np.full(2000, quiet_std)])
    errors, adapted = _kinematic_run(GyroDrivenKF(), std)
    assert np.median(adapted[1000:2000]) == pytest.approx(quiet_std**2, rel=0.5)
    assert np.median(adapted[3000:4000]) == pytest.approx(shaken_std**2, rel=0.5)

    parts = (slice(1000, 2000), slice(2000, 4000), slice(4000, 4300), slice(5000, 6000))

    def rms_by_part(e: np.ndarray) -> list[float]:
        return [float(np.sqrt(np.mean(e[p] * e[p]))) for p in parts]

    adaptive = rms_by_part(errors)
    assert adaptive[1] < 0.01  # rad: the shaking hardly reaches the estimate
    for r_var in (quiet_std**2, 0.1**2, shaken_std**2):
        fixed, _ = _kinematic_run(GyroDrivenKF(kinematic=KinematicTuning(
            adaptive_window_s=0.0)), std, r_var)
        fixed_parts = rms_by_part(fixed)
        assert adaptive[1] < fixed_parts[1], r_var
        assert max(adaptive) < max(fixed_parts), r_var


def test_one_accelerometer_spike_does_not_blind_the_row():
    """A 1 rad spike is gated, and enters the window clipped at the gate: the variance stays
    small enough that the next quiet samples are fused."""
    est = GyroDrivenKF()
    est.start(0.0, 0.0)
    statuses, adapted = [], []
    rng = np.random.default_rng(2)
    for k in range(400):
        z = rng.normal(scale=0.003) + (1.0 if k == 200 else 0.0)
        accel = Row("accel", z, ANGLE, 0.1**2, 10.828)
        gyro = Row("gyro_rate", 0.0, RATE, 0.003**2)
        est.predict((0.0, 0.0, 0.0), 0.01, [accel, gyro])
        statuses.append({r.name: r.status for r in est.update([accel, gyro])})
        adapted.append(est.adapted_var["accel"] if "accel" in est.adapted_var else math.nan)
    assert statuses[200]["accel"] == "rejected"
    assert all(s["accel"] == "fused" for s in statuses[201:])
    assert max(adapted[201:]) < 0.01**2  # not the 1 rad^2 an unclipped spike would give


def test_kinematic_tuning_rejects_bad_bounds():
    with pytest.raises(ValueError, match="adaptive_var_min_rad2"):
        KinematicTuning(adaptive_var_min_rad2=1.0, adaptive_var_max_rad2=0.1)
    with pytest.raises(ValueError, match="adaptive_window_s"):
        KinematicTuning(adaptive_window_s=-1.0)


def test_complementary_filter_follows_a_biased_gyro_and_a_noisy_accelerometer():
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 30.0, 0.025)
    theta = _truth(t)
    rate = np.gradient(theta, t)
    out = complementary(t, theta + rng.normal(scale=0.05, size=t.size), rate + 0.02)
    late = slice(400, None)
    # a bias b leaves b tau behind: 0.02 rad/s x 1.225 s
    assert np.mean(out[late] - theta[late]) == pytest.approx(0.02 * 1.225, abs=0.01)
    assert np.std(out[late] - theta[late]) < 0.02


def _hinge_motion(n: int, period_s: float):
    """A base that sways about vertical and is tilted 0.3 rad about y; the tip turned about the
    hinge (x in both IMUs) by theta(t). Returns t, theta, base and tip rotations (IMU -> earth),
    and their gyro and accelerometer samples (no linear acceleration)."""
    t = np.arange(n) * period_s
    psi = 0.4 * np.sin(0.7 * t)
    psi_rate = 0.28 * np.cos(0.7 * t)
    theta = 0.8 * np.sin(2.0 * t)
    theta_rate = 1.6 * np.cos(2.0 * t)
    r_base = Rotation.from_rotvec(np.outer(psi, [0.0, 0.0, 1.0])) * Rotation.from_rotvec(
        [0.0, 0.3, 0.0])
    hinge = Rotation.from_rotvec(np.outer(theta, [1.0, 0.0, 0.0]))
    r_tip = r_base * hinge
    gyro_base = r_base.inv().apply(np.outer(psi_rate, [0.0, 0.0, 1.0]))
    gyro_tip = hinge.inv().apply(gyro_base) + np.outer(theta_rate, [1.0, 0.0, 0.0])
    up = np.array([0.0, 0.0, 9.81])
    return (t, theta, r_base, r_tip, gyro_base, gyro_tip, r_base.inv().apply(up),
            r_tip.inv().apply(up))


def test_hinge_angle_from_orientations_ignores_each_frames_heading():
    t, theta, r_base, r_tip, *_ = _hinge_motion(800, 0.025)
    # each 6D earth frame has its own heading: 1 rad and -2 rad about vertical
    base = (Rotation.from_rotvec([0.0, 0.0, 1.0]) * r_base).as_matrix()
    tip = (Rotation.from_rotvec([0.0, 0.0, -2.0]) * r_tip).as_matrix()
    mount = Mount(axis=(1.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))
    angle = hinge_angle_from_orientations(base, tip, mount, mount, t)
    assert np.max(np.abs(angle - theta)) < 1e-9


def test_vqf_peer_tracks_a_synthetic_hinge_and_is_stamped_half_a_period_late():
    pytest.importorskip("vqf")
    period = 0.025
    t, theta, _, _, gyro_base, gyro_tip, acc_base, acc_tip = _hinge_motion(2400, period)
    mount = Mount(axis=(1.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))
    t_out, angle = vqf_hinge_angle(t, acc_base, gyro_base, acc_tip, gyro_tip, mount, mount)
    assert np.allclose(t_out, t + period / 2)
    late = t > 5.0

    def rms_deg(reference: np.ndarray) -> float:
        return math.degrees(float(np.sqrt(np.mean((angle[late] - reference[late]) ** 2))))

    at_output = rms_deg(0.8 * np.sin(2.0 * t_out))
    at_sample = rms_deg(theta)
    print(f"\nvqf on a synthetic hinge: {at_output:.3f} deg at t + T/2, {at_sample:.3f} at t")
    assert at_output < 0.3
    assert at_output < 0.5 * at_sample
