"""The estimators of thesis 3.4-3.5 and appendix C, one interface in the filterpy manner.

State x = (q [rad], q_dot [rad/s]); input u = the measured chamber pressures (p1, p2, p3) [Pa].
Every estimator has ``predict(u_pa, dt_s, rows)`` and ``update(rows)``, the state ``x`` (2,) and
covariance ``P`` (2, 2), the process noise ``Q`` (2, 2) of the last step, and keeps
``x_prior``/``P_prior`` (after predict) and ``x_post``/``P_post`` (after update). ``x`` and
``P`` are replaced by new lists at every step, never changed in place, so the kept priors and
posteriors need no copies.

Measurements are scalar rows z = H x + v with H = e_i: angle rows (accelerometer, integrated
gyro, wire: H = [1 0]) or rate rows (the gyro as a rate: H = [0 1]). Rows are fused one at a
time (exact for a diagonal R) in Joseph form, which "works for non-optimal K" and keeps P
symmetric positive definite; each row is gated on its normalised innovation squared (NIS).

* ``KinematicKF``: the thesis's baseline; a constant-velocity model, no dynamics, no input.
* ``EKF``: eq 3.16-3.22 with the PCC model; the prediction is the local-linearisation step of
  model.discretize (stable at any dt), F = exp(A dt) in place of eq 3.11-3.15's Euler Jacobian.
* ``REKF``: eq 3.23-3.27 with 3.20-3.22 (Einicke and White 1999), B_t and D_t configurable,
  and its robust term: the uncertainty of the model's own parameters K, D and alpha carried in
  the Riccati equation (``REKF`` says how). With D_t = 0, B_t = I and no parameter uncertainty
  it is the EKF exactly.
* ``GyroDrivenKF`` ("kinematic"): for robots or rigs without a dynamic model, wires or
  pressures. State (theta, b): the relative gyro rate drives the prediction,
  theta' = omega_gyro - b, the accelerometer angle corrects it, b is the gyro's bias; its
  output is (theta, omega_gyro - b) like every other estimator's.
* ``UKF``: appendix C with Julier's sigma points, W0 = kappa / (n + kappa) = 0.4 (kappa = 4/3,
  so that n / (1 - W0) = n + kappa as eq C.5 writes); the update is linear because h is.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import msgspec

from model.discretize import model_constants, predict_state, predict_state_with_gain, step
from model.parameters import NOMINAL, JointParameters
from services.fusion.noise_adaptation import NoiseAdaptationSettings, ProcessNoiseMatching

Vec3 = tuple[float, float, float]
Matrix = list[list[float]]  # 2 x 2, row-major: plain floats beat numpy at this size

ANGLE, RATE = 0, 1  # state index a row measures


class FilterTuning(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Process noise and initial uncertainty shared by every estimator.

    Attributes
    ----------
    accel_psd_rad2_per_s3 : float
        Spectral density q_c of the white angular acceleration that the model does not explain
        (model mismatch, unmodelled pneumatics). Q = q_c [[dt^3/3, dt^2/2], [dt^2/2, dt]].
    angle_psd_rad2_per_s : float
        Spectral density of a white rate error, added to Q's angle entry: q_a dt.
    initial_angle_var_rad2, initial_rate_var_rad2_per_s2 : float
        P at start (the robot starts at rest near q = 0).
    """

    accel_psd_rad2_per_s3: float = 0.01
    angle_psd_rad2_per_s: float = 1e-6
    initial_angle_var_rad2: float = 1e-3
    initial_rate_var_rad2_per_s2: float = 1e-2


class RekfTuning(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """B_t and D_t of eq 3.23-3.24, and the model's parameter uncertainty (the robust term).

    Attributes
    ----------
    b_t : (2, 2) list
        Process noise input matrix B_t.
    d_t : dict
        Per measurement row name, that row of D_t (2 numbers): how much of the process noise
        w_k the row's observation shares. Rows not named have a zero row.
    parameter_rel_std : (3,) tuple
        Relative standard deviations of the joint's stiffness K, damping D and chamber gain
        alpha that the filter's covariance carries (``REKF``); (0, 0, 0) drops the term. The
        term's effect on the estimate saturates early: over the sensor family's 30 draws (their
        K, D and alpha up to 20 % off table B.1) the REKF's median RMSE is 0.097 deg at 0.05,
        0.0995 at 0.2 and within 0.005 of that at 0.3 (0.123 without the term), and on step25
        0.001 gives 0.0995 deg, 0.01 0.0585, 0.05 0.0525, 0.2 0.051 (EKF: 0.101). What a larger
        value changes is sigma: while the IMU is out it grows with the model's uncertain torque,
        and a returning IMU then pulls the estimate onto it in one step (0.2 and 0.1 fail the
        fusion's take-back smoothness check on the IMU fault scenarios, 0.05 passes). 0.05 each
        by default.
    """

    b_t: list[list[float]] = msgspec.field(default_factory=lambda: [[1.0, 0.0], [0.0, 1.0]])
    d_t: dict[str, tuple[float, float]] = {}
    parameter_rel_std: tuple[float, float, float] = (0.05, 0.05, 0.05)

    def __post_init__(self) -> None:
        if len(self.parameter_rel_std) != 3 or not all(
                math.isfinite(v) and v >= 0.0 for v in self.parameter_rel_std):
            raise ValueError("parameter_rel_std: expected three finite numbers >= 0 (K, D, "
                             f"alpha), got {list(self.parameter_rel_std)!r}")


class KinematicTuning(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Noise of the gyro-driven kinematic estimator.

    Attributes
    ----------
    rate_noise_psd_rad2_per_s : float
        White noise of the relative gyro rate as it enters the angle (angle random walk,
        plus what a soft mount's wobble adds): the angle's variance grows by this times dt.
    bias_walk_psd_rad2_per_s3 : float
        Random walk of the gyro bias.
    initial_bias_var_rad2_per_s2 : float
        The bias's variance at start.
    adaptive_window_s : float
        Length of the window of each angle row's own innovations from which that row's
        variance is estimated (covariance matching, see ``GyroDrivenKF``); 0 fuses every
        angle row with the variance it comes with. 1 s holds a hand-moved joint's strokes
        and pauses apart: on hinge-trial2, 0.5 s and 2 s are worse on the rigid recording
        (1.34 and 1.24 deg against 1.01) and on the non-rigid one (2.54 and 2.55 against
        2.50); between 0.7 s and 1.5 s the rigid one's error stays within 0.95-1.14 deg.
    adaptive_var_min_rad2 : float
        Lower bound of an adapted row variance: (0.2 deg)^2, the accelerometer angle's noise
        at rest (a BNO055 pair at 40 Hz). 0.1 and 0.5 deg leave the rigid recording's error
        within 0.01 deg and raise the non-rigid one's from 2.50 to 2.55 and 2.60 deg.
    adaptive_var_max_rad2 : float
        Upper bound of an adapted row variance: (30 deg)^2, an accelerometer angle worth
        nothing; the bound only keeps the gain from underflowing.
    accel_error_tau_s : float
        0: the accelerometer angle's error is white (its variance matched over
        ``adaptive_window_s``). > 0: the imu service low-passes the specific force in an
        almost inertial frame with this time constant (its ``accel_tau_s``,
        model.inertial_gravity; a rig file sets both, and they must agree), so the angle's
        error is slow, correlated over about this long: it is a state of its own, a
        first-order Gauss-Markov process (``GyroDrivenKF``).
    accel_error_std_rad : float
        That process's stationary standard deviation: how far a moving arm's low-passed
        accelerometer angle is off, slowly. A prior, not matched, because both ways tried to
        match it fail on hinge-trial2. One-step innovations understate it (the low-passed
        error is smoother than a Gauss-Markov process of its variance, a low-pass of the
        strokes' errors, which are themselves correlated over a stroke: its increments
        understate it by about dt / (2 x a stroke)); matched to them it fell to its lower
        bound in 20 s and the estimate followed the accelerometer (rigid 0.68 deg, against
        0.52 with the prior). Matched to the accelerometer's departure from the gyro's turn
        over 3 tau, it came out at 0.9 deg where the error is calm and then gated the
        accelerometer out through a vigorous stretch until the estimator restarted (rigid
        0.67, non-rigid 2.58 deg). The error is neither stationary nor as short as tau; a
        conservative prior lets the gyro carry the strokes. 0.1 rad (the hinge rig's raw
        accelerometer std) gives 0.52 / 2.20 deg with 2-sigma coverage 1.00 / 0.98
        (rigid / non-rigid); 0.05 and 0.2 rad give 0.54 and 0.58 deg on the rigid one.
    """

    rate_noise_psd_rad2_per_s: float = 1e-5
    bias_walk_psd_rad2_per_s3: float = 1e-8
    initial_bias_var_rad2_per_s2: float = 1e-4
    adaptive_window_s: float = 1.0
    adaptive_var_min_rad2: float = 1.2e-5
    adaptive_var_max_rad2: float = 0.27
    accel_error_tau_s: float = 0.0
    accel_error_std_rad: float = 0.1

    def __post_init__(self) -> None:
        if not (self.accel_error_tau_s >= 0.0 and math.isfinite(self.accel_error_tau_s)):
            raise ValueError("accel_error_tau_s must be a finite time constant >= 0 s, got "
                             f"{self.accel_error_tau_s!r}")
        if not (self.accel_error_std_rad > 0.0 and math.isfinite(self.accel_error_std_rad)):
            raise ValueError("accel_error_std_rad must be a finite number > 0, got "
                             f"{self.accel_error_std_rad!r}")
        if not (self.adaptive_window_s >= 0.0 and math.isfinite(self.adaptive_window_s)):
            raise ValueError("adaptive_window_s must be a finite number >= 0, got "
                             f"{self.adaptive_window_s!r}")
        if not 0.0 < self.adaptive_var_min_rad2 <= self.adaptive_var_max_rad2:
            raise ValueError("need 0 < adaptive_var_min_rad2 <= adaptive_var_max_rad2, got "
                             f"{self.adaptive_var_min_rad2!r} and {self.adaptive_var_max_rad2!r}")


@dataclass(slots=True)
class Row:
    """One scalar measurement at the estimation time."""

    name: str
    z: float
    index: int  # ANGLE (H = [1 0]) or RATE (H = [0 1])
    r_var: float
    gate_nis: float = math.inf
    #: whether the row's innovation may teach the noise adaptation (False while a row comes
    #: back from an outage with an inflated variance: its first innovations are the outage's)
    adapt: bool = True


@dataclass(slots=True)
class RowResult:
    """What happened to one row: the diagnostics of StateEstimate.sensors."""

    name: str
    status: str  # "fused", "rejected", "absent"
    innovation: float
    innovation_var: float
    nis: float
    #: why a row was not fused: "gated" (NIS), "nonfinite", or the fusion core's "frozen",
    #: "absent" (no sample, or the quantity missing); "" when fused
    reason: str = ""


def process_noise(dt_s: float, tuning: FilterTuning, accel_psd: float | None = None) -> Matrix:
    """Q of a white angular acceleration (plus a small white rate) over dt_s; ``accel_psd``
    in place of the tuning's q_c (the adapted one, noise_adaptation)."""
    qc = tuning.accel_psd_rad2_per_s3 if accel_psd is None else accel_psd
    dt2 = dt_s * dt_s
    return [
        [qc * dt2 * dt_s / 3.0 + tuning.angle_psd_rad2_per_s * dt_s, qc * dt2 / 2.0],
        [qc * dt2 / 2.0, qc * dt_s],
    ]


def propagate_covariance(f: Matrix, p: Matrix, q: Matrix) -> Matrix:
    """F P F^T + Q for 2 x 2 matrices, symmetric by construction."""
    (f00, f01), (f10, f11) = f
    (p00, p01), (p10, p11) = p
    a00, a01 = f00 * p00 + f01 * p10, f00 * p01 + f01 * p11
    a10, a11 = f10 * p00 + f11 * p10, f10 * p01 + f11 * p11
    c00 = a00 * f00 + a01 * f01 + q[0][0]
    c01 = a00 * f10 + a01 * f11 + 0.5 * (q[0][1] + q[1][0])
    c11 = a10 * f10 + a11 * f11 + q[1][1]
    return [[c00, c01], [c01, c11]]


@dataclass
class Estimator:
    """Common state, the Joseph-form sequential update and the bookkeeping."""

    name = "base"
    joint: JointParameters = NOMINAL
    tuning: FilterTuning = field(default_factory=FilterTuning)
    x: list[float] = field(default_factory=lambda: [0.0, 0.0])
    P: Matrix = field(default_factory=list)
    Q: Matrix = field(default_factory=lambda: [[0.0, 0.0], [0.0, 0.0]])
    rejected_nonfinite: int = 0
    #: while the model's input is missing, frozen or stale (FusionCore sets it), the angular
    #: acceleration it leaves unexplained: a white noise of this spectral density [rad^2/s^3]
    #: added to Q, for the estimators whose model takes the input (``uses_input``)
    input_psd_rad2_per_s3: float = 0.0
    #: the process noise matched to the rate row's innovations (noise_adaptation); None or
    #: disabled: the tuning's q_c throughout. Only estimators that predict the rate
    #: (``predicts_rate``) use it.
    adaptation: NoiseAdaptationSettings | None = None
    _q_dt: float = field(default=-1.0, repr=False)
    _q_extra: float = field(default=0.0, repr=False)
    _q_psd: float = field(default=-1.0, repr=False)
    _q: Matrix = field(default_factory=list, repr=False)
    _dt: float = field(default=0.0, repr=False)
    #: the REKF's cross-covariance of x with its model's parameter errors, (2, 3) flat, row
    #: by row (replaced, never changed in place), or None: no parameter is uncertain
    C: tuple | None = None

    #: whether the prediction uses the input u (the pressures): the model-based estimators
    uses_input = False
    #: whether the state's rate is predicted (and the gyro's rate row measures it)
    predicts_rate = True

    def __post_init__(self) -> None:
        self._constants = model_constants(self.joint)
        a = self.adaptation
        self.matching = (ProcessNoiseMatching(self.tuning.accel_psd_rad2_per_s3, a)
                         if a is not None and a.enabled and self.predicts_rate else None)
        if not self.P:
            self.P = [[self.tuning.initial_angle_var_rad2, 0.0],
                      [0.0, self.tuning.initial_rate_var_rad2_per_s2]]
        self.x_prior, self.P_prior = self.x, self.P
        self.x_post, self.P_post = self.x, self.P

    def process_noise(self, dt_s: float) -> Matrix:
        """Q for dt_s, cached: the fusion runs at a fixed rate, so dt rarely changes; plus the
        unknown input's white acceleration q_u [[dt^3/3, dt^2/2], [dt^2/2, dt]] while set."""
        extra = self.input_psd_rad2_per_s3 if self.uses_input else 0.0
        self._dt = dt_s
        if self.matching is not None and extra == 0.0 and self._q_extra > 0.0:
            # the input is back: the model is trusted again only as its innovations allow
            self.matching.raise_to(self._q_extra)
        psd = self.tuning.accel_psd_rad2_per_s3 if self.matching is None else self.matching.psd
        if dt_s != self._q_dt or extra != self._q_extra or psd != self._q_psd:
            q = process_noise(dt_s, self.tuning, psd)
            if extra:
                dt2 = dt_s * dt_s
                q = [[q[0][0] + extra * dt2 * dt_s / 3.0, q[0][1] + extra * dt2 / 2.0],
                     [q[1][0] + extra * dt2 / 2.0, q[1][1] + extra * dt_s]]
            self._q_dt, self._q_extra, self._q_psd, self._q = dt_s, extra, psd, q
        return self._q

    def predict(self, u_pa: Vec3, dt_s: float, rows: list[Row] | None = None) -> None:
        """Advance x and P by dt_s under input u_pa (``rows`` only matter to the REKF)."""
        x, f_mat = self._propagate(u_pa, dt_s)
        self.Q = self.process_noise(dt_s)
        self.P = propagate_covariance(f_mat, self.P, self.Q)  # eq 3.19
        self.x = x
        self.x_prior, self.P_prior = self.x, self.P

    def _propagate(self, u_pa: Vec3, dt_s: float) -> tuple[list[float], Matrix]:
        raise NotImplementedError

    def start(self, angle_rad: float, rate_rps: float) -> None:
        """Start from a measured angle and rate, with the initial P of the tuning."""
        t = self.tuning
        self.x = [angle_rad, rate_rps]
        self.P = [[t.initial_angle_var_rad2, 0.0], [0.0, t.initial_rate_var_rad2_per_s2]]
        self.C = None

    def output(self) -> tuple[list[float], Matrix]:
        """The estimate as (q, q_dot) and its covariance (what StateEstimate carries)."""
        return self.x, self.P

    def update(self, rows: list[Row]) -> list[RowResult]:
        """Fuse the rows one by one (eq 3.20-3.22 in Joseph form); gate each on its NIS.

        x and P stay in local variables across the rows (P symmetric: p01 = p10) and are
        written back once; a non-finite row is rejected and counted, never fused.
        """
        results = []
        x0, x1 = self.x
        (p00, p01), (_, p11) = self.P
        isfinite = math.isfinite
        matched = False
        considered = self.C is not None  # the REKF's robust term: C - K H C per fused row
        if considered:
            c00, c01, c02, c10, c11, c12 = self.C
        for row in rows:
            i, z, r = row.index, row.z, row.r_var
            pii = p00 if i == 0 else p11
            if not (isfinite(z) and isfinite(r) and r > 0.0):
                self.rejected_nonfinite += 1
                results.append(RowResult(row.name, "rejected", 0.0, pii + max(r, 0.0), 0.0,
                                         "nonfinite"))
                continue
            innovation = z - (x0 if i == 0 else x1)  # z - h(x_prior), h(x) = H x
            s = pii + r  # H P H^T + R
            nis = innovation * innovation / s
            if nis > row.gate_nis:
                results.append(RowResult(row.name, "rejected", innovation, s, nis, "gated"))
                continue
            if i == 0:
                k0, k1 = p00 / s, p01 / s  # eq 3.20
                # eq 3.22 in Joseph form, (I - K H) P (I - K H)^T + K R K^T, with
                # I - K H = [[1 - k0, 0], [-k1, 1]] written out
                a = 1.0 - k0
                p00, p01, p11 = (
                    a * a * p00 + k0 * k0 * r,
                    a * (p01 - k1 * p00) + k0 * k1 * r,
                    k1 * k1 * p00 - 2.0 * k1 * p01 + p11 + k1 * k1 * r,
                )
            else:
                k0, k1 = p01 / s, p11 / s  # eq 3.20
                # I - K H = [[1, -k0], [0, 1 - k1]]
                a = 1.0 - k1
                p00, p01, p11 = (
                    p00 - 2.0 * k0 * p01 + k0 * k0 * p11 + k0 * k0 * r,
                    a * (p01 - k0 * p11) + k0 * k1 * r,
                    a * a * p11 + k1 * k1 * r,
                )
            x0, x1 = x0 + k0 * innovation, x1 + k1 * innovation  # eq 3.21
            if considered:  # the parameters are considered, not estimated: C - K H C
                h0, h1, h2 = (c00, c01, c02) if i == 0 else (c10, c11, c12)  # H C
                c00, c01, c02 = c00 - k0 * h0, c01 - k0 * h1, c02 - k0 * h2
                c10, c11, c12 = c10 - k1 * h0, c11 - k1 * h1, c12 - k1 * h2
            results.append(RowResult(row.name, "fused", innovation, s, nis))
            if i == 1 and self.matching is not None:
                matched = True
                # (while the input is unknown its noise is in Q already: what the innovations
                # say then is about the input, not the model)
                if row.adapt and not (self.uses_input and self.input_psd_rad2_per_s3 > 0.0):
                    # against the prediction, before this update's other rows moved it
                    self.matching.observe(z - self.x_prior[1], self.P_prior[1][1], r, self._dt)
        if self.matching is not None and not matched:
            self.matching.relax(self._dt)
        self.x = [x0, x1]
        self.P = [[p00, p01], [p01, p11]]
        if considered:
            self.C = (c00, c01, c02, c10, c11, c12)
        self.x_post, self.P_post = self.x, self.P
        return results


@dataclass
class ConstantVelocityKF(Estimator):
    """The thesis's baseline "kinematic KF" (``kf``): constant velocity, no model, no input.
    Not the two-IMU ``kinematic`` estimator (``GyroDrivenKF``)."""

    name = "kf"

    def _propagate(self, u_pa: Vec3, dt_s: float) -> tuple[list[float], Matrix]:
        return [self.x[0] + dt_s * self.x[1], self.x[1]], [[1.0, dt_s], [0.0, 1.0]]


@dataclass
class EKF(Estimator):
    """Eq 3.16-3.22 on the PCC model with the local-linearisation step."""

    name = "ekf"
    uses_input = True

    def transition(
        self, u_pa: Vec3, dt_s: float
    ) -> tuple[float, float, float, float, float, float]:
        """f(x) and F = df/dx, flat: (q, q_dot, F00, F01, F10, F11). The model's one hook."""
        return predict_state(self.x[0], self.x[1], u_pa, dt_s, self._constants)

    def _propagate(self, u_pa: Vec3, dt_s: float) -> tuple[list[float], Matrix]:
        q, qd, f00, f01, f10, f11 = self.transition(u_pa, dt_s)
        return [q, qd], ((f00, f01), (f10, f11))

    def _predict_with(self, u_pa: Vec3, dt_s: float, q_mat: Matrix) -> None:
        """x = f(x) (eq 3.18) and P = F P F^T + q_mat (eq 3.19), written out."""
        q, qd, f00, f01, f10, f11 = self.transition(u_pa, dt_s)
        (p00, p01), (_, p11) = self.P
        a00, a01 = f00 * p00 + f01 * p01, f00 * p01 + f01 * p11
        a10, a11 = f10 * p00 + f11 * p01, f10 * p01 + f11 * p11
        c01 = a00 * f10 + a01 * f11 + q_mat[0][1]
        self.x = [q, qd]
        self.P = [[a00 * f00 + a01 * f01 + q_mat[0][0], c01],
                  [c01, a10 * f10 + a11 * f11 + q_mat[1][1]]]
        self.x_prior, self.P_prior = self.x, self.P

    def predict(self, u_pa: Vec3, dt_s: float, rows: list[Row] | None = None) -> None:
        self.Q = self.process_noise(dt_s)
        self._predict_with(u_pa, dt_s, self.Q)


@dataclass
class REKF(EKF):
    """Eq 3.23-3.27: the prediction already uses z_k through the correlation D_t; and the
    robust term, the model's parameter uncertainty in the Riccati equation.

    The robust term. The EKF trusts its model as if K, D and alpha were exact, so where the
    robot differs (stiffer, softer, a weaker chamber) its prediction is biased with a
    confidence it has not earned, and it is over-confident. Einicke and White (1999) keep the
    filter robust by a positive definite term added to the Riccati equation for what the
    linear model leaves out; here what is left out is known in kind: the parameters' errors
    e = (dK / K, dD / D, dalpha / alpha), constant, each of standard deviation
    ``RekfTuning.parameter_rel_std`` (normalised to e ~ N(0, I) by scaling the columns). They
    are *considered* as in the Schmidt-Kalman filter (Schmidt 1966; Simon, "Optimal State
    Estimation", 2006, sec 7.5): the filter carries the cross-covariance C = E[dx e^T] (2, 3)
    and never estimates e itself. With G = dx_next/de (2, 3) of eq 3.9's angular acceleration
    q_ddot = (... - K (q - q_rest) - D q_dot + alpha (R(phi) p)) / M,

        G = g (-K (q - q_rest), -D q_dot, alpha R(phi) p) / M(q) diag(std)   (q, q_dot at
                                                                      the step's midpoint)

    with g (2,) the step's response to q_ddot (model.discretize.predict_state_with_gain:
    dt phi1(A dt)'s second column of the local-linearisation step, about (dt^2 / 2, dt)),

        C-  = F C + G
        P-  = F P F^T + B Q B^T + C- C-^T - (F C)(F C)^T
            (= F P F^T + B Q B^T + F C G^T + G C^T F^T + G G^T)

    and a fused row's update leaves e's covariance (I) alone and takes C - K H C. P then holds
    what the parameters' errors have done to x since the start, correlated in time as a
    parameter error is (a white process noise of the same size would average out): the gain
    leans on the sensors where the model's torque is large and uncertain (large bends, fast
    motion, high pressure) and on the model where it is small. F is the prediction's effective
    transition (A - B S U of eq 3.26 when D_t is used).
    """

    name = "rekf"
    rekf: RekfTuning = field(default_factory=RekfTuning)
    _bqb_q: Matrix | None = field(default=None, repr=False)  # the Q that _bqb was made of
    _bqb: Matrix = field(default_factory=list, repr=False)
    _qdd_gain: tuple[float, float, float] = field(default=(0.0, 0.0, 0.0), repr=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        #: whether the robust term is on (any parameter uncertain)
        self._uncertain = any(v > 0.0 for v in self.rekf.parameter_rel_std)
        # the regressor's constants with the stds folded in: K std_K, D std_D / 2 (the
        # midpoint's half), alpha std_alpha R(phi), q_rest
        std_k, std_d, std_a = self.rekf.parameter_rel_std
        _, _, _, k, d, alpha, r1, r2, r3, q_rest = self._constants
        self._regressor = (k * std_k, 0.5 * d * std_d, alpha * std_a * r1,
                           alpha * std_a * r2, alpha * std_a * r3, q_rest)

    def predict(self, u_pa: Vec3, dt_s: float, rows: list[Row] | None = None) -> None:
        """Eq 3.25-3.27, evaluated through 2 x 2 matrices only.

        With W = D^T R^-1 D, U = D^T R^-1 H and y = D^T R^-1 (z - H f(x)), the Woodbury
        identity gives D^T Rbar^-1 = (I + W Q)^-1 D^T R^-1 for Rbar = R + D Q D^T (eq 3.27),
        so that with S = Q (I + W Q)^-1

            x-  = f(x) + B S y                                    (eq 3.25)
            P-  = (A - B S U) P (A - B S U)^T + B (Q - S W Q) B^T (eq 3.26)

        whatever the number of rows; R is diagonal (independent sensors).
        """
        q = self.process_noise(dt_s)
        self.Q = q
        d_t = self.rekf.d_t
        if not d_t or not any(row.name in d_t for row in rows or ()):
            # D_t = 0: W = U = y = 0 and S = Q, so eq 3.25-3.26 are f(x), A P A^T + B Q B^T
            if q is not self._bqb_q:  # process_noise keeps one Q per (dt, input noise)
                self._bqb_q = q
                self._bqb = propagate_covariance(self.rekf.b_t, q, ((0.0, 0.0), (0.0, 0.0)))
            if self._uncertain:
                self._predict_considered(u_pa, dt_s, self._bqb)
            else:
                self._predict_with(u_pa, dt_s, self._bqb)
            return
        x_before = self.x
        f, a_mat = self._propagate(u_pa, dt_s)
        w, u, y = _robust_terms(rows or (), d_t, f)
        b_mat = self.rekf.b_t
        s_mat = _mul(q, _inv(_add(_IDENTITY, _mul(w, q))))  # S = Q (I + W Q)^-1
        bs = _mul(b_mat, s_mat)
        self.x = [f[0] + bs[0][0] * y[0] + bs[0][1] * y[1],
                  f[1] + bs[1][0] * y[0] + bs[1][1] * y[1]]  # eq 3.25
        a_tilde = _sub(a_mat, _mul(bs, u))  # A - B S U
        q_tilde = _sub(q, _mul(_mul(s_mat, w), q))  # Q - S W Q
        bq = propagate_covariance(b_mat, q_tilde, _ZERO)  # B (Q - S W Q) B^T
        self.P = propagate_covariance(a_tilde, self.P, bq)  # eq 3.26
        if self._uncertain:
            self._consider(a_tilde, u_pa, x_before, f)
        self.x_prior, self.P_prior = self.x, self.P

    def transition(
        self, u_pa: Vec3, dt_s: float
    ) -> tuple[float, float, float, float, float, float]:
        """EKF.transition, keeping the step's response to q_ddot and 1 / M(q) for the robust
        term (model.discretize.predict_state_with_gain)."""
        r = predict_state_with_gain(self.x[0], self.x[1], u_pa, dt_s, self._constants)
        self._qdd_gain = r[6:]
        return r[:6]

    def _predict_considered(self, u_pa: Vec3, dt_s: float, q_mat: Matrix) -> None:
        """``_predict_with`` and the robust term in one pass (D_t = 0, the default): x = f(x),
        P = F P F^T + q_mat + C- C-^T - (F C)(F C)^T, C = C-, with one call of the model and
        one assignment of x, P and C (the REKF's hot path: ``softfuse bench``)."""
        x0, x1 = self.x
        q, qd, f00, f01, f10, f11, h0, h1, inv_m = predict_state_with_gain(
            x0, x1, u_pa, dt_s, self._constants)
        d00, d01, d11, self.C = self._consider_terms(
            f00, f01, f10, f11, h0, h1, inv_m, u_pa, x0 + q, x1 + qd)
        (p00, p01), (_, p11) = self.P
        g00, g01 = f00 * p00 + f01 * p01, f00 * p01 + f01 * p11  # F P
        g10, g11 = f10 * p00 + f11 * p01, f10 * p01 + f11 * p11
        c01 = g00 * f10 + g01 * f11 + q_mat[0][1] + d01
        self.x = [q, qd]
        self.P = [[g00 * f00 + g01 * f01 + q_mat[0][0] + d00, c01],
                  [c01, g10 * f10 + g11 * f11 + q_mat[1][1] + d11]]
        self.x_prior, self.P_prior = self.x, self.P

    def _consider(self, f_mat: Matrix, u_pa: Vec3, x_from: list[float], x_to: list[float]
                  ) -> None:
        """The robust term after the D_t path's prediction from x_from to x_to (F its
        A - B S U): P += C- C-^T - (F C)(F C)^T, C = C-."""
        (f00, f01), (f10, f11) = f_mat
        h0, h1, inv_m = self._qdd_gain
        d00, d01, d11, self.C = self._consider_terms(
            f00, f01, f10, f11, h0, h1, inv_m, u_pa, x_from[0] + x_to[0],
            x_from[1] + x_to[1])
        (p00, p01), (_, p11) = self.P
        self.P = [[p00 + d00, p01 + d01], [p01 + d01, p11 + d11]]
        self.x_prior, self.P_prior = self.x, self.P

    def _consider_terms(self, f00: float, f01: float, f10: float, f11: float, h0: float,
                        h1: float, inv_m: float, u_pa: Vec3, q_sum: float, qd_sum: float
                        ) -> tuple[float, float, float, tuple]:
        """The robust term of one step (class docstring): e's regressor dq_ddot/de at the
        step's midpoint (q_sum, qd_sum: the start's and end's q and q_dot added; over a 10 ms
        step q_dot changes by as much as it is), G = (h0, h1) e^T with (h0, h1) the step's
        response to q_ddot and inv_m eq 3.9's 1 / M(q) at the step's start, C- = F C + G.

        Returns
        -------
        tuple
            (C- C-^T - (F C)(F C)^T)'s entries 00, 01, 11 (what P gains), and C- flat (6,).
        """
        ks, ds, a1, a2, a3, q_rest = self._regressor
        e0 = -ks * (0.5 * q_sum - q_rest) * inv_m
        e1 = -ds * qd_sum * inv_m
        e2 = (a1 * u_pa[0] + a2 * u_pa[1] + a3 * u_pa[2]) * inv_m
        c = self.C
        if c is None:
            a0 = a1 = a2 = b0 = b1 = b2 = 0.0  # F C
        else:
            c00, c01, c02, c10, c11, c12 = c
            a0, a1, a2 = f00 * c00 + f01 * c10, f00 * c01 + f01 * c11, f00 * c02 + f01 * c12
            b0, b1, b2 = f10 * c00 + f11 * c10, f10 * c01 + f11 * c11, f10 * c02 + f11 * c12
        n0, n1, n2 = a0 + h0 * e0, a1 + h0 * e1, a2 + h0 * e2  # C- = F C + G
        m0, m1, m2 = b0 + h1 * e0, b1 + h1 * e1, b2 + h1 * e2
        return (n0 * n0 + n1 * n1 + n2 * n2 - a0 * a0 - a1 * a1 - a2 * a2,
                n0 * m0 + n1 * m1 + n2 * m2 - a0 * b0 - a1 * b1 - a2 * b2,
                m0 * m0 + m1 * m1 + m2 * m2 - b0 * b0 - b1 * b1 - b2 * b2,
                (n0, n1, n2, m0, m1, m2))


_IDENTITY: Matrix = ((1.0, 0.0), (0.0, 1.0))
_ZERO: Matrix = ((0.0, 0.0), (0.0, 0.0))


def _mul(a: Matrix, b: Matrix) -> Matrix:
    """The 2 x 2 product a b."""
    return ((a[0][0] * b[0][0] + a[0][1] * b[1][0], a[0][0] * b[0][1] + a[0][1] * b[1][1]),
            (a[1][0] * b[0][0] + a[1][1] * b[1][0], a[1][0] * b[0][1] + a[1][1] * b[1][1]))


def _add(a: Matrix, b: Matrix) -> Matrix:
    return ((a[0][0] + b[0][0], a[0][1] + b[0][1]), (a[1][0] + b[1][0], a[1][1] + b[1][1]))


def _sub(a: Matrix, b: Matrix) -> Matrix:
    return ((a[0][0] - b[0][0], a[0][1] - b[0][1]), (a[1][0] - b[1][0], a[1][1] - b[1][1]))


def _inv(m: Matrix) -> Matrix:
    """The 2 x 2 inverse (m is I + W Q, W and Q positive semi-definite: never singular)."""
    det = m[0][0] * m[1][1] - m[0][1] * m[1][0]
    return ((m[1][1] / det, -m[0][1] / det), (-m[1][0] / det, m[0][0] / det))


def _robust_terms(rows: Iterable[Row], d_t: dict[str, tuple[float, float]],
                  f: list[float]) -> tuple[Matrix, Matrix, tuple[float, float]]:
    """W = D^T R^-1 D, U = D^T R^-1 H and y = D^T R^-1 (z - H f(x)) over the rows that D_t
    correlates with the process noise (R diagonal: each row adds its own terms)."""
    w00 = w01 = w11 = 0.0
    u00 = u01 = u10 = u11 = 0.0
    y0 = y1 = 0.0
    for row in rows:
        d = d_t.get(row.name)
        if d is None or not (math.isfinite(row.z) and row.r_var > 0.0):
            continue
        inv_r = 1.0 / row.r_var
        d0, d1 = d[0] * inv_r, d[1] * inv_r  # D_i^T R_i^-1
        w00 += d0 * d[0]
        w01 += d0 * d[1]
        w11 += d1 * d[1]
        if row.index == 0:  # H_i = [1 0]
            u00 += d0
            u10 += d1
        else:  # H_i = [0 1]
            u01 += d0
            u11 += d1
        residual = row.z - f[row.index]  # z - H f(x)
        y0 += d0 * residual
        y1 += d1 * residual
    return ((w00, w01), (w01, w11)), ((u00, u01), (u10, u11)), (y0, y1)


@dataclass
class UKF(Estimator):
    """Appendix C: sigma points through the PCC step; the linear h makes the update a KF's."""

    name = "ukf"
    uses_input = True
    kappa: float = 4.0 / 3.0

    def sigma_points(self) -> tuple[list[list[float]], list[float]]:
        """Julier's 2n + 1 points and weights (eq C.1-C.8)."""
        n = 2
        scale = n + self.kappa
        p = self.P
        # Cholesky of scale * P (2 x 2)
        l00 = math.sqrt(scale * p[0][0])
        l10 = scale * p[1][0] / l00
        l11 = math.sqrt(max(scale * p[1][1] - l10 * l10, 0.0))
        cols = [(l00, l10), (0.0, l11)]
        x = self.x
        points = [list(x)]
        points += [[x[0] + c[0], x[1] + c[1]] for c in cols]
        points += [[x[0] - c[0], x[1] - c[1]] for c in cols]
        w0 = self.kappa / scale
        wi = 1.0 / (2.0 * scale)
        return points, [w0] + [wi] * (2 * n)

    def predict(self, u_pa: Vec3, dt_s: float, rows: list[Row] | None = None) -> None:
        points, weights = self.sigma_points()
        moved = [step((s[0], s[1]), u_pa, dt_s, self.joint)[0] for s in points]
        mean = [sum(w * s[0] for w, s in zip(weights, moved, strict=True)),
                sum(w * s[1] for w, s in zip(weights, moved, strict=True))]  # eq C.9
        self.Q = self.process_noise(dt_s)
        p = [[self.Q[0][0], self.Q[0][1]], [self.Q[1][0], self.Q[1][1]]]
        for w, s in zip(weights, moved, strict=True):  # eq C.10
            d0, d1 = s[0] - mean[0], s[1] - mean[1]
            p[0][0] += w * d0 * d0
            p[0][1] += w * d0 * d1
            p[1][1] += w * d1 * d1
        p[1][0] = p[0][1]
        self.x, self.P = mean, p
        self.x_prior, self.P_prior = self.x, self.P


@dataclass
class GyroDrivenKF(Estimator):
    """Kinematic estimator: the gyro drives theta, the accelerometer corrects it.

    State x = (theta [rad], b [rad/s]), b the relative gyro rate's bias. Predict with the rate
    row's z = omega_gyro by the trapezoid rule between the previous and the newest rate, so
    that the angle belongs to the end of the step and not half a step later:
    theta_k+1 = theta_k + dt ((omega_k + omega_k+1) / 2 - b_k), b_k+1 = b_k,
    F = [[1, -dt], [0, 1]], Q = diag(q_w dt, q_b dt). A step with no rate row (an IMU slower
    than the fusion's ticks: at 40 Hz, 100 Hz ticks and a 15 ms lag, four ticks in ten find
    no sample after the estimation time) holds the last rate, and the next rate row replaces
    what the held steps integrated by the trapezoid over the whole span, so that a missing
    sample does not delay the angle (up to ``MAX_REVISED_S`` of held steps: a longer silence
    is an outage, and stands). Update with the angle
    rows (H = [1 0]) in the shared Joseph form; the rate row is the input, not a
    measurement, and is reported fused (with no innovation).

    Each angle row's variance is estimated from its own innovations (innovation-based
    adaptive estimation by covariance matching: Mehra 1972, "Approaches to adaptive
    filtering", IEEE TAC 17(5); Mohamed and Schwarz 1999, "Adaptive Kalman filtering for
    INS/GPS", J. Geodesy 73: R = C_nu - H P- H^T). Over the last
    ``adaptive_window_s`` of innovations nu = z - theta- of that row,

        C = sample variance of nu about its window mean (Myers and Tapley 1976, "Adaptive
            sequential estimation with unknown noise statistics", IEEE TAC 21(4): the mean
            is the filter's own error, which the row is there to correct, not noise),
        R = clip((C - mean(P-_00)) max(1, r / mean(r)) (1 + rho) / (1 - rho),
                 var_min, var_max),

    rho the lag-one autocorrelation of the window's innovations (clipped to [0, 0.99]) and
    r the variance the row comes with (the sensor's std and the |a| - g excess term of
    FusionSettings.sensors, which grows while either IMU accelerates). The window's estimate
    is what the accelerometer angle's error has been lately: small while the joint is quiet,
    so that the angle is pulled back onto the accelerometer's and the bias learnt; large
    during strokes, so that the gyro carries them. The row's own model only raises R, when
    its variance now is above its window mean (an IMU starting to accelerate before the
    window has seen it); it never lowers R below the window's estimate: |a| near g is no
    proof of a quiet joint, because an acceleration perpendicular to gravity tilts the
    accelerometer angle to first order but changes |a| only to second. The factor
    (1 + rho) / (1 - rho) is the variance inflation of the mean of an AR(1) sequence, n over
    its effective number of independent samples (Bayley and Hammersley 1946, "The 'effective'
    number of independent observations in an autocorrelated time series", J. R. Stat. Soc.
    Suppl. 8): the rows are fused at every tick, interpolated between samples that come more
    slowly, and an accelerometer angle's error during a stroke lasts the stroke, so that
    successive innovations repeat one another; fused as if independent, they would count the
    same error many times over. White innovations (rho = 0) leave R as matched. An innovation
    beyond the row's NIS gate enters the window clipped at the gate (winsorised), so that
    one spike cannot blind the row for a window, while a run of them (a stroke the window
    has not seen) raises R within a few steps. Until a window holds
    ``MIN_INNOVATIONS`` innovations, a row is fused with the variance it comes with.
    """

    name = "kinematic"
    predicts_rate = False  # the gyro's rate drives it: there is no rate innovation
    #: innovations a window needs before its variance estimate is used
    MIN_INNOVATIONS = 5
    #: the lag-one autocorrelation is capped here (a factor of 199 at most)
    MAX_AUTOCORRELATION = 0.99
    #: a rate held longer than this [s] is an outage: the held steps are not revised
    MAX_REVISED_S = 0.1
    kinematic: KinematicTuning = field(default_factory=KinematicTuning)
    omega_gyro_rps: float = 0.0
    rate_var: float = 0.0
    #: per angle row, the window: (time [s], innovation, prior angle variance, row variance)
    windows: dict[str, list[tuple[float, float, float, float]]] = field(
        default_factory=dict, repr=False)
    clock_s: float = 0.0  # the sum of the prediction steps: the windows' time base
    held_s: float = 0.0  # how long the rate has been held (steps with no rate row)
    #: per angle row, the variance it was last fused with (the adapted R; diagnostics)
    adapted_var: dict[str, float] = field(default_factory=dict, repr=False)
    #: with ``accel_error_tau_s``: the accelerometer angle's error e and its covariances
    #: with (theta, b, e) as (P_theta_e, P_b_e, P_e_e); e starts at 0 with its stationary
    #: variance
    accel_error: float = 0.0
    accel_error_cov: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        super().__post_init__()
        self.x = [self.x[0], 0.0]
        self.P = [[self.P[0][0], 0.0], [0.0, self.kinematic.initial_bias_var_rad2_per_s2]]
        self._reset_accel_error()

    def _reset_accel_error(self) -> None:
        self.accel_error = 0.0
        self.accel_error_cov = (0.0, 0.0, self.kinematic.accel_error_std_rad ** 2)

    def start(self, angle_rad: float, rate_rps: float) -> None:
        self.x = [angle_rad, 0.0]
        self.omega_gyro_rps = rate_rps
        self.P = [[self.tuning.initial_angle_var_rad2, 0.0],
                  [0.0, self.kinematic.initial_bias_var_rad2_per_s2]]
        self.windows = {}
        self.adapted_var = {}
        self.held_s = 0.0
        self._reset_accel_error()

    def predict(self, u_pa: Vec3, dt_s: float, rows: list[Row] | None = None) -> None:
        omega_before = self.omega_gyro_rps
        fresh = False
        for row in rows or ():
            if row.index == RATE and math.isfinite(row.z):
                self.omega_gyro_rps, self.rate_var = row.z, row.r_var
                fresh = True
                break
        theta, b = self.x
        k = self.kinematic
        self.Q = [[k.rate_noise_psd_rad2_per_s * dt_s, 0.0],
                  [0.0, k.bias_walk_psd_rad2_per_s3 * dt_s]]
        self.P = propagate_covariance([[1.0, -dt_s], [0.0, 1.0]], self.P, self.Q)
        if fresh and self.held_s > self.MAX_REVISED_S:
            # an outage, not a slow IMU: what the held rate integrated stands
            turn = 0.5 * (omega_before + self.omega_gyro_rps) * dt_s
            self.held_s = 0.0
        elif fresh:
            # the trapezoid from the last known rate, over the steps that held it too: what
            # those steps integrated with the held rate is replaced
            span = self.held_s + dt_s
            turn = 0.5 * (omega_before + self.omega_gyro_rps) * span - omega_before * self.held_s
            self.held_s = 0.0
        else:
            turn = omega_before * dt_s
            self.held_s += dt_s
        self.x = [theta + turn - dt_s * b, b]
        self.x_prior, self.P_prior = self.x, self.P
        self.clock_s += dt_s
        if k.accel_error_tau_s > 0.0:
            # e_k+1 = phi e_k + w, phi = exp(-dt / tau), var(w) = var_e (1 - phi^2): the
            # exact discretisation of a first-order Gauss-Markov process of stationary
            # variance var_e. With F = [[1, -dt, 0], [0, 1, 0], [0, 0, phi]] the (theta, b)
            # block is propagated above, and F P F^T's last column is this
            phi = math.exp(-dt_s / k.accel_error_tau_s)
            p02, p12, p22 = self.accel_error_cov
            self.accel_error *= phi
            self.accel_error_cov = (phi * (p02 - dt_s * p12), phi * p12,
                                    phi * phi * p22
                                    + k.accel_error_std_rad ** 2 * (1.0 - phi * phi))

    def update(self, rows: list[Row]) -> list[RowResult]:
        results = []
        for row in rows:
            if row.index != ANGLE:
                continue
            if self.kinematic.accel_error_tau_s > 0.0:
                results.append(self._update_with_error_state(row))
            elif self.kinematic.adaptive_window_s > 0.0 and math.isfinite(row.z) and (
                    math.isfinite(row.r_var) and row.r_var > 0.0):
                results += self._update_adapted(row)
            else:
                results += super().update([row])
        return results + [RowResult(r.name, "fused", 0.0, r.r_var, 0.0)
                          for r in rows if r.index == RATE]

    def adapted_variance(self, name: str, r_var: float) -> float:
        """The variance an angle row called ``name``, coming with ``r_var``, is fused with
        now (covariance matching over its window; ``r_var`` until the window is full
        enough)."""
        window = self.windows.get(name, ())
        n = len(window)
        if n < self.MIN_INNOVATIONS:
            return r_var
        mean_nu = sum(w[1] for w in window) / n
        deviations = [w[1] - mean_nu for w in window]
        square = sum(d * d for d in deviations)
        c = square / (n - 1)
        # lag-one autocorrelation of the innovations: how much of each is the one before
        lagged = sum(deviations[i] * deviations[i - 1] for i in range(1, n))
        rho = min(max(lagged / square, 0.0), self.MAX_AUTOCORRELATION) if square > 0.0 else 0.0
        mean_p = sum(w[2] for w in window) / n
        mean_r = sum(w[3] for w in window) / n
        k = self.kinematic
        r = (c - mean_p) * max(1.0, r_var / mean_r) * (1.0 + rho) / (1.0 - rho)
        return min(max(r, k.adaptive_var_min_rad2), k.adaptive_var_max_rad2)

    def _update_adapted(self, row: Row) -> list[RowResult]:
        innovation = row.z - self.x[0]
        p_prior = self.P[0][0]
        r_var = self.adapted_variance(row.name, row.r_var)
        self.adapted_var[row.name] = r_var
        results = super().update([Row(row.name, row.z, ANGLE, r_var, row.gate_nis)])
        if math.isfinite(row.gate_nis):
            bound = math.sqrt(row.gate_nis * (p_prior + r_var))
            innovation = min(max(innovation, -bound), bound)
        window = self.windows.setdefault(row.name, [])
        window.append((self.clock_s, innovation, p_prior, row.r_var))
        horizon = self.clock_s - self.kinematic.adaptive_window_s
        cut = 0
        while cut < len(window) - 1 and window[cut][0] <= horizon:
            cut += 1
        if cut:
            del window[:cut]
        return results

    def _update_with_error_state(self, row: Row) -> RowResult:
        """One angle row with the accelerometer's error a state (``accel_error_tau_s``).

        The state is (theta, b, e): the accelerometer row is z = theta + e + v (H = (1, 0,
        1)), any other angle row z = theta + v (H = (1, 0, 0)); v is white, of the rest
        variance ``adaptive_var_min_rad2`` for the accelerometer (its slow error is e: the
        row's own variance, std and |a| excess term, is not used) and of the row's own
        variance for the others. Coloured measurement noise by state augmentation (Bryson
        and Henrikson 1968, "Estimation using sampled data containing sequentially correlated
        noise", J. Spacecraft 5(6); Gelb, "Applied Optimal Estimation", 1974, sec 4.4): the
        gyro carries the angle over times shorter than tau, the accelerometer over longer
        ones, as VQF's low-passed inclination correction does, and theta's variance holds
        what e leaves unknown, so that the 2-sigma band is honest where the white row's
        was not (hinge-trial2 rigid: coverage 0.59 white, 0.18 low-passed but fused as
        white, 1.00 here)."""
        z, name = row.z, row.name
        (p00, p01), (_, p11) = self.P
        p02, p12, p22 = self.accel_error_cov
        on_e = 1.0 if name == "accel" else 0.0
        r = self.kinematic.adaptive_var_min_rad2 if on_e else row.r_var
        if not (math.isfinite(z) and math.isfinite(row.r_var) and row.r_var > 0.0):
            self.rejected_nonfinite += 1
            return RowResult(name, "rejected", 0.0, p00 + max(row.r_var, 0.0), 0.0, "nonfinite")
        h0, h1, h2 = p00 + on_e * p02, p01 + on_e * p12, p02 + on_e * p22  # P H^T
        s = h0 + on_e * h2 + r
        innovation = z - self.x[0] - on_e * self.accel_error
        nis = innovation * innovation / s
        if nis > row.gate_nis:
            return RowResult(name, "rejected", innovation, s, nis, "gated")
        k0, k1, k2 = h0 / s, h1 / s, h2 / s
        self.x = [self.x[0] + k0 * innovation, self.x[1] + k1 * innovation]
        self.accel_error += k2 * innovation
        # P - P H^T H P / S (the optimal gain: symmetric, and the Joseph form's equal)
        p00, p01, p11 = p00 - h0 * k0, p01 - h0 * k1, p11 - h1 * k1
        self.P = [[p00, p01], [p01, p11]]
        self.accel_error_cov = (p02 - h0 * k2, p12 - h1 * k2, p22 - h2 * k2)
        self.x_post, self.P_post = self.x, self.P
        self.adapted_var[name] = r
        return RowResult(name, "fused", innovation, s, nis)

    def output(self) -> tuple[list[float], Matrix]:
        (p00, p01), (_, p11) = self.P
        # omega = omega_gyro - b: var = var(b) + the gyro's, cov(theta, omega) = -cov(theta, b)
        return ([self.x[0], self.omega_gyro_rps - self.x[1]],
                [[p00, -p01], [-p01, p11 + self.rate_var]])


ESTIMATORS: dict[str, type[Estimator]] = {
    "rekf": REKF, "ekf": EKF, "ukf": UKF,
    "kf": ConstantVelocityKF,  # the thesis's kinematic KF: constant velocity on angle rows
    "kinematic": GyroDrivenKF,  # two IMUs, no model: the gyro drives, the accelerometer corrects
}


def make_estimator(name: str, tuning: FilterTuning, rekf: RekfTuning,
                   joint: JointParameters = NOMINAL,
                   kinematic: KinematicTuning | None = None,
                   adaptation: NoiseAdaptationSettings | None = None) -> Estimator:
    """The estimator called ``name`` (a key of ESTIMATORS) with the given tuning."""
    cls = ESTIMATORS[name]
    if cls is REKF:
        return REKF(joint=joint, tuning=tuning, rekf=rekf, adaptation=adaptation)
    if cls is GyroDrivenKF:
        return GyroDrivenKF(joint=joint, tuning=tuning, kinematic=kinematic or KinematicTuning())
    return cls(joint=joint, tuning=tuning, adaptation=adaptation)
