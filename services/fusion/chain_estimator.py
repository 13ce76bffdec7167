"""One EKF for an arm of N soft segments bending in 3-D: IMUs, gyros, wires and the chain model.

Issue 17 item 4. Pure numpy/scipy over ``model.*``: no messaging, no simulator; the offline
evaluation (``analysis.chain_eval``) and a closed-loop runner call it the same way.

API
---
::

    est = ChainEstimator(params, lags, ChainFusionSettings(...))
    est.offer_pressure(t_s, p_pa)             # (N, 3) [Pa]: the chambers' set points
                                              # (or measured pressures: pressure_input)
    est.offer_imu(t_s, accel_mps2, gyro_rps)  # (N + 1, 3) each: row 0 the base, row j end j
    est.offer_wire(t_s, lengths_m)            # (N, 3) [m]: segment j's wire i at chamber i
    e = est.estimate(t_s)                     # ChainEstimate at t_s

Samples arrive in stamp order per sensor (a sample older than its sensor's last one is
dropped and counted); the stamp is the sample time. ``estimate(t_s)`` advances the filter in
steps of ``1 / filter_rate_hz`` (20 Hz) up to t_s, fusing at each step the mean of every
sensor's samples stamped within it (at their mean stamp, see *time*; the wires' at
``wire_fusion_hz``), and returns the last step's state extrapolated to t_s by q_dot (the
caller may ask at any rate: eval asks at the scenario's 100 Hz). A malformed sample (not
numbers, wrong shape, a stamp not finite) is dropped and counted in ``counters["dropped"]``,
never raised; an IMU's or a segment's wires' row alone that is not finite is left out and
the sample counted in ``counters["partial"]``. Once calibrated, a device whose readings have
repeated exactly (all six of an end IMU's components, all three of a segment's wires) for
``stuck_after_s`` is stuck: its repeats are left out from then on and counted in
``counters["repeated"]``, until its first changed reading. Real readings carry noise in their
last bits (a BNO055's noise is one to several of its LSBs: ten repeats of six components in a
row do not happen), so such a run is a hung I2C read returning the last registers or a snagged
wire holding its length, and says nothing new; fusing it would pull the arm toward where it
was. (At rest, before calibration, repeats are taken: a noise-free reading of a still arm is
the rest.)

State (10 N)
------------
x = (q (2N), q_dot (2N), q_w (2N), b (3N), psi (N)):

* q = (Dx_1, Dy_1, ..., Dx_N, Dy_N) [rad], Della Santina et al.'s bending components
  (model.chain_dynamics), and q_dot [rad/s]. Nothing in the filter is written in (bend,
  direction): the straight pose is an ordinary point (bend and direction are read off q
  only for the output).
* q_w [rad]: q seen through the draw wires' first-order lag (time constant
  ``wire_lag_s``): a wire's length is linear in q, so the lagged length is the same linear
  function of the lagged q, q_w' = (q - q_w) / tau_w; 2 states per segment instead of 3 per
  wire, and the lag is modelled, not added to the noise.
* b_j [rad/s]: end IMU j's gyro bias (the base is fixed, its gyro reads no rotation: biases
  are relative to it), a random walk (``gyro_bias_walk_rps_per_sqrt_s``).
* psi_j [rad]: end IMU j's mount yaw about its segment end's z axis (the arm's axis). Each end
  IMU's mount is R_m,j = R_z(psi_j) T_j: the tilt T_j is calibrated at rest (below) and psi_j,
  which the straight pose cannot show, is estimated online. From the IMUs alone a common turn
  of every bending direction and every psi about the vertical is invisible (gyros and
  gravity are both unchanged by it), and the relative yaws show only through the
  segments' lack of torsion; the wires (whose angles are the chambers') and the model
  (whose inputs are the chambers') fix it once the arm bends.

Rest calibration (the first ``calibration_s``: the arm straight and still, no pressure)
---------------------------------------------------------------------------------------
Each end IMU's mean specific force u_j (its own axes) is -R_m,j^T g_hat; T_j is the smallest
rotation taking u_j to -g_hat (gravity must lie along the base z axis: hanging or upright).
Each end gyro's mean is its initial bias; each wire's mean minus the segment's length is its
offset (and the centre of its play). Every mean is of the samples an outlier test keeps
(``robust_rest_mean``: modified z-score, Iglewicz and Hoaglin 1993): a spike in the rest period
would otherwise bias a tilt, a bias or an offset for good (arm2_circle cut to 20 s: a 3 m/s^2
spike of end IMU 1 turned its tilt by 0.18 deg, segment 0's Dy was off by 0.2 deg for the whole
run at a sigma of 0.06, 2-sigma coverage 0.54 and 0.75; without it 0.83 and 0.84). Until then
the filter only predicts (q stays at the model's rest pose). A set point that would bend the
arm during the calibration ends it early, with what it has: one whose bending part, the
component outside the chambers' common mode (the null vector n of each segment's allocation D,
D n = 0: eq 3.2-3.3 generalised, no torque), exceeds ``rest_pressure_pa`` in a chamber. A
common-mode pressure alone (a controller's floor that keeps the chambers filled,
``services.lqg.chain_control``'s ``floor_psi``) leaves the arm straight and the calibration
running: ended by it at the first set point, closed loop, it had 6 samples (arm2_circle: tilts,
wire offsets and biases off by their noise over 6, errors no state carries, bend RMSE 0.65 and
0.76 deg at a 2-sigma coverage of 0.15 and 0.10; with the whole 150 samples 0.07 and 0.09 deg,
0.91 and 0.92). The base IMU's row is checked but not fused: the chain's base is fixed and its
gravity is the robot file's.

Process model (eq 3.9 generalised, model.chain_dynamics)
--------------------------------------------------------
M q_ddot + C q_dot + G = Q(p) - K q - D q_dot, with p the set points through each chamber's
asymmetric lag (model.chamber_lag.PneumaticLag, advanced exactly between set points, outside
the state: the input is known). The model is linearised with ``chain_dynamics.linearise`` at
(x0, p0) (with ``dynamics`` for f(x0, p0): 6.5 to 12 ms together at N = 3 on the shared
2-core test machine, so 14 times in arm3_open's 63 s) and refreshed when q has moved by
``relinearise_rad`` since, or when ``relinearise_max_age_s`` has passed, never sooner than
``relinearise_min_age_s``; between refreshes the affine model

    z' = A_z z + B_z p + c_z,   z = (q, q_dot, q_w)

(A_z holds the lag of q_w too) is integrated exactly for a held p: one expm of the augmented
matrix [[A_z, B_z, c_z], [0, 0, 0]] dt per refresh (the zero-order hold of model.discretize
in block form; model.discretize's closed forms are the planar 2 x 2 case) gives
z+ = Phi z + Gamma p + gamma. Process noise: white angular acceleration of spectral density
``accel_psd_rad2_per_s3`` on every q_dot (model error: the arm differs from its file),
discretised as a constant-acceleration model per step.

Measurements (fused at their stamp)
-----------------------------------
Kinematics (``model.chain_kinematics``): each segment's rotation S_j = I + b [v]x + c [v]x^2,
v = (-Dy, Dx, 0), with its first and second partials in closed form; each end's gravity
direction and body rate follow along the arm by a recursion (``end_kinematics``). The IMUs'
model and Jacobians are evaluated anew at ``imu_relinearise_hz`` or once q has moved by
``imu_relinearise_rad``; in between its first-order expansion about that point is used (the
cost of the kinematics is what it saves).

* accelerometer j (the arm moves slowly: |f| - g and the linear acceleration are noise, in
  the adapted R): the unit specific force  f / |f| = -R_m,j^T R_j^T g_hat;
* gyro j: R_m,j^T w_j + b_j with w_j = vee(R_j^T R_j') = sum_k vee(R_j^T dR_j/dq_k) q_dot_k,
  linear in q_dot; its Jacobian in q uses the second partials (the gyro's scale error is
  left in the noise);
* wire i of segment j: its lagged length l = L_j + o_ji + d_w (cos a_i, sin a_i) . q_w,j
  (o_ji from the rest calibration, d_w ``wire_radial_distance_m``, a_i the chamber's angle)
  through the wire's play of width ``wire_backlash_m``: the output y moves only when l
  pushes past it, y <- clip(y, l - w/2, l + w/2), tracked from the estimate; a wire inside
  its dead band has a zero Jacobian (it says nothing of q_w). Modelling the play, not adding
  it to the noise, is what lets the wires fix the mounts' yaw: on arm3_open the yaws end at
  8.2, 9.6 and 10.3 deg without it (``wire_backlash_m = 0``; true 12), direction RMSE 1.83
  and 1.37 deg, tip 2.66 mm; with it 11.9, 12.1, 12.1 deg, 0.68 and 0.49 deg, 0.90 mm.
  The samples since the last wire update are averaged (``wire_fusion_hz``).

Time: a mean of samples stamped delta before the step's time on average is fused with
q - delta q_dot (q_w - delta q_w') in its measurement function, linear in the state. All
the channels due at a step are fused in one update.

Robustness
----------
Per channel (accelerometer j, gyro j, segment j's wires): Mahalanobis gating of its 3
innovations, given the channels fused before it in the same update, against chi2(3) at
``gate_probability`` (a count of rejections per channel;
``max_consecutive_rejections`` in a row and the next sample is fused anyway: a filter that
has lost a sensor for that long is more likely wrong than the sensor; a channel with no update
for ``take_back_after_s``, a sensor back from an outage or a stall, is fused ungated at its
first), and a noise variance
adapted from the accepted innovations (R = E[nu^2] - (H P H^T)_ii averaged over the channel's
rows, an exponentially weighted mean over ``noise_window_s``, clipped to the channel's
[min, max] sigma) as the planar fusion's covariance matching does for Q.

Output: ``ChainEstimate``: q, q_dot, q's covariance, and per segment the bend angle |q_j| and
the bending direction atan2(Dy, Dx) with first-order sigmas. The direction's sigma grows as
1 / bend and is meaningless at the straight pose: it is capped at pi.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import msgspec
import numpy as np
from scipy.linalg import expm
from scipy.linalg.lapack import dpotrf, dtrtrs
from scipy.stats import chi2

from model.chain_dynamics import dynamics, linearise
from model.chain_kinematics import end_kinematics
from model.chain_parameters import ChainParameters
from model.chamber_lag import PneumaticLag


class ChainFusionSettings(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Tuning of the chain EKF (defaults: the arm scenarios' sensors, sim/scenarios_arm.toml).

    Attributes
    ----------
    filter_rate_hz : float
        Filter steps per second: every step fuses the mean of each sensor's samples stamped
        within it (wires: at ``wire_fusion_hz``); an estimate between steps is the last
        step's, extrapolated by q_dot. 20 Hz: the arm's motions are far slower, and the
        cost per step is what sets the estimator's speed (``analysis.chain_eval`` measures
        it; on arm3_open 50 Hz gave bend RMSEs of 0.042, 0.087, 0.077 deg in 1.8 times the
        CPU time of 20 Hz's 0.063, 0.084, 0.081; 10 Hz 0.093, 0.132, 0.133 and no faster:
        the calls at the sensors' rates then cost as much as the steps).
    pressure_input : {"set_point", "chamber"}
        What ``offer_pressure`` gives: the regulators' set points, which the filter passes
        through each chamber's lag, or the chambers' measured pressures, held as they are.
    calibration_s : float
        Length of the rest calibration from the first sample [s]; from the IMUs' first, if
        they start more than a filter step after the other sensors (a process started late:
        the mount tilts and gyro biases need their samples), waiting at most
        ``imu_wait_s`` for it.
    imu_wait_s : float
        How long after calibration_s the rest calibration waits for a first IMU sample [s];
        then it ends without (the mounts untilted, the biases 0: counted in
        ``counters["calibration_without_imus"]``).
    rest_pressure_pa : float
        A set point whose bending part (outside the common mode) exceeds this in a chamber
        during the calibration ends it [Pa].
    wire_radial_distance_m, wire_lag_s, wire_backlash_m : float
        The draw wires' distance from the segment's axis, their first-order lag and the
        width of their play (dead band).
    wire_fusion_hz : float
        Wire updates per second (the samples in between averaged).
    accel_psd_rad2_per_s3 : float
        Spectral density of the unmodelled angular acceleration on every q_dot.
    gyro_bias_walk_rps_per_sqrt_s : float
        The gyro biases' random walk.
    yaw_walk_rad_per_sqrt_s : float
        The mounts' yaw random walk (a mount may creep; keeps psi's covariance alive).
    yaw_sigma_rad : float
        Prior sigma of every mount yaw (its prior is 0).
    initial_q_sigma_rad, initial_qd_sigma_rad_per_s, initial_bias_sigma_rps : float
        The state's sigma after the rest calibration.
    accel_sigma, gyro_sigma_rps, wire_sigma_m : (3,) tuple of float
        Each channel kind's (initial, min, max) noise sigma (accelerometer: of the unit
        specific force, dimensionless).
    noise_window_s : float
        Memory of the adapted noise.
    gate_probability : float
        Chi2(3) quantile of the gate.
    max_consecutive_rejections : int
        A channel rejected this many times in a row is fused anyway.
    take_back_after_s : float
        A channel with no update for this long [s] (its sensor silent, or its samples too
        late to fuse: a stalled network or host) is taken back ungated at its next update
        (counted in ``channel_counts``'s ``taken_back``): the estimate ran on the model and
        the others meanwhile, and its sigma knows the model's torque no better than it did,
        so the first innovations of a returning sensor are the drift, not the sensor's fault.
        0.5 s, above the wires' update period and the five steps after which an IMU sample
        is late.
    stuck_after_s : float
        Once calibrated, a device whose readings have repeated exactly for this long [s] is
        stuck: its repeats are left out from then on (0: from the first repeat).
    relinearise_rad, relinearise_min_age_s, relinearise_max_age_s : float
        When the process model is linearised again (see the module's docstring).
    imu_relinearise_hz, imu_relinearise_rad : float
        How often the IMUs' measurement model (kinematics and Jacobians) is evaluated anew,
        or once q has moved this far from where it was; in between its first-order
        expansion is used (its error is second order in the motion since: about 5e-4 of the
        unit specific force at 0.03 rad, a tenth of the accelerometer's noise).
    """

    filter_rate_hz: float = 20.0
    pressure_input: Literal["set_point", "chamber"] = "set_point"
    calibration_s: float = 1.5
    imu_wait_s: float = 10.0
    rest_pressure_pa: float = 100.0
    wire_radial_distance_m: float = 0.025
    wire_lag_s: float = 0.12
    wire_backlash_m: float = 0.0003
    wire_fusion_hz: float = 10.0
    accel_psd_rad2_per_s3: float = 0.05
    gyro_bias_walk_rps_per_sqrt_s: float = 1e-4
    yaw_walk_rad_per_sqrt_s: float = 1e-5
    yaw_sigma_rad: float = 0.5
    initial_q_sigma_rad: float = 0.003
    initial_qd_sigma_rad_per_s: float = 0.003
    initial_bias_sigma_rps: float = 3e-4
    accel_sigma: tuple[float, float, float] = (0.01, 0.004, 0.2)
    gyro_sigma_rps: tuple[float, float, float] = (0.003, 0.0015, 0.05)
    wire_sigma_m: tuple[float, float, float] = (0.0003, 0.0002, 0.005)
    noise_window_s: float = 3.0
    gate_probability: float = 0.9999
    max_consecutive_rejections: int = 50
    take_back_after_s: float = 0.5
    stuck_after_s: float = 0.1
    relinearise_rad: float = 0.2
    relinearise_min_age_s: float = 3.0
    relinearise_max_age_s: float = 6.0
    imu_relinearise_hz: float = 1.25
    imu_relinearise_rad: float = 0.03

    def __post_init__(self) -> None:
        positive = ("filter_rate_hz", "wire_radial_distance_m", "wire_lag_s", "wire_fusion_hz",
                    "accel_psd_rad2_per_s3", "yaw_sigma_rad", "initial_q_sigma_rad",
                    "initial_qd_sigma_rad_per_s", "initial_bias_sigma_rps", "noise_window_s",
                    "relinearise_rad", "relinearise_max_age_s", "imu_relinearise_hz",
                    "imu_relinearise_rad", "take_back_after_s")
        for name in positive:
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("calibration_s", "imu_wait_s", "rest_pressure_pa", "wire_backlash_m",
                     "stuck_after_s",
                     "gyro_bias_walk_rps_per_sqrt_s",
                     "yaw_walk_rad_per_sqrt_s", "relinearise_min_age_s"):
            value = getattr(self, name)
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        for name in ("accel_sigma", "gyro_sigma_rps", "wire_sigma_m"):
            initial, lo, hi = getattr(self, name)
            if not 0.0 < lo <= initial <= hi < math.inf:
                raise ValueError(f"{name} must be (initial, min, max) with 0 < min <= initial "
                                 f"<= max, got {getattr(self, name)!r}")
        if not 0.5 < self.gate_probability < 1.0:
            raise ValueError(f"gate_probability must be in (0.5, 1), got "
                             f"{self.gate_probability!r}")
        if self.max_consecutive_rejections < 1:
            raise ValueError("max_consecutive_rejections must be >= 1, got "
                             f"{self.max_consecutive_rejections!r}")


@dataclass(frozen=True, slots=True)
class ChainEstimate:
    """The chain's state at ``t_s``.

    The arrays other than q_rad, bend_rad and direction_rad are shared, read-only, by the
    estimates between two filter steps.

    Attributes
    ----------
    t_s : float
        The estimate's time [s].
    q_rad, qd_rad_per_s : (2N,) ndarray
        Bending components and their rates.
    q_cov : (2N, 2N) ndarray
        q's covariance [rad^2].
    bend_rad, bend_sigma_rad : (N,) ndarray
        Each segment's bend angle |q_j| and its sigma.
    direction_rad, direction_sigma_rad : (N,) ndarray
        Each segment's bending direction atan2(Dy, Dx) in (-pi, pi] and its sigma (capped at
        pi: meaningless at the straight pose).
    mount_yaw_rad : (N,) ndarray
        The end IMUs' estimated mount yaws psi_j.
    calibrated : bool
        The rest calibration is done (before it, q is the model's prediction alone).
    """

    t_s: float
    q_rad: np.ndarray
    qd_rad_per_s: np.ndarray
    q_cov: np.ndarray
    bend_rad: np.ndarray
    bend_sigma_rad: np.ndarray
    direction_rad: np.ndarray
    direction_sigma_rad: np.ndarray
    mount_yaw_rad: np.ndarray
    calibrated: bool


# ---- the end IMUs' mounts and measurement model (pure functions) ----------------------------


def rot_z(angle_rad: np.ndarray) -> np.ndarray:
    """R_z of every angle (N,): (N, 3, 3)."""
    a = np.asarray(angle_rad, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((*a.shape, 3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = c, -s, s, c
    out[..., 2, 2] = 1.0
    return out


def _rot_z_dot(angle_rad: np.ndarray) -> np.ndarray:
    """d R_z / d angle of every angle (N,): (N, 3, 3)."""
    a = np.asarray(angle_rad, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros((*a.shape, 3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1] = -s, -c, c, -s
    return out


def smallest_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation by the smallest angle taking the direction of ``a`` to that of ``b``."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    sin, cos = float(np.linalg.norm(axis)), float(a @ b)
    if sin < 1e-12:
        if cos > 0.0:
            return np.eye(3)
        raise ValueError("smallest_rotation: the vectors are opposite (a turn by pi)")
    k = axis / sin
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + sin * kx + (1.0 - cos) * (kx @ kx)


@dataclass(slots=True)
class ImuPrediction:
    """The end IMUs' predicted readings and their Jacobians at one state.

    h : (N, 6): unit specific force (3) then gyro (3) per end IMU;
    dh_dq, dh_dqd : (N, 6, 2N); dh_dyaw : (N, 6) (each IMU's own psi); the bias enters
    its gyro rows with the identity."""

    h: np.ndarray
    dh_dq: np.ndarray
    dh_dqd: np.ndarray
    dh_dyaw: np.ndarray


def predict_imus(q: np.ndarray, qd: np.ndarray, bias: np.ndarray, yaw: np.ndarray,
                 tilt: np.ndarray, g_hat: np.ndarray) -> ImuPrediction:
    """Every end IMU's (f/|f|, w) = (R_m^T gamma_j, R_m^T w_j + b_j), R_m = R_z(psi) T.

    Parameters
    ----------
    q, qd : (2N,) ndarray
    bias : (N, 3) ndarray
    yaw : (N,) ndarray
    tilt : (N, 3, 3) ndarray
        The calibrated T_j.
    g_hat : (3,) ndarray
        Gravity's direction in the base frame.
    """
    kin = end_kinematics(q, qd, g_hat)
    tilt_t = tilt.transpose(0, 2, 1)
    mt = tilt_t @ rot_z(yaw).transpose(0, 2, 1)                 # R_m^T, (N, 3, 3)
    mt_dot = tilt_t @ _rot_z_dot(yaw).transpose(0, 2, 1)
    n, k = kin.gravity.shape[0], q.size
    h = np.concatenate([np.einsum("jab,jb->ja", mt, kin.gravity),
                        np.einsum("jab,jb->ja", mt, kin.rate) + bias], axis=1)
    dh_dq = np.concatenate([mt @ kin.gravity_dq, mt @ kin.rate_dq], axis=1)
    dh_dqd = np.concatenate([np.zeros((n, 3, k)), mt @ kin.rate_dqd], axis=1)
    dh_dyaw = np.concatenate([np.einsum("jab,jb->ja", mt_dot, kin.gravity),
                              np.einsum("jab,jb->ja", mt_dot, kin.rate)], axis=1)
    return ImuPrediction(h, dh_dq, dh_dqd, dh_dyaw)


# ---- the filter ------------------------------------------------------------------------------


@dataclass(slots=True)
class _Channel:
    """One channel's adapted noise variance and its gate's counts."""

    variance: float
    lo: float
    hi: float
    rejected: int = 0
    fused: int = 0
    consecutive: int = 0
    taken_back: int = 0
    #: the filter time of the channel's last update (fused or rejected); -inf before it
    last_update_s: float = -math.inf


@dataclass(slots=True)
class _Calibration:
    """The rest period's samples, per sensor a list of (k, N, 3) readings and their (k, N)
    row masks, with each end IMU's and each segment's count of rows."""

    n: int
    accel: list = field(default_factory=list)
    gyro: list = field(default_factory=list)
    imu_ok: list = field(default_factory=list)
    wire: list = field(default_factory=list)
    wire_ok: list = field(default_factory=list)
    imu_count: np.ndarray = field(init=False)
    wire_count: np.ndarray = field(init=False)
    moved: bool = False

    def __post_init__(self) -> None:
        self.imu_count = np.zeros(self.n)
        self.wire_count = np.zeros(self.n)

    @staticmethod
    def rows(chunks: list, masks: list, j: int) -> np.ndarray:
        """Row j's samples (m, 3) of the chunks its masks keep."""
        return np.concatenate([c[m[:, j], j] for c, m in zip(chunks, masks, strict=True)])


#: the modified z-score above which a rest sample is an outlier (Iglewicz and Hoaglin, 1993)
REST_OUTLIER_Z = 3.5


def robust_rest_mean(samples: np.ndarray) -> tuple[np.ndarray, int]:
    """The mean of rest samples (m, 3) without their outliers, and how many were left out.

    A sample is an outlier if on any axis its modified z-score 0.6745 |x - median| / MAD
    exceeds ``REST_OUTLIER_Z`` (Iglewicz and Hoaglin's outlier test; MAD the median absolute
    deviation, robust to the outliers themselves). An IMU's spike (3 m/s^2 at 0.2 % of the
    samples in the arm scenarios) in a 150-sample rest mean turns the mount's tilt by about
    0.1 deg, an error no state carries and the covariance does not know of. With MAD = 0
    (identical samples) only samples off the median are left out; if every sample is, the
    median is the answer.

    Parameters
    ----------
    samples : (m, 3) array_like
        One sensor's rest samples (an accelerometer [m/s^2], a gyro [rad/s] or a segment's
        three wires [m]), m >= 1.

    Returns
    -------
    mean : (3,) ndarray
        The inliers' mean.
    left_out : int
        How many samples the test left out.
    """
    samples = np.asarray(samples, dtype=float)
    median = np.median(samples, axis=0)
    deviation = np.abs(samples - median)
    mad = np.median(deviation, axis=0)
    outlier = (0.6745 * deviation > REST_OUTLIER_Z * mad).any(axis=1)
    if outlier.all():
        return median, int(outlier.sum())
    return samples[~outlier].mean(axis=0), int(outlier.sum())


@dataclass(slots=True)
class _Model:
    """The affine process model between refreshes, discretised for one step."""

    q0: np.ndarray
    t0_s: float
    dt_s: float
    phi: np.ndarray
    gamma_u: np.ndarray
    gamma_c: np.ndarray
    augmented: np.ndarray = field(repr=False)


class ChainEstimator:
    """The chain EKF (the module's docstring has the model and the API).

    Parameters
    ----------
    params : ChainParameters
        The robot file's arm (not the truth).
    lags : tuple of PneumaticLag
        Each segment's chambers.
    settings : ChainFusionSettings

    Attributes
    ----------
    counters : dict
        ``dropped`` per sensor (malformed or out of order), ``partial``: samples with a row
        left out, ``late``: IMU samples more than five steps older than the filter (not
        fused), ``calibration_outliers``: rest samples the rest means left out, per
        quantity (``robust_rest_mean``). Per channel the gate's counts:
        ``channel_counts()``; the adapted noise: ``channel_sigmas()``.
    linearisations : int
        How often the process model was linearised.
    """

    def __init__(self, params: ChainParameters, lags: tuple[PneumaticLag, ...],
                 settings: ChainFusionSettings | None = None) -> None:
        self.params = params
        self.settings = settings = settings or ChainFusionSettings()
        n = self.n = params.n_segments
        if len(lags) != n:
            raise ValueError(f"lags: expected one PneumaticLag per segment ({n}), got "
                             f"{len(lags)}")
        self.lags = tuple(lags)
        g = np.asarray(params.gravity_mps2, dtype=float)
        if np.linalg.norm(g[:2]) > 1e-9 * np.linalg.norm(g) or g[2] == 0.0:
            raise ValueError("params.gravity_mps2: the chain fusion needs gravity along the "
                             f"base z axis (the unbent arm's), got {params.gravity_mps2!r}")
        self.g_hat = g / np.linalg.norm(g)
        self.period_s = 1.0 / settings.filter_rate_hz
        # state layout
        self.iq, self.iqd, self.iw = slice(0, 2 * n), slice(2 * n, 4 * n), slice(4 * n, 6 * n)
        self.ib, self.iy = slice(6 * n, 9 * n), slice(9 * n, 10 * n)
        self.dim = 10 * n
        self.x = np.zeros(self.dim)
        self.p_cov = np.zeros((self.dim, self.dim))
        self._init_covariance(calibrated=False)
        # wires: z = L + o + C q_w per segment, C (3, 2) = d_w (cos a_i, sin a_i)
        self.wire_geometry = np.array([
            settings.wire_radial_distance_m * np.stack(
                [np.cos(s.chamber_angles_rad), np.sin(s.chamber_angles_rad)], axis=1)
            for s in params.segments])
        self.wire_rest_m = np.array([[s.length_m] * 3 for s in params.segments])
        self.tilt = np.repeat(np.eye(3)[None], n, axis=0)
        # each segment's projector onto its chambers' bending part: D^+ D, D (2, 3) the
        # allocation's directions (eq 3.2-3.3), I - D^+ D along the common mode (no torque)
        self._bending_part = np.array([np.linalg.pinv(d) @ d for d in (
            np.array(s.chamber_directions()) for s in params.segments)])       # (N, 3, 3)
        # the input: set points, and the chambers' pressures through their lags
        self._command = np.zeros((n, 3))
        self._pressure = np.zeros((n, 3))
        self._pressures: deque = deque()
        self._imus: deque = deque()
        self._wires: deque = deque()
        self._last_stamp = {"pressure": -math.inf, "imu": -math.inf, "wire": -math.inf}
        self._imu_sum = np.zeros((n, 6))
        self._imu_stamp_sum = np.zeros(n)
        self._imu_count = np.zeros(n)
        self._wire_sum = np.zeros((n, 3))
        self._wire_stamp_sum = np.zeros(n)
        self._wire_count = np.zeros(n, dtype=int)
        self._wire_due_s = -math.inf
        self.t_s: float | None = None
        self.calibrated = False
        self._calibration_end_s = math.inf
        self._first_imu_s: float | None = None  # the first IMU sample's stamp
        self._cal = _Calibration(n)
        self._model: _Model | None = None
        self._imu_model: tuple | None = None
        self._play = self.wire_rest_m.copy()
        self._sigmas: tuple | None = None
        self._steps = 0
        self._lag_cache: tuple | None = None
        self._lag_input = settings.pressure_input == "set_point"
        self._q_cache: tuple | None = None
        self.linearisations = 0
        self._gate = float(chi2.ppf(settings.gate_probability, 3))
        self.channels = {
            kind: [_Channel(sig[0] ** 2, sig[1] ** 2, sig[2] ** 2) for _ in range(n)]
            for kind, sig in (("accel", settings.accel_sigma),
                              ("gyro", settings.gyro_sigma_rps),
                              ("wire", settings.wire_sigma_m))}
        self.counters: dict = {"dropped": {"pressure": 0, "imu": 0, "wire": 0},
                               "partial": {"imu": 0, "wire": 0}, "late": 0,
                               "repeated": {"imu": 0, "wire": 0},
                               "calibration_outliers": {"accel": 0, "gyro": 0, "wire": 0},
                               "calibration_without_imus": 0}
        self._all_rows = np.ones(n, dtype=bool)
        #: each end IMU's (accel, gyro) and each segment's wires as last changed (NaN: none
        #: yet), and the stamp [s] they have repeated since
        self._last_imu = np.full((n, 6), np.nan)
        self._last_wire = np.full((n, 3), np.nan)
        self._imu_since = np.zeros(n)
        self._wire_since = np.zeros(n)

    # ---- offering samples --------------------------------------------------------------

    def _accept(self, sensor: str, t_s: float, arrays: tuple[object, ...],
                shape: tuple[int, int]) -> tuple[float, list[np.ndarray]] | None:
        """(stamp, the arrays as float arrays of ``shape``), or None (counted) if malformed:
        not numbers, another shape, a stamp not finite or older than the sensor's last."""
        try:
            t = float(t_s)
            out = [np.array(a, dtype=float) for a in arrays]
        except (TypeError, ValueError):
            self.counters["dropped"][sensor] += 1
            return None
        if not (math.isfinite(t) and t >= self._last_stamp[sensor]) or any(
                o.shape != shape for o in out):
            self.counters["dropped"][sensor] += 1
            return None
        self._last_stamp[sensor] = t
        return t, out

    def offer_pressure(self, t_s: float, p_pa: np.ndarray) -> None:
        """The chambers' set points (N, 3) [Pa] from t_s on (or their measured pressures:
        ``pressure_input``)."""
        got = self._accept("pressure", t_s, (p_pa,), (self.n, 3))
        if got is None:
            return
        if not np.isfinite(got[1][0]).all():
            self.counters["dropped"]["pressure"] += 1
            return
        self._pressures.append((got[0], got[1][0]))

    def offer_imu(self, t_s: float, accel_mps2: np.ndarray, gyro_rps: np.ndarray) -> None:
        """Every IMU's sample (N + 1, 3) each, row 0 the base; an end IMU's row that is not
        finite is left out (so is a zero specific force), the others fused."""
        got = self._accept("imu", t_s, (accel_mps2, gyro_rps), (self.n + 1, 3))
        if got is None:
            return
        t, (accel, gyro) = got
        if self._first_imu_s is None:
            self._first_imu_s = t
        ok = self._all_rows
        if not (np.isfinite(accel).all() and np.isfinite(gyro).all()):
            ok = np.isfinite(accel[1:]).all(axis=1) & np.isfinite(gyro[1:]).all(axis=1)
            self.counters["partial"]["imu"] += 1
            if not ok.any():
                self.counters["dropped"]["imu"] += 1
                return
            accel, gyro = np.nan_to_num(accel), np.nan_to_num(gyro)
        rows = np.concatenate([accel[1:], gyro[1:]], axis=1)
        ok = self._fresh(t, rows, self._last_imu, self._imu_since, ok, "imu")
        if ok is None:
            return
        self._imus.append((t, accel[1:], gyro[1:], ok))

    def offer_wire(self, t_s: float, lengths_m: np.ndarray) -> None:
        """Every wire's length (N, 3) [m]; a segment with a non-finite wire is left out."""
        got = self._accept("wire", t_s, (lengths_m,), (self.n, 3))
        if got is None:
            return
        t, (lengths,) = got
        ok = self._all_rows
        if not np.isfinite(lengths).all():
            ok = np.isfinite(lengths).all(axis=1)
            self.counters["partial"]["wire"] += 1
            if not ok.any():
                self.counters["dropped"]["wire"] += 1
                return
            lengths = np.nan_to_num(lengths)
        ok = self._fresh(t, lengths, self._last_wire, self._wire_since, ok, "wire")
        if ok is None:
            return
        self._wires.append((t, lengths, ok))

    def _fresh(self, t_s: float, rows: np.ndarray, last: np.ndarray, since: np.ndarray,
               ok: np.ndarray, sensor: str) -> np.ndarray | None:
        """``ok`` (N,) without the rows (N, k) of stuck devices: once calibrated, rows that
        repeat ``last`` (N, k) exactly and have since ``since`` (N,) [s], the stamp of their
        run's first sample, for ``stuck_after_s`` or more (counted in
        ``counters["repeated"]``). ``last`` and ``since`` updated; None (the sample dropped,
        counted) when no row is left."""
        same = (rows == last).all(axis=1)
        if ok is self._all_rows and not same.any():   # the common case, made cheap
            last[:] = rows
            since[:] = t_s
            return ok
        same &= ok
        changed = ok & ~same
        last[changed] = rows[changed]
        since[changed] = t_s
        stuck = same & (t_s - since >= self.settings.stuck_after_s - 1e-9)
        if not (self.calibrated and stuck.any()):
            return ok
        self.counters["repeated"][sensor] += int(stuck.sum())
        ok = ok & ~stuck
        return ok if ok.any() else None

    # ---- the estimate ------------------------------------------------------------------

    def estimate(self, t_s: float) -> ChainEstimate:
        """Advance to t_s (fusing every sample stamped up to the last whole step) and return
        the estimate at t_s."""
        t_s = float(t_s)
        if self.t_s is None:
            first = [queue[0][0] for queue in (self._imus, self._wires, self._pressures)
                     if queue]
            self.t_s = min([t_s, *first])
            self._calibration_end_s = self.t_s + self.settings.calibration_s
            if self.settings.calibration_s == 0.0:
                self._finish_calibration()
        while self.t_s + self.period_s <= t_s + 1e-9:
            self._step(self.t_s + self.period_s)
        return self._output(t_s)

    def _output(self, t_s: float) -> ChainEstimate:
        """The last step's estimate, its q extrapolated to t_s by q_dot (q_dot, the
        covariance, the sigmas and the yaws are the step's, computed once per step and
        shared, read-only, by its estimates)."""
        if self._sigmas is None or self._sigmas[0] != self.t_s:
            shared = (*self._bend_sigmas(), self.x[self.iqd].copy(), self.x[self.iy].copy())
            for array in shared:
                array.flags.writeable = False
            self._sigmas = (self.t_s, *shared)
        _, cov, bend_sigma, direction_sigma, qd, yaw = self._sigmas
        q = self.x[self.iq] + (t_s - self.t_s) * qd
        pairs = q.reshape(-1, 2)
        return ChainEstimate(
            t_s=t_s, q_rad=q, qd_rad_per_s=qd, q_cov=cov,
            bend_rad=np.hypot(pairs[:, 0], pairs[:, 1]), bend_sigma_rad=bend_sigma,
            direction_rad=np.arctan2(pairs[:, 1], pairs[:, 0]),
            direction_sigma_rad=direction_sigma, mount_yaw_rad=yaw, calibrated=self.calibrated)

    def _bend_sigmas(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q's covariance, each bend's sigma, each direction's sigma) at the filter's time."""
        q = self.x[self.iq]
        cov = self.p_cov[self.iq, self.iq].copy()
        n = self.n
        bend_sigma, direction_sigma = np.empty(n), np.empty(n)
        for j, (dx, dy) in enumerate(q.reshape(-1, 2).tolist()):
            (sxx, sxy), (_, syy) = cov[2 * j:2 * j + 2, 2 * j:2 * j + 2].tolist()
            r = math.hypot(dx, dy)
            if r > 1e-12:
                # first order: the bend's variance along q_j's direction u, the direction's
                # across it over the bend squared
                ux, uy = dx / r, dy / r
                along = ux * ux * sxx + 2.0 * ux * uy * sxy + uy * uy * syy
                across = uy * uy * sxx - 2.0 * ux * uy * sxy + ux * ux * syy
                bend_sigma[j] = math.sqrt(max(along, 0.0))
                direction_sigma[j] = min(math.sqrt(max(across, 0.0)) / r, math.pi)
            else:  # the straight pose: the largest sigma (any direction) and pi
                mean, half = 0.5 * (sxx + syy), math.hypot(0.5 * (sxx - syy), sxy)
                bend_sigma[j] = math.sqrt(max(mean + half, 0.0))
                direction_sigma[j] = math.pi
        return cov, bend_sigma, direction_sigma

    # ---- one step ----------------------------------------------------------------------

    def _step(self, t_next: float) -> None:
        self._advance_input(t_next)
        self._predict(t_next)
        imus = []
        while self._imus and self._imus[0][0] <= t_next + 1e-9:
            imus.append(self._imus.popleft())
        if imus:
            self._collect_imus(imus)
        wires = []
        while self._wires and self._wires[0][0] <= t_next + 1e-9:
            wires.append(self._wires.popleft())
        if wires:
            self._collect_wires(wires)
        # one update of every channel due: the IMUs' every step, the wires' at wire_fusion_hz
        parts = []
        if self.calibrated and self._imu_count.any():
            parts.append(self._imu_rows(t_next))
        if self.calibrated and self._wire_count.any() and t_next >= self._wire_due_s - 1e-9:
            parts.append(self._wire_rows(t_next))
        if len(parts) == 1:
            self._update(*parts[0])
        elif parts:
            self._update(np.concatenate([parts[0][0], parts[1][0]]),
                         np.concatenate([parts[0][1], parts[1][1]]), parts[0][2] + parts[1][2])
        if not self.calibrated and (t_next >= self._calibration_due_s() - 1e-9
                                    or self._cal.moved):
            self._finish_calibration()

    def _calibration_due_s(self) -> float:
        """When the rest calibration ends: calibration_s after the first sample, or after the
        IMUs' first if they came more than a step later (up to imu_wait_s more)."""
        s = self.settings
        if self._first_imu_s is None:
            return self._calibration_end_s + s.imu_wait_s
        if self._first_imu_s > self._calibration_end_s - s.calibration_s + self.period_s:
            return min(self._first_imu_s + s.calibration_s,
                       self._calibration_end_s + s.imu_wait_s)
        return self._calibration_end_s

    def _advance_input(self, t_next: float) -> None:
        """The chambers' pressures to t_next through their lags, the set points switching at
        their stamps; the mean over the step is the model's input."""
        t = self.t_s
        start = self._pressure
        pressure, command = start.reshape(-1).tolist(), self._command.reshape(-1).tolist()
        while True:
            switch = self._pressures[0][0] if self._pressures else math.inf
            until = min(max(switch, t), t_next)
            if until > t:
                pressure = (self._lagged(pressure, command, until - t) if self._lag_input
                            else command)
                t = until
            if switch <= t_next + 1e-12:
                self._command = self._pressures.popleft()[1]
                command = self._command.reshape(-1).tolist()
                if not self.calibrated and self._bends(self._command):
                    self._cal.moved = True
                continue
            break
        self._pressure = np.array(pressure).reshape(self.n, 3)
        self._input = 0.5 * (start + self._pressure)

    def _bends(self, p_pa: np.ndarray) -> bool:
        """Whether pressures (N, 3) would bend the arm: a chamber's share of their part
        outside the common mode above ``rest_pressure_pa``."""
        bending = np.einsum("jab,jb->ja", self._bending_part, p_pa)
        return bool(np.max(np.abs(bending)) > self.settings.rest_pressure_pa)

    def _lagged(self, pressure: list[float], command: list[float], dt_s: float) -> list[float]:
        """PneumaticLag.advance of every chamber (3 per segment, flattened) at once: the same
        exact first-order step (tests hold the two equal) in plain floats, the cheapest
        form for nine chambers."""
        cache = self._lag_cache
        if cache is None or cache[0] != dt_s:
            up = [math.exp(-dt_s / lag.inflate_tau_s) for lag in self.lags for _ in range(3)]
            down = [math.exp(-dt_s / lag.deflate_tau_s) for lag in self.lags for _ in range(3)]
            cache = self._lag_cache = (dt_s, up, down)
        _, up, down = cache
        return [c + (p - c) * (u if c > p else d)
                for p, c, u, d in zip(pressure, command, up, down, strict=True)]

    def _predict(self, t_next: float) -> None:
        """x and P to t_next by the affine model (linearised again when due)."""
        dt = t_next - self.t_s
        model = self._model
        q = self.x[self.iq]
        if (model is None or abs(model.dt_s - dt) > 1e-9 or (
                t_next - model.t0_s >= self.settings.relinearise_min_age_s and (
                    t_next - model.t0_s >= self.settings.relinearise_max_age_s
                    or np.max(np.abs(q - model.q0)) > self.settings.relinearise_rad))):
            if model is not None and abs(model.dt_s - dt) > 1e-9 and (
                    t_next - model.t0_s < self.settings.relinearise_max_age_s):
                model = self._rediscretise(model, dt)
            else:
                model = self._linearise(dt, t_next)
            self._model = model
        z = self.x[:6 * self.n]
        u = self._input.reshape(-1)
        self.x[:6 * self.n] = model.phi @ z + model.gamma_u @ u + model.gamma_c
        m = 6 * self.n
        p = self.p_cov
        p[:m] = model.phi @ p[:m]
        p[:, :m] = p[:, :m] @ model.phi.T
        p += self._process_noise(dt)
        self._steps += 1
        if self._steps % 100 == 0:  # the updates' P -= a^T a keeps P symmetric to rounding
            self.p_cov = 0.5 * (p + p.T)
        self.t_s = t_next

    def _linearise(self, dt: float, t_s: float) -> _Model:
        """A_z, B_z, c_z at the current state and input, discretised for dt."""
        n, s = self.n, self.settings
        q, qd = self.x[self.iq].copy(), self.x[self.iqd].copy()
        u = self._input
        a, b = linearise(q, qd, u, self.params)
        qdd = dynamics(q, qd, u, self.params)
        self.linearisations += 1
        k = 2 * n
        m = 6 * n
        aug = np.zeros((m + 3 * n + 1, m + 3 * n + 1))
        aug[:2 * k, :2 * k] = a
        aug[2 * k:m, :k] = np.eye(k) / s.wire_lag_s           # q_w' = (q - q_w) / tau_w
        aug[2 * k:m, 2 * k:m] = -np.eye(k) / s.wire_lag_s
        aug[:2 * k, m:m + 3 * n] = b
        # c_z: f(x0, u0) - A x0 - B u0 (only the q_dot rows: q' = q_dot exactly)
        aug[k:2 * k, -1] = qdd - a[k:, :k] @ q - a[k:, k:] @ qd - b[k:] @ u.reshape(-1)
        return self._rediscretise(_Model(q, t_s, 0.0, np.eye(m), np.zeros((m, 3 * n)),
                                         np.zeros(m), aug), dt)

    def _rediscretise(self, model: _Model, dt: float) -> _Model:
        m = 6 * self.n
        e = expm(model.augmented * dt)
        return _Model(model.q0, model.t0_s, dt, e[:m, :m].copy(), e[:m, m:-1].copy(),
                      e[:m, -1].copy(), model.augmented)

    def _process_noise(self, dt: float) -> np.ndarray:
        """Q for a step of dt (cached: the steps are equal)."""
        cache = self._q_cache
        if cache is not None and abs(cache[0] - dt) < 1e-12:
            return cache[1]
        s, n = self.settings, self.n
        q = np.zeros((self.dim, self.dim))
        qc = s.accel_psd_rad2_per_s3
        k = 2 * n
        idx = np.arange(k)
        q[idx, idx] = qc * dt ** 3 / 3.0
        q[idx, k + idx] = q[k + idx, idx] = qc * dt ** 2 / 2.0
        q[k + idx, k + idx] = qc * dt
        ib = np.arange(6 * n, 9 * n)
        q[ib, ib] = s.gyro_bias_walk_rps_per_sqrt_s ** 2 * dt
        iy = np.arange(9 * n, 10 * n)
        q[iy, iy] = s.yaw_walk_rad_per_sqrt_s ** 2 * dt
        self._q_cache = (dt, q)
        return q

    # ---- calibration -------------------------------------------------------------------

    def _init_covariance(self, calibrated: bool) -> None:
        s = self.settings
        diag = np.empty(self.dim)
        diag[self.iq] = diag[self.iw] = s.initial_q_sigma_rad ** 2
        diag[self.iqd] = s.initial_qd_sigma_rad_per_s ** 2
        diag[self.ib] = s.initial_bias_sigma_rps ** 2 if calibrated else 0.01 ** 2
        diag[self.iy] = s.yaw_sigma_rad ** 2
        self.p_cov = np.diag(diag)

    def _finish_calibration(self) -> None:
        """Mount tilts, gyro biases and wire offsets from the rest means; q pinned at rest."""
        cal = self._cal
        x = np.zeros(self.dim)
        x[self.iq] = self.x[self.iq]
        x[self.iw] = self.x[self.iw]
        bias = np.zeros((self.n, 3))
        outliers = self.counters["calibration_outliers"]
        for j in range(self.n):
            if cal.imu_count[j] > 0:
                mean, left_out = robust_rest_mean(cal.rows(cal.accel, cal.imu_ok, j))
                outliers["accel"] += left_out
                if np.linalg.norm(mean) > 0.0 and mean @ -self.g_hat > -0.99 * np.linalg.norm(
                        mean):
                    self.tilt[j] = smallest_rotation(mean, -self.g_hat)
                bias[j], left_out = robust_rest_mean(cal.rows(cal.gyro, cal.imu_ok, j))
                outliers["gyro"] += left_out
            if cal.wire_count[j] > 0:
                self.wire_rest_m[j], left_out = robust_rest_mean(
                    cal.rows(cal.wire, cal.wire_ok, j))
                outliers["wire"] += left_out
        self._play = self.wire_rest_m.copy()  # at rest the play is centred
        if not cal.imu_count.any():
            self.counters["calibration_without_imus"] += 1
        x[self.ib] = bias.reshape(-1)
        self.x = x
        self._init_covariance(calibrated=True)
        self.calibrated = True

    # ---- measurement updates -----------------------------------------------------------

    def _update(self, rows_h: np.ndarray, innovation: np.ndarray,
                channels: list[tuple[_Channel, float]]) -> None:
        """Fuse the channels (3 rows each, in order; each a (channel, count): its noise is a
        mean of count samples), gating each and adapting its noise variance.

        The gate of channel c is the Mahalanobis distance of its innovation given the
        channels before it (the whitened innovation L^-1 nu of S = L L^T, summed over c's
        rows: chi2(3) under the model); a rejected channel is taken out and the rest
        whitened again."""
        p = self.p_cov
        ph = p @ rows_h.T
        hph = rows_h @ ph
        m = len(channels)
        variance = np.array([ch.variance / count for ch, count in channels])
        # covariance matching: E[nu nu^T] = H P H^T + R / count, per channel
        samples = ((innovation * innovation - np.diag(hph)).reshape(m, 3).sum(axis=1) / 3.0
                   * np.array([count for _, count in channels]))
        accept = np.ones(m, dtype=bool)
        limit = self.settings.max_consecutive_rejections
        # a channel back after an outage is not gated (take_back_after_s)
        returning = np.array([self.t_s - ch.last_update_s > self.settings.take_back_after_s
                              and ch.last_update_s > -math.inf for ch, _ in channels])
        for ch, _ in channels:
            ch.last_update_s = self.t_s
        while True:
            rows = np.repeat(accept, 3)
            s_mat = hph[np.ix_(rows, rows)] if not accept.all() else hph.copy()
            s_mat.flat[::s_mat.shape[0] + 1] += np.repeat(variance[accept], 3)
            # S = L L^T and L^-1 (H P, nu): the gain's factor and the whitened innovation
            # (LAPACK's potrf and trtrs directly: numpy's wrappers cost more than the work)
            chol, info = dpotrf(s_mat, lower=1, clean=1)
            if info != 0:
                raise np.linalg.LinAlgError(f"innovation covariance not positive ({info})")
            white, info = dtrtrs(chol, np.concatenate(
                [ph[:, rows].T, innovation[rows, None]], axis=1), lower=1)
            d2 = (white[:, -1] ** 2).reshape(-1, 3).sum(axis=1)
            gated = np.where(returning[accept], -math.inf, d2)
            worst = int(np.argmax(gated))
            index = np.flatnonzero(accept)[worst]
            ch = channels[index][0]
            if gated[worst] <= self._gate or ch.consecutive >= limit:
                break
            ch.rejected += 1
            ch.consecutive += 1
            accept[index] = False
            if not accept.any():
                return
        w = min(self.period_s / self.settings.noise_window_s, 1.0)
        for (ch, _), ok, sample, back in zip(channels, accept, samples, returning,
                                             strict=True):
            if ok:
                ch.consecutive = 0
                ch.fused += 1
                ch.taken_back += int(back)
                ch.variance = min(max(ch.variance + w * (sample - ch.variance), ch.lo), ch.hi)
        a = white[:, :-1]
        # x += P H^T S^-1 nu = a^T (L^-1 nu); P -= P H^T S^-1 H P = a^T a
        self.x += a.T @ white[:, -1]
        p -= a.T @ a

    def _imu_linearisation(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x0, h0 (6N,), H0 (6N, dim)): the end IMUs' model at x0, refreshed at
        ``imu_relinearise_hz`` or when q has moved by ``imu_relinearise_rad``."""
        n, x, s = self.n, self.x, self.settings
        cached = self._imu_model
        if cached is not None and (
                self.t_s - cached[3] < 1.0 / s.imu_relinearise_hz - 1e-9
                and np.max(np.abs(x[self.iq] - cached[0][self.iq])) < s.imu_relinearise_rad):
            return cached[:3]
        pred = predict_imus(x[self.iq], x[self.iqd], x[self.ib].reshape(n, 3), x[self.iy],
                            self.tilt, self.g_hat)
        h_rows = np.zeros((n, 6, self.dim))
        h_rows[:, :, self.iq] = pred.dh_dq
        h_rows[:, :, self.iqd] = pred.dh_dqd
        for j in range(n):
            h_rows[j, 3:, 6 * n + 3 * j:6 * n + 3 * j + 3] = np.eye(3)
            h_rows[j, :, 9 * n + j] = pred.dh_dyaw[j]
        self._imu_model = (x.copy(), pred.h.reshape(-1), h_rows.reshape(6 * n, self.dim),
                           self.t_s)
        return self._imu_model[:3]

    def _collect_imus(self, samples: list) -> None:
        """A step's IMU samples: kept for the rest calibration, or as unit specific forces
        and rates for the step's mean (per IMU, rows left out weighing 0)."""
        stamps = np.array([sample[0] for sample in samples])
        accel = np.array([sample[1] for sample in samples])          # (k, N, 3)
        gyro = np.array([sample[2] for sample in samples])
        norm = np.linalg.norm(accel, axis=2)
        weight = np.array([sample[3] for sample in samples]) & (norm > 0.0)   # (k, N)
        if not self.calibrated:
            cal = self._cal
            cal.accel.append(accel)
            cal.gyro.append(gyro)
            cal.imu_ok.append(weight)
            cal.imu_count += weight.sum(axis=0)
            return
        late = stamps < self.t_s - 5.0 * self.period_s
        if late.any():
            self.counters["late"] += int(late.sum())
            weight &= ~late[:, None]
        w = weight.astype(float)
        self._imu_sum[:, :3] += np.einsum("kn,kna->na", w / np.where(norm > 0.0, norm, 1.0),
                                          accel)
        self._imu_sum[:, 3:] += np.einsum("kn,kna->na", w, gyro)
        self._imu_stamp_sum += stamps @ w
        self._imu_count += w.sum(axis=0)

    def _imu_rows(self, t_now: float) -> tuple[np.ndarray, np.ndarray, list]:
        """Per end IMU the mean of its samples since the last update (unit specific force and
        rate), at their mean stamp delta before now: the model's first-order expansion about
        its last linearisation, at q - delta q_dot."""
        count = self._imu_count.copy()
        have = count > 0
        safe = np.where(have, count, 1.0)
        mean = self._imu_sum / safe[:, None]
        delta = np.repeat(t_now - self._imu_stamp_sum / safe, 6)          # (6N,)
        self._imu_sum[:] = 0.0
        self._imu_stamp_sum[:] = 0.0
        self._imu_count[:] = 0.0
        x0, h0, h_rows = self._imu_linearisation()
        h_q = h_rows[:, self.iq]
        h_rows = h_rows.copy()
        h_rows[:, self.iqd] -= delta[:, None] * h_q
        # h_rows moves q by -delta q_dot for the state's deviation from x0; x0's own q_dot
        # moves it too
        predicted = h0 + h_rows @ (self.x - x0) - delta * (h_q @ x0[self.iqd])
        innovation = mean.reshape(-1) - predicted
        if not have.all():
            keep = np.repeat(have, 6)
            h_rows, innovation = h_rows[keep], innovation[keep]
        channels = [(self.channels[kind][j], float(count[j])) for j in np.flatnonzero(have)
                    for kind in ("accel", "gyro")]
        return h_rows, innovation, channels

    def _collect_wires(self, samples: list) -> None:
        """A step's wire samples: kept for the rest calibration, or summed for the next
        update."""
        stamps = np.array([sample[0] for sample in samples])
        lengths = np.array([sample[1] for sample in samples])        # (k, N, 3)
        ok = np.array([sample[2] for sample in samples])              # (k, N)
        if not self.calibrated:
            self._cal.wire.append(lengths)
            self._cal.wire_ok.append(ok)
            self._cal.wire_count += ok.sum(axis=0)
            return
        w = ok.astype(float)
        total = np.einsum("kn,kna->na", w, lengths)
        self._wire_sum += total
        self._wire_stamp_sum += stamps @ w
        self._wire_count += w.sum(axis=0).astype(int)

    def _wire_rows(self, t_now: float) -> tuple[np.ndarray, np.ndarray, list]:
        """Per segment the mean of its wire samples since the last update, at their mean
        stamp, through the wires' play."""
        n = self.n
        have = self._wire_count > 0
        count = np.where(have, self._wire_count, 1).astype(float)
        mean = self._wire_sum / count[:, None]
        # q_w at the mean stamp, delta before now: q_w - delta (q - q_w) / tau
        back = (t_now - self._wire_stamp_sum / count) / self.settings.wire_lag_s     # (N,)
        qw = self.x[self.iw].reshape(n, 2)
        q = self.x[self.iq].reshape(n, 2)
        c = self.wire_geometry                                                  # (N, 3, 2)
        lagged = self.wire_rest_m + np.einsum("jia,ja->ji", c, qw - back[:, None] * (q - qw))
        # the play: the output moves only when the lagged length pushes past it, and then
        # with it (a wire inside its dead band says nothing of q_w)
        half_play = 0.5 * self.settings.wire_backlash_m
        play = np.clip(self._play, lagged - half_play, lagged + half_play)
        engaged = np.abs(play - lagged) >= half_play * (1.0 - 1e-9)
        self._play = np.where(have[:, None], play, self._play)
        gain = engaged[:, :, None] * c                                          # (N, 3, 2)
        h_rows = np.zeros((n, 3, self.dim))
        segments = np.arange(n)
        for a in range(2):  # column 2j + a of q and of q_w, for every segment j at once
            h_rows[segments, :, 4 * n + 2 * segments + a] = (1.0 + back[:, None]) * gain[:, :, a]
            h_rows[segments, :, 2 * segments + a] = -back[:, None] * gain[:, :, a]
        channels = [(self.channels["wire"][j], float(count[j])) for j in np.flatnonzero(have)]
        innovation = (mean - play).reshape(-1)
        self._wire_sum[:] = 0.0
        self._wire_stamp_sum[:] = 0.0
        self._wire_count[:] = 0
        self._wire_due_s = t_now + 1.0 / self.settings.wire_fusion_hz
        h_rows = h_rows.reshape(3 * n, self.dim)
        if not have.all():
            rows = np.repeat(have, 3)
            return h_rows[rows], innovation[rows], channels
        return h_rows, innovation, channels

    # ---- diagnostics -------------------------------------------------------------------

    def channel_counts(self) -> dict[str, dict[str, list[int]]]:
        """Per channel kind, per segment: samples fused and rejected by the gate, and how
        often it was taken back after an outage (``take_back_after_s``)."""
        return {kind: {"fused": [c.fused for c in chans], "rejected": [c.rejected for c in chans],
                       "taken_back": [c.taken_back for c in chans]}
                for kind, chans in self.channels.items()}

    def channel_sigmas(self) -> dict[str, list[float]]:
        """Per channel kind, per segment: the adapted noise sigma."""
        return {kind: [math.sqrt(c.variance) for c in chans]
                for kind, chans in self.channels.items()}
