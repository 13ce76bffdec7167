"""The fusion logic shared by the fusion service and ``softfuse eval``: no Zenoh inside.

Samples go into per-channel buffers (alignment.Channel); ``tick(t_est_s)`` gives every
estimator's estimate at ``t_est_s``: by default now (``FusionSettings.lag_s`` = 0), with no
wait for samples still on their way. The estimate has two parts:

* committed: every estimator advanced from the committed time to each time asked for, in
  sub-steps of at most ``max_substep_s``, each with the input held from the pressure channel
  and the measurement rows interpolated at the sub-step's end, as far as every channel has
  caught up (its newest sample is at or past it; a channel silent for ``commit_wait_s`` is
  waited for no more and is absent there). A slow tick (the thesis's 8 Hz) therefore still
  uses every sample that arrived since the last one;
* predicted: from there to ``t_est_s``, through each newer sample at its own stamp (its
  channel's rows only: the others have nothing after it to interpolate from), then on to
  ``t_est_s``; nothing of it is kept (``_tail``).

A sample that comes late (older than the committed time, e.g. after a delay longer than
``commit_wait_s``) or out of order is replayed: the next tick puts everything back to before
the first sub-step it changes and runs the sub-steps since again with it (``_history``,
``_replay``; robot_localization's smooth_lagged_data does the same with its history of filter
states), so that the estimate is the one it would have given on time. The history reaches as
far back as the learners' delay (below); a sample older than that is dropped and counted
(``late_dropped.*``). With a lag, the estimate waits that long for every channel instead.

Faults. A sample that comes with its arrival time on the fusion's clock passes its channel's
``ClockCheck`` first (a host clock that steps is detected, its samples held back and released
re-stamped with the estimated offset, or rejected; a drift is corrected). In its channel, spikes
are taken out per quantity, and each row checks its own quantity for a frozen run (the gyro
rate as surely as the accelerometer angle: a hung I2C read repeats every register, but the
integrated gyro angle beside them keeps moving); what the frozen samples were fused into before
the run was long enough to tell is undone (``_rewind``: the estimators, the rows' outages and
soft re-acquisitions and the BiasMonitor go back to before the run and the sub-steps since are
run again without it, logging nothing again). A row that is frozen or absent leaves
the update: the estimate runs on the other rows and the model, and its P grows by the process
noise. The model carries a gyro outage with the torque it was found to miss while the gyro was
fused (``ModelCorrection``); an estimator without a model carries an IMU outage on the wire as
calibrated against its IMU-fused estimate (``WireCalibration``). Steps in a sensor's bias (the
gyro's, the accelerometer's) are found from the three sensors against one another and corrected
(``BiasMonitor``). While the pressures (the model's input) are missing, stale or frozen, the
model-based estimators add the angular acceleration that an unknown input may cause to their
process noise (``input_psd_rad2_per_s3``: the pressures' own observed range through
alpha R(phi) / M(0)), so the sensors carry the estimate and its sigma says so. The learners
learn from sub-steps old enough that a freeze would have been found in them (and a rewind
drops what it undid). A row that returns after an outage of at
least ``outage_s`` is taken back softly: its variance starts at what its first innovation says
(NIS 1) and fades to its own over ``reacquire_ramp_s``, so the estimate walks back onto it
instead of jumping. Every change of a row's or the input's status, every spike and every clock
finding is an ``events`` entry, and is counted for Health (``counters``).
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import msgspec
import numpy as np

from model.discretize import predict_state
from model.dynamics import inertia
from model.parameters import NOMINAL, JointParameters
from model.sensor_geometry import accel_excess_mps2
from schemas import ImuAngles, Message, PressureMeasured, WireSample
from services.fusion.alignment import Channel, ClockCheck, ClockSettings
from services.fusion.estimators import (
    ANGLE,
    RATE,
    Estimator,
    FilterTuning,
    KinematicTuning,
    RekfTuning,
    Row,
    RowResult,
    make_estimator,
)
from services.fusion.noise_adaptation import NoiseAdaptationSettings, ProcessNoiseMatching

CHI2_1DOF_999 = 10.828  # 99.9 % of a chi-square with one degree of freedom


class SensorSettings(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """How one measurement row is used.

    Attributes
    ----------
    use : bool
        Fuse this row at all.
    std : float
        Measurement standard deviation: rad for angle rows, rad/s for rate rows.
    gate_nis : float
        Reject the row when its NIS exceeds this (inf: never).
    max_gap_s : float
        Largest gap between two samples that may be interpolated across.
    frozen_s : float
        Reject the row while its quantity has repeated exactly for this long.
    std_per_excess_rad_per_mps2 : float
        Accel row only: its std grows by this per m/s^2 that either IMU's |a| differs from g.
    spike_sigmas : float
        Take out a sample of this row's quantity that departs from both neighbours by more
        than this many robust scales of its second differences (alignment.Channel); 0: never.
    """

    use: bool = True
    std: float
    gate_nis: float = CHI2_1DOF_999
    max_gap_s: float = 0.05
    frozen_s: float = 0.25
    std_per_excess_rad_per_mps2: float = 0.0
    spike_sigmas: float = 6.0


#: a frozen IMU quantity is rejected after this: 8 samples at the imu service's 100 Hz. A live
#: BNO055 repeats one register's value now and then (its gyro's 1/16 deg/s steps are about its
#: noise), but the relative rate and the accelerometer angle combine two to four registers of
#: two chips: seven exact repeats in a row come by chance about once in 1e10 samples (years at
#: 100 Hz), while each frozen sample of a rate that the filter trusts (std 0.003 rad/s) walks
#: the angle by dt times the rate's error
IMU_FROZEN_S = 0.08

#: the shortest span committed as a sub-step of its own [s]; a shorter one waits for the next
MIN_SUBSTEP_S = 1e-6


def _default_sensors() -> dict[str, SensorSettings]:
    """The default measurement model: accelerometer and wire angles, the gyro as a rate.

    Tuned on step25 and sine25 over seeds 1-3 (a grid over process noise and the three
    standard deviations; see the estimation issue's note). The wire's std is large because its
    friction lag (about 0.1 s), not its noise, dominates its error; the gyro rate is not gated
    because it is the one row that sees fast motion without lag (its spikes are taken out in
    its channel, and a frozen rate is rejected after IMU_FROZEN_S).
    """
    return {
        "accel": SensorSettings(std=0.02, frozen_s=IMU_FROZEN_S),
        "gyro": SensorSettings(use=False, std=0.02, frozen_s=IMU_FROZEN_S),
        "gyro_rate": SensorSettings(std=0.003, gate_nis=math.inf, frozen_s=IMU_FROZEN_S),
        "wire": SensorSettings(std=0.12),
    }


class FusionSettings(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Everything the fusion needs to know; the fusion service's [params]."""

    estimator: Literal["rekf", "ekf", "ukf", "kf", "kinematic"] = "rekf"
    fusion_rate_hz: float = 100.0
    #: estimate at now - lag_s. 0: at now, every sample fused at its own stamp as it comes and
    #: the estimate predicted from the newest (late samples are replayed, module docstring);
    #: a lag waits that long for every channel's next sample before estimating
    lag_s: float = 0.0
    #: how long the committed estimate waits for a channel's next sample (at most the
    #: channel's max_gap_s: a longer wait could not bring a sample to interpolate across);
    #: a sample that comes later than this is replayed
    commit_wait_s: float = 0.05
    max_substep_s: float = 0.01
    tuning: FilterTuning = msgspec.field(default_factory=FilterTuning)
    rekf: RekfTuning = msgspec.field(default_factory=RekfTuning)
    kinematic: KinematicTuning = msgspec.field(default_factory=KinematicTuning)
    #: the process noise matched to the gyro rate's innovations (noise_adaptation)
    adaptation: NoiseAdaptationSettings = msgspec.field(default_factory=NoiseAdaptationSettings)
    #: the model the dynamic estimators predict with (table B.1, or ``softfuse sysid``'s fit)
    joint: JointParameters = NOMINAL
    sensors: dict[str, SensorSettings] = msgspec.field(default_factory=_default_sensors)
    #: the input is stale (unknown) when its newest sample is older than this
    pressure_max_gap_s: float = 0.2
    #: ... or frozen when all three pressures have repeated exactly for this long (10 samples
    #: of the valves' 100 Hz; their ADS1263 never repeats a 32-bit code by chance)
    pressure_frozen_s: float = 0.1
    pressure_spike_sigmas: float = 6.0
    #: how long the error of an unknown input persists (the chambers' lags, 0.08-0.35 s):
    #: with sigma_tau the torque the pressures' observed range may give, the unexplained
    #: acceleration is white with spectral density (sigma_tau / M(0))^2 input_correlation_s
    input_correlation_s: float = 0.1
    #: when every angle row has failed its gate for this long, the filter has lost the joint
    #: (a gate locks out the truth once the estimate is off): restart it from the measurements
    reacquire_after_s: float = 1.0
    #: a row back after an outage (frozen or absent) of at least outage_s is taken back with
    #: the variance its first innovation asks for (NIS 1), fading to its own with this time
    #: constant: the estimate walks back onto it instead of jumping
    outage_s: float = 0.2
    reacquire_ramp_s: float = 0.5
    #: the stamps against their arrival times (samples that come with one)
    clock: ClockSettings = msgspec.field(default_factory=ClockSettings)


#: measurement rows: name -> (channel, component, state index it measures)
ROWS = {
    "accel": ("imu", 0, ANGLE),
    "gyro": ("imu", 1, ANGLE),
    "gyro_rate": ("imu", 2, RATE),
    "wire": ("wire", 0, ANGLE),
}


#: what each channel's quantities are called in events: row names, or "input" (pressures)
COMPONENT_NAMES = {"imu": ("accel", "gyro", "gyro_rate", "accel_excess"), "wire": ("wire",),
                   "pressure": ("input", "input", "input")}


@dataclass
class TickResult:
    """One estimator's output at one tick."""

    t_s: float
    x: list[float]
    P: list[list[float]]
    rows: dict[str, RowResult]
    t_newest_sample_s: float


class Ewls:
    """Exponentially weighted least squares y = theta . phi, forgetting with time constant
    ``window_s``, with a ridge of ``ridge`` times each regressor's own weight (for nearly
    collinear regressors: their combination along the data is what is fixed, and used) and
    ``prior`` (per coefficient, None for none) a zero-mean prior as (noise std, prior std):
    (noise / prior)^2 added to S's diagonal, so that a coefficient the data have not yet
    excited stays near 0 with the prior's uncertainty instead of fitting noise."""

    def __init__(self, n: int, window_s: float, ridge: float = 1e-3,
                 prior: tuple[tuple[float, float] | None, ...] = ()) -> None:
        self.n_params = n
        self.window_s = window_s
        self.ridge = ridge
        self._prior = [0.0] * n
        for i, p in enumerate(prior):
            if p is not None:
                self._prior[i] = (p[0] / p[1]) ** 2
        self.s = [[0.0] * n for _ in range(n)]  # sum of w phi phi^T
        self.b = [0.0] * n  # sum of w phi y
        self.yy = 0.0  # sum of w y^2
        self.w = 0.0  # sum of w
        self.count = 0
        self._theta: list[float] | None = None

    def add(self, phi: tuple[float, ...], y: float, dt_s: float, weight: float = 1.0) -> None:
        """One sample y = theta . phi + e, after dt_s of forgetting; ``weight`` is its
        inverse noise variance relative to a sample of weight 1 (weighted least squares)."""
        keep = math.exp(-dt_s / self.window_s)
        self._theta = None
        s, b = self.s, self.b
        for i, p in enumerate(phi):
            wp = weight * p
            b[i] = keep * b[i] + wp * y
            row = s[i]
            for j, q in enumerate(phi):
                row[j] = keep * row[j] + wp * q
        self.yy = keep * self.yy + weight * y * y
        self.w = keep * self.w + weight
        self.count += 1

    def state(self) -> tuple:
        """What ``add`` changes, copied (``restore`` puts it back: a rewind)."""
        return ([row.copy() for row in self.s], self.b.copy(), self.yy, self.w, self.count,
                self._theta)

    def restore(self, state: tuple) -> None:
        s, b, self.yy, self.w, self.count, self._theta = state
        self.s, self.b = [row.copy() for row in s], b.copy()

    def theta(self) -> list[float]:
        """(S + ridge diag(S)) theta = b by Gaussian elimination with partial pivoting."""
        if self._theta is not None:
            return self._theta
        n = self.n_params
        a = [[self.s[i][j] + (self._diagonal(i) if i == j else 0.0)
              for j in range(n)] + [self.b[i]] for i in range(n)]
        for c in range(n):
            pivot = max(range(c, n), key=lambda r: abs(a[r][c]))
            a[c], a[pivot] = a[pivot], a[c]
            for r in range(c + 1, n):
                f = a[r][c] / a[c][c]
                for k in range(c, n + 1):
                    a[r][k] -= f * a[c][k]
        theta = [0.0] * n
        for r in range(n - 1, -1, -1):
            theta[r] = (a[r][n] - sum(a[r][k] * theta[k] for k in range(r + 1, n))) / a[r][r]
        self._theta = theta
        return theta

    def covariance(self) -> np.ndarray:
        """theta's covariance: the residual variance times (S + ridge)^-1 (white residuals)."""
        n = self.n_params
        a = np.array(self.s) + np.diag([self._diagonal(i) for i in range(n)])
        return self.residual_var() * np.linalg.inv(a)

    def _diagonal(self, i: int) -> float:
        return self.ridge * self.s[i][i] + self._prior[i] + 1e-12

    def residual_var(self) -> float:
        """The weighted mean square of y - theta . phi (the least-squares identity)."""
        if self.w <= 0.0:
            return math.inf
        theta = self.theta()
        return max(0.0, (self.yy - sum(t * b for t, b in zip(theta, self.b, strict=True)))
                   / self.w)


class ModelCorrection:
    """The torque the nominal model misses, learnt from the gyro while it is fused, so that the
    model carries the estimate through a gyro outage.

    While the rate row is fused, its innovation nu = omega_gyro - q_dot- is the rate change the
    model did not predict: over one step of length dt it is Gamma tau_m, tau_m the missing
    torque and Gamma = d q_dot_k+1 / d tau of the step (model.discretize, at rest). tau_m is
    regressed on phi = (1, q, q_dot, tau_u) (tau_u = alpha R(phi) u, the input's torque: a
    stiffness, damping or alpha error, and an offset) over ``window_s`` (Ewls). While the rate
    row is absent or frozen, the torque theta . phi is added to the input (as p3: R(phi)'s p3
    entry is 1). With the gyro fused nothing changes.
    """

    MIN_SAMPLES = 100  # one second of gyro at 100 Hz before it is used
    REFERENCE_STEP_S = 0.01  # a step this long has weight 1 in the fit

    def __init__(self, joint: JointParameters, window_s: float = 5.0) -> None:
        self.joint = joint
        self.fit = Ewls(4, window_s)
        self._gamma: dict[float, float] = {}

    def gamma(self, dt_s: float) -> float:
        """d q_dot_k+1 / d tau over a step dt_s, at rest [rad/s per N m]."""
        g = self._gamma.get(dt_s)
        if g is None:
            delta = 1e-3 / self.joint.alpha_nm_per_pa  # 1 mN m, as p3
            base = predict_state(0.0, 0.0, (0.0, 0.0, 0.0), dt_s, self.joint)[1]
            g = (predict_state(0.0, 0.0, (0.0, 0.0, delta), dt_s, self.joint)[1] - base) / 1e-3
            self._gamma[dt_s] = g
        return g

    def _phi(self, x: list[float], u_pa: tuple[float, float, float]) -> tuple[float, ...]:
        tau_u = self.joint.alpha_nm_per_pa * sum(
            r * p for r, p in zip(self.joint.in_plane_row, u_pa, strict=True))
        return (1.0, x[0], x[1], tau_u)

    def learn(self, x_from: list[float], u_pa: tuple[float, float, float], dt_s: float,
              innovation: float) -> None:
        """One fused rate row: its innovation after the step of dt_s from x_from under u.

        The innovation has the gyro's noise whatever the step, so tau_m = nu / Gamma has
        that noise over Gamma(dt_s): the sample is weighted by Gamma^2 (relative to a
        REFERENCE_STEP_S step). A sliver of a step (dt_s of 1e-15 s, a sub-step between two
        grid times that differ by a rounding) then counts for nothing, where unweighted its
        nu / Gamma of 1e8 N m would throw the fit, and the model the gyro outage after it
        runs on, off by orders of magnitude."""
        gamma = self.gamma(dt_s)
        if gamma == 0.0:
            return
        weight = (gamma / self.gamma(self.REFERENCE_STEP_S)) ** 2
        self.fit.add(self._phi(x_from, u_pa), innovation / gamma, dt_s, weight)

    def torque(self, x: list[float], u_pa: tuple[float, float, float]) -> float:
        """The missing torque at x under u [N m] (0 until it has learnt MIN_SAMPLES)."""
        if self.fit.count < self.MIN_SAMPLES:
            return 0.0
        phi = self._phi(x, u_pa)
        return sum(t * p for t, p in zip(self.fit.theta(), phi, strict=True))


class WireCalibration:
    """The wire angle mapped onto the IMU-fused estimate, learnt while both are fused, for
    the times the accelerometer angle is out and the wire is the only absolute angle.

    The wire reads the bend through friction: first-order lag, backlash, a scale and offset of
    its own (thesis fig 3.4); its configured std is large because with the IMU present its lag,
    not its noise, is its error. With the accelerometer, gyro rate and wire rows fused, the
    estimate's angle is regressed on (1, theta_wire, d theta_wire / dt) over ``window_s``
    (Ewls; the wire's slope over the last ``SLOPE_S``, its own, so that the row does not feed
    the filter's rate back into itself): the lag as a lead, the scale and offset as the rest.
    While the accelerometer angle is out, the wire row becomes that fit, with the fit's
    residual variance: what the wire has been worth lately, measured.
    """

    MIN_SAMPLES = 300  # three seconds at 100 Hz
    SLOPE_S = 0.1  # the wire's slope over 10 samples: its noise / 0.1 s, times the lag

    def __init__(self, window_s: float = 10.0) -> None:
        self.fit = Ewls(3, window_s)

    def learn(self, theta_wire: float, slope_rps: float, angle_rad: float, dt_s: float
              ) -> None:
        self.fit.add((1.0, theta_wire, slope_rps), angle_rad, dt_s)

    def row(self, row: Row, slope_rps: float) -> Row:
        """The wire row calibrated (unchanged until MIN_SAMPLES have been learnt)."""
        if self.fit.count < self.MIN_SAMPLES:
            return row
        c0, c1, c2 = self.fit.theta()
        var = max(self.fit.residual_var(), 1e-8)
        return Row(row.name, c0 + c1 * row.z + c2 * slope_rps, row.index, var, row.gate_nis)
class BiasMonitor:
    """Steps in a sensor's bias, found from the three sensors against one another.

    With the accelerometer angle, the gyro rate and the wire all present, g = int omega dt
    integrates the (corrected) gyro rate, and e_a = theta_accel - g and e_w = theta_wire - g
    are kept as 0.1 s means. Normally e_a is an offset plus a scale error times the angle (the
    tip's mount yaw, the gyro's scale; the angle as theta_accel, which unlike g does not
    drift with a bias) plus noise, and e_w the same plus the wire's lag (a term in omega) and
    its play (a term in the side it last moved to, tanh(omega / BACKLASH_RPS)).
    Those relations are learnt slowly (Ewls over ``learn_s``, from bins ``delay_s`` old, so
    that a fault is found before it is learnt), and the newest bins are tested against them:

    * gyro bias: the residuals of e_a and of e_w both drift, at slopes that agree (same
      sign, within half) over the newest ``drift_s``, beyond ``sigmas`` standard errors and
      ``rate_floor_rps``: g drifts against both absolute angles, so the gyro's bias moved.
      The new bias is the slope after the kink that fits the residuals best, and what is left
      of it is the slope of the residuals over the next ``refine_s`` (nothing is learnt
      meanwhile);
    * accelerometer bias: e_a's residual over the newest ``step_s`` departs from the
      ``before_s`` before it by ``sigmas`` residual deviations and ``step_floor_rad``, in
      both halves of it (a step, not a transient of the tip's acceleration), while e_w's
      departs by less than half of that.

    A step of the wire's own bias (a wire slipping on its drum) is not looked for: what is
    left of the wire's friction error after the lag and play terms wanders by 0.01-0.015 rad
    over seconds in the benchmark's sines, as much as a 1 mm slip (0.02 rad at d_r = 25 mm)
    moves it, and with its std of 0.12 rad such a slip moves the estimate by hundredths of a
    degree (sim/scenarios_faults.toml wire_bias_jump).

    Each finding corrects that row from then on (``offsets``, subtracted from its value) and
    restarts the tests (the bins since the fault began are not learnt). Without the three
    rows together the tests restart.
    """

    BIN_S = 0.1
    BACKLASH_RPS = 0.02  # the wire's play shows on the side it last moved to

    def __init__(self, learn_s: float = 30.0, delay_s: float = 3.0, drift_s: float = 2.0,
                 refine_s: float = 5.0,
                 step_s: float = 1.0, before_s: float = 2.0, sigmas: float = 6.0,
                 rate_floor_rps: float = 3e-3, step_floor_rad: float = 5e-3,
                 min_learnt_s: float = 5.0) -> None:
        self.delay_s, self.drift_s, self.step_s, self.before_s = delay_s, drift_s, step_s, before_s
        self.refine_s = refine_s
        self.sigmas = sigmas
        self.rate_floor_rps = rate_floor_rps
        self.step_floor_rad = step_floor_rad
        self.min_learnt = int(round(min_learnt_s / self.BIN_S))
        # priors: an angle scale error of 0.1 (a 25 deg mount yaw, or a 10 % gyro scale), a
        # wire lag of 0.3 s, a play of 0.02 rad (1 mm on d_r = 25 mm), against 3 mrad of noise
        self.fit_a = Ewls(2, learn_s, prior=(None, (3e-3, 0.1)))  # e_a on (1, theta_accel)
        self.fit_w = Ewls(4, learn_s, prior=(None, (3e-3, 0.1), (3e-3, 0.3), (3e-3, 0.02)))
        #: each row's correction: the value used is gain * value - offset
        self.offsets = {"accel": 0.0, "gyro_rate": 0.0, "wire": 0.0}
        self.gains = {"accel": 1.0, "gyro_rate": 1.0, "wire": 1.0}
        #: what was found: (t_s, row, size) with size in the row's unit
        self.found: list[tuple[float, str, float]] = []
        self.g = 0.0
        #: after a bias was found: its row, the relations learnt before it, residual bins
        self._tracking: tuple[str, list[float], list[float], list[tuple[float, ...]]] | None = None
        self._restart()

    def state(self) -> tuple:
        """Everything ``step`` changes, copied (``restore`` puts it back: a rewind)."""
        tracking = self._tracking
        if tracking is not None:
            tracking = (tracking[0], tracking[1], tracking[2], tracking[3].copy())
        return (self.g, self._recent.copy(), self._acc.copy(), self._bin_start,
                self.fit_a.state(), self.fit_w.state(), dict(self.offsets), dict(self.gains),
                len(self.found), tracking)

    def restore(self, state: tuple) -> None:
        (self.g, recent, acc, self._bin_start, fit_a, fit_w, offsets, gains, n_found,
         tracking) = state
        self._recent, self._acc = recent.copy(), acc.copy()
        self.fit_a.restore(fit_a)
        self.fit_w.restore(fit_w)
        self.offsets, self.gains = dict(offsets), dict(gains)
        del self.found[n_found:]
        if tracking is not None:
            tracking = (tracking[0], tracking[1], tracking[2], tracking[3].copy())
        self._tracking = tracking

    def _restart(self) -> None:
        self._recent: list[tuple[float, ...]] = []  # (t, e_a, e_w, theta_accel, omega, side)
        self._acc = [0.0] * 7
        self._bin_start: float | None = None

    def step(self, t_s: float, dt_s: float, accel: float | None, rate: float | None,
             wire: float | None) -> None:
        """One sub-step's (corrected) row values; None for a row that is not present."""
        if accel is None or rate is None or wire is None:
            if self._recent or self._bin_start is not None:
                self._restart()
            return
        self.g += rate * dt_s
        if self._bin_start is None:
            self._bin_start = t_s
        side = math.tanh(rate / self.BACKLASH_RPS)
        acc = self._acc
        for i, v in enumerate((t_s, accel - self.g, wire - self.g, accel, rate, side, 1.0)):
            acc[i] += v
        if t_s - self._bin_start < self.BIN_S - 1e-9:
            return
        n = acc[6]
        self._recent.append(tuple(v / n for v in acc[:6]))
        self._acc = [0.0] * 7
        self._bin_start = None
        recent = self._recent
        if self._tracking is not None:
            self._track(t_s, recent.pop())
            return
        delay = int(round(self.delay_s / self.BIN_S))
        while len(recent) > delay:
            b = recent.pop(0)
            self.fit_a.add((1.0, b[3]), b[1], self.BIN_S)
            self.fit_w.add((1.0, b[3], b[4], b[5]), b[2], self.BIN_S)
        if self.fit_a.count >= self.min_learnt and len(recent) >= delay:
            self._test(t_s)

    def _track(self, t_s: float, b: tuple[float, ...]) -> None:
        """A bin after a bias was found. Once refine_s of them are in, against the relations
        learnt before it: for the gyro, the slope of the residuals in t is what is left of its
        bias; for the accelerometer, their fit on (1, theta_accel) is what is left of its
        step (a bias on its axes moves the angle by an amount that varies with the angle).
        Either is corrected if it is 3 standard errors out."""
        row, ta, tw, track = self._tracking
        ra = b[1] - ta[0] - ta[1] * b[3]
        rw = b[2] - tw[0] - tw[1] * b[3] - tw[2] * b[4] - tw[3] * b[5]
        track.append((b[0], 0.5 * (ra + rw), ra, b[3]))
        if len(track) * self.BIN_S < self.refine_s - 1e-9:
            return
        self._tracking = None
        if row == "gyro_rate":
            x = np.array([p[0] for p in track])
            r = np.array([p[1] for p in track])
        else:
            x = np.array([p[3] for p in track])
            r = np.array([p[2] for p in track])
        xx = x - x.mean()
        sxx = float(xx @ xx)
        if sxx <= 0.0:
            self._restart()
            return
        slope = float(xx @ (r - r.mean())) / sxx
        resid = r - r.mean() - slope * xx
        se = math.sqrt(float(resid @ resid) / max(1, len(r) - 2) / sxx)
        if row == "gyro_rate":
            if abs(slope) > 3.0 * se:
                self._correct(t_s, "gyro_rate", -slope)
                return
        else:
            # the accelerometer's value becomes (1 - c1) v - c0: the slope only where the
            # angle moved enough to show it (3 standard errors), the mean where it is out
            c1 = slope if abs(slope) > 3.0 * se else 0.0
            c0 = float(r.mean()) - c1 * float(x.mean())
            sd_mean = math.sqrt(float(resid @ resid) / max(1, len(r) - 2) / len(r))
            if c1 != 0.0 or abs(c0) > 3.0 * sd_mean:
                self.gains["accel"] *= 1.0 - c1
                self.offsets["accel"] = self.offsets["accel"] * (1.0 - c1) + c0
                self.found.append((t_s, "accel", c0))
        self._restart()

    def corrected(self, row: str, value: float) -> float:
        """A row's value with what was found of its bias taken out."""
        gain = self.gains.get(row)
        return value if gain is None else gain * value - self.offsets[row]

    def _test(self, t_s: float) -> None:
        bins = np.array(self._recent)  # rows (t, e_a, e_w, theta_accel, omega, side)
        ta, tw = self.fit_a.theta(), self.fit_w.theta()
        t = bins[:, 0]
        phi_w = np.column_stack((np.ones(len(bins)), bins[:, 3:6]))
        phi_a = phi_w[:, :2]
        ra = bins[:, 1] - phi_a @ np.array(ta)
        rw = bins[:, 2] - phi_w @ np.array(tw)
        var_a, var_w = self.fit_a.residual_var(), self.fit_w.residual_var()
        cov_a, cov_w = self.fit_a.covariance(), self.fit_w.covariance()
        k = self.sigmas
        # gyro bias: both residuals drift alike over the newest drift_s; a relation learnt
        # from little motion is uncertain, and so is the drift it leaves, which is counted
        m = int(round(self.drift_s / self.BIN_S))
        tt = t[-m:] - t[-m:].mean()
        sxx = float(tt @ tt)
        slope_a = float(tt @ ra[-m:]) / sxx
        slope_w = float(tt @ rw[-m:]) / sxx
        ga, gw = tt @ phi_a[-m:] / sxx, tt @ phi_w[-m:] / sxx  # the regressors' own slopes
        se_a = math.sqrt(var_a / sxx + float(ga @ cov_a @ ga))
        se_w = math.sqrt(var_w / sxx + float(gw @ cov_w @ gw))
        floor = self.rate_floor_rps
        if (slope_a * slope_w > 0.0
                and abs(slope_a - slope_w) < 0.5 * max(abs(slope_a), abs(slope_w))
                and abs(slope_a) > max(k * se_a, floor) and abs(slope_w) > max(k * se_w, floor)):
            self._correct(t_s, "gyro_rate", -self._kink_slope(t, 0.5 * (ra + rw)))
            # the first estimate had a second or so of drift to go by: what is left of the
            # bias is measured over the next refine_s, against the relations learnt before
            self._tracking = ("gyro_rate", ta, tw, [])
            return
        # steps: the newest step_s against the before_s before them, with the uncertainty
        # of the relation where the regressors moved in between
        da, halves_a, dphi_a = self._step(ra, phi_a)
        dw, _, _ = self._step(rw, phi_w)
        sd_a = math.sqrt(var_a + float(dphi_a @ cov_a @ dphi_a))
        if (abs(da) > max(k * sd_a, self.step_floor_rad) and halves_a
                and abs(dw) < 0.5 * abs(da) and self._steps_not_ramps(t, ra)):
            self._correct(t_s, "accel", da)
            self._tracking = ("accel", ta, tw, [])

    def _step(self, r: np.ndarray, phi: np.ndarray) -> tuple[float, bool, np.ndarray]:
        """The newest step_s of r minus the before_s before it, whether each half of the
        newest span departs by more than 0.7 of that, and how far the regressors' mean moved
        between the two spans."""
        n_new = int(round(self.step_s / self.BIN_S))
        n_old = int(round(self.before_s / self.BIN_S))
        if len(r) < n_new + n_old:
            return 0.0, False, np.zeros(phi.shape[1])
        old = slice(len(r) - n_new - n_old, len(r) - n_new)
        base = float(r[old].mean())
        new = r[-n_new:]
        d = float(new.mean()) - base
        half = n_new // 2
        first, second = float(new[:half].mean()) - base, float(new[half:].mean()) - base
        moved = phi[-n_new:].mean(axis=0) - phi[old].mean(axis=0)
        return d, first * d > 0.49 * d * d and second * d > 0.49 * d * d, moved

    def _steps_not_ramps(self, t: np.ndarray, r: np.ndarray) -> bool:
        """Whether over the newest (step_s + before_s) r is a step (two levels) rather than a
        ramp (a relation to the angle learnt wrong, as from too little motion, leaves a ramp
        as the angle moves): the step's residual sum of squares is under half the line's."""
        n_new = int(round(self.step_s / self.BIN_S))
        n = n_new + int(round(self.before_s / self.BIN_S))
        tt, rr = t[-n:] - t[-n:].mean(), r[-n:] - r[-n:].mean()
        line = float(((rr - (tt @ rr) / (tt @ tt) * tt) ** 2).sum())
        old, new = rr[:-n_new], rr[-n_new:]
        step = float(((old - old.mean()) ** 2).sum() + ((new - new.mean()) ** 2).sum())
        return step < 0.5 * line

    @staticmethod
    def _kink_slope(t: np.ndarray, r: np.ndarray) -> float:
        """The slope after the kink (r = a + b max(0, t - t_k)) that fits r best."""
        best, best_sse = 0.0, math.inf
        for i in range(len(t) - 5):
            x = np.maximum(0.0, t - t[i])
            xm, rm = x - x.mean(), r - r.mean()
            sxx = float(xm @ xm)
            if sxx <= 0.0:
                continue
            b = float(xm @ rm) / sxx
            sse = float(((rm - b * xm) ** 2).sum())
            if sse < best_sse:
                best, best_sse = b, sse
        return best

    def _correct(self, t_s: float, row: str, size: float) -> None:
        self.offsets[row] += size
        self.found.append((t_s, row, size))
        self._restart()


def _estimator_state(est: Estimator) -> dict:
    """An estimator's attributes, with the lists and dicts among them copied (and the lists
    in such a dict: GyroDrivenKF's innovation windows): what a rewind puts back. x, P and
    the like are replaced at every step (estimators module docstring), so copying them is
    only cheap insurance."""
    return _estimator_state_copy(est.__dict__)


def _estimator_state_copy(state: dict) -> dict:
    out = {}
    for key, value in state.items():
        kind = type(value)
        if kind is list:
            value = value.copy()
        elif kind is dict:
            value = {k: v.copy() if type(v) is list else v for k, v in value.items()}
        elif kind is ProcessNoiseMatching:  # changed in place at every rate row
            value = value.copy()
        out[key] = value
    return out


@dataclass(frozen=True, slots=True)
class FusionEvent:
    """Something the fusion found, on its own clock.

    ``source`` is a row ("accel", "gyro_rate", "wire"), "input" (the pressures) or, for clock
    findings, a channel ("imu", "wire", "pressure"). ``kind``: a row's or the input's new
    status ("fused", "frozen", "absent", "gated", "nonfinite"; the input's "ok", "stale",
    "frozen", "absent"), "spike" (a sample taken out; ``t_s`` its stamp), "taken_back" (a row
    eased back in after an outage), "restarted" (``source`` an estimator whose state was no
    longer finite, put back on the measurements), or a clock check's "clock_step" (``size``
    the step, s), "clock_drift" (``size`` the drift, s/s), "released", "rejected" (``size``
    the count).
    Row statuses are the primary estimator's.
    """

    t_s: float
    source: str
    kind: str
    size: float = 0.0


@dataclass
class FusionCore:
    """Buffers plus one or more estimators run on the same aligned data."""

    settings: FusionSettings = field(default_factory=FusionSettings)
    joint: JointParameters | None = None  # None: the settings' joint
    estimator_names: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.joint is None:
            self.joint = self.settings.joint
        names = self.estimator_names or [self.settings.estimator]
        self.estimators: dict[str, Estimator] = {}
        for name in names:
            self.estimators[name] = make_estimator(name, self.settings.tuning,
                                                   self.settings.rekf, self.joint,
                                                   self.settings.kinematic,
                                                   self.settings.adaptation)
        sensors = self.settings.sensors
        gap = {
            "imu": min(sensors[r].max_gap_s for r in ("accel", "gyro", "gyro_rate")),
            "wire": sensors["wire"].max_gap_s,
        }
        spikes: dict[str, list[tuple[int, float]]] = {"imu": [], "wire": []}
        for name, (channel, component, _) in ROWS.items():
            cfg = sensors.get(name)
            if cfg is not None and cfg.use and cfg.spike_sigmas > 0.0:
                spikes[channel].append((component, cfg.spike_sigmas))

        def channel(name: str, max_gap_s: float, checked: list[tuple[int, float]]) -> Channel:
            return Channel(name, max_gap_s, spike_components=tuple(c for c, _ in checked),
                           spike_sigmas=min([s for _, s in checked], default=6.0))

        p_spike = self.settings.pressure_spike_sigmas
        self.channels = {
            "imu": channel("imu", gap["imu"], spikes["imu"]),
            "wire": channel("wire", gap["wire"], spikes["wire"]),
            "pressure": channel("pressure", self.settings.pressure_max_gap_s,
                                [(c, p_spike) for c in range(3)] if p_spike > 0.0 else []),
        }
        self.clocks = {name: ClockCheck(self.settings.clock) for name in self.channels}
        self.t_s: float | None = None  # the time the estimates refer to
        # the rows in use, grouped by channel: (name, component, state index, settings, R)
        by_channel: dict[str, list[tuple[str, int, int, SensorSettings, float]]] = {}
        for name, (channel_name, component, index) in ROWS.items():
            cfg = sensors.get(name)
            if cfg is not None and cfg.use:
                by_channel.setdefault(channel_name, []).append(
                    (name, component, index, cfg, cfg.std * cfg.std))
        self._active_rows = list(by_channel.items())
        self.t_newest_used_s = -math.inf  # the newest sample stamp any tick has fused or used
        self.rejected_counts: dict[str, int] = {name: 0 for name in ROWS}
        self.missing_input = 0
        self.unknown_input = 0  # sub-steps predicted with a missing, stale or frozen input
        self.reacquisitions = 0
        self._gated_since: dict[str, float | None] = {name: None for name in self.estimators}
        #: what the fusion found (FusionEvent), in the order found
        self.events: list[FusionEvent] = []
        self.frozen_counts: dict[str, int] = {name: 0 for name in ROWS}
        self.taken_back_counts: dict[str, int] = {name: 0 for name in ROWS}
        self._status: dict[str, str] = {}  # row or "input" -> its newest status (events)
        self._out_since: dict[str, float | None] = {name: None for name in ROWS}
        #: estimator -> row -> (time taken back, excess variance its first innovation asked)
        self._ramps: dict[str, dict[str, tuple[float, float]]] = {n: {} for n in self.estimators}
        #: per model-based estimator, what its model misses (learnt while the gyro is fused)
        self.corrections = {name: ModelCorrection(self.joint)
                            for name, est in self.estimators.items() if est.uses_input}
        #: what the learners (ModelCorrection, WireCalibration) are to learn, held back for
        #: the longest freeze window and a sample: a rewind drops what it undid, so no rewind
        #: reaches further back than this
        self._to_learn: deque = deque()
        self._learn_delay_s = max(cfg.frozen_s for cfg in sensors.values() if cfg.use) + 0.05
        #: the last committed sub-steps (t0, t1, dt, the state before it: ``_state``): what a
        #: freeze found late (``_rewind``) and a late sample (``_replay_late``) are replayed
        #: from; as many as the learners' delay spans, and 64 at least
        self._history: deque = deque(maxlen=max(64, math.ceil(
            self._learn_delay_s / self.settings.max_substep_s) + 2))
        self.rewinds = 0  # freezes undone
        self.replays = 0  # ticks that replayed late samples
        self.nonfinite_restarts = 0  # estimators put back on the measurements after a NaN
        self._t_asked_s = -math.inf  # the newest estimation time asked for (``tick``)
        #: per estimator, each row's result at the newest committed sub-step
        self._last_rows: dict[str, dict[str, RowResult]] = {n: {} for n in self.estimators}
        #: the earliest time a sample that came late changed its channel's buffer at (None:
        #: none since the last tick)
        self._replay_after: float | None = None
        #: per channel, late samples that came too late to be replayed (``_note_change``)
        self.late_dropped: dict[str, int] = {}
        #: the channels the committed estimate waits for (``_frontier``): the measurement
        #: rows', and the pressures' when an estimator's model takes the input
        self._waited = [name for name, _ in self._active_rows]
        if any(est.uses_input for est in self.estimators.values()):
            self._waited.append("pressure")
        self._bias_events: set = set()  # the BiasMonitor findings logged (once, by a replay too)
        #: steps in a sensor's bias, and the corrections that follow them
        self.bias = BiasMonitor()
        #: per estimator without a model, the wire against its IMU-fused estimate (learnt
        #: while both are fused: what carries it when the IMU is out)
        self.wire_calibrations = {name: WireCalibration()
                                  for name, est in self.estimators.items() if not est.uses_input}
        self._p_low = [math.inf] * 3  # the pressures' observed range, per chamber
        self._p_high = [-math.inf] * 3
        self._m0 = inertia(0.0, self.joint)

    # ---- input -----------------------------------------------------------------------------

    def add_imu(self, t_s: float, theta_accel: float, theta_gyro: float, omega: float,
                accel_excess_mps2: float = 0.0, t_arrival_s: float | None = None) -> None:
        """One imu/angles sample; ``accel_excess_mps2`` = max over both IMUs of ||a| - g|.

        A quantity may be NaN (missing from this sample: its row is absent). ``t_arrival_s``:
        when the sample arrived, on the fusion's clock (None: no clock check)."""
        self._admit("imu", t_s, (theta_accel, theta_gyro, omega, accel_excess_mps2),
                    t_arrival_s)

    def add_wire(self, t_s: float, theta_wire: float, t_arrival_s: float | None = None) -> None:
        self._admit("wire", t_s, (theta_wire,), t_arrival_s)

    def add_pressure(self, t_s: float, pressure_pa: tuple[float, float, float],
                     t_arrival_s: float | None = None) -> None:
        self._admit("pressure", t_s, tuple(pressure_pa), t_arrival_s)

    def _admit(self, name: str, t_s: float, value: tuple[float, ...],
               t_arrival_s: float | None) -> None:
        """Through the channel's clock check (when the arrival time is known) into it."""
        channel = self.channels[name]
        if t_arrival_s is None or not self.settings.clock.use:
            self._add_to(name, t_s, value)
            accepted = [(t_s, value)]
        else:
            check = self.clocks[name]
            seen = len(check.events)
            accepted = check.offer(t_s, t_arrival_s, value)
            for stamp, payload in accepted:
                self._add_to(name, stamp, payload)
            for event in check.events[seen:]:
                self.events.append(FusionEvent(event.t_s, name, event.kind, event.size_s))
        for stamp, component in channel.take_spikes():
            self.events.append(FusionEvent(stamp, COMPONENT_NAMES[name][component], "spike"))
        if name == "pressure":
            for _, payload in accepted:
                for i, p in enumerate(payload):
                    if p == p:
                        self._p_low[i] = min(self._p_low[i], p)
                        self._p_high[i] = max(self._p_high[i], p)

    def _add_to(self, name: str, t_s: float, value: tuple[float, ...]) -> None:
        """One sample into its channel; where it changed what a committed sub-step used (it
        came late, out of order, or decided on a spike there), a replay is noted."""
        channel = self.channels[name]
        times, values = channel.times, channel.values
        newest_before = values[-1] if times else None
        in_order = not times or t_s > times[-1]
        duplicated = channel.stats.duplicated
        channel.add(t_s, value, self._done())
        if (self.t_s is None or channel.stats.duplicated != duplicated
                or name not in self._waited):  # (the pressures, when no model takes them)
            return
        gap = channel.max_gap_s
        # a sample at c changes what is read between its neighbours, and no further from it
        # than max_gap_s (a wider pair is never interpolated across)
        if in_order:
            n = len(times)
            left = times[n - 2] if n >= 2 else -math.inf
            t_changed = max(left, t_s - gap)
            if n >= 2 and values[n - 2] is not newest_before:
                # the sample before was decided on: taken out as a spike, or a hold cleared
                left = times[n - 3] if n >= 3 else -math.inf
                t_changed = min(t_changed, max(left, times[n - 2] - gap))
        else:
            i = bisect.bisect_left(times, t_s)
            t_changed = max(times[i - 1] if i >= 1 else -math.inf, t_s - gap)
        if t_changed < self.t_s:
            self._note_change(name, t_changed)

    def _note_change(self, name: str, t_changed_s: float) -> None:
        """Channel ``name`` changed after t_changed_s, behind the committed time: replay the
        sub-steps since at the next tick, if they are all in the history and none of them
        has been learnt from yet; else the sample is dropped (``late_dropped``)."""
        history = self._history
        if not history:
            return  # nothing committed since the start
        k = None
        for i in range(len(history) - 1, -1, -1):
            if history[i][1] <= t_changed_s:
                break
            k = i
        if (k is None or history[0][0] > t_changed_s
                or history[k][1] <= self.t_s - self._learn_delay_s):
            self.late_dropped[name] = self.late_dropped.get(name, 0) + 1
            return
        if self._replay_after is None or t_changed_s < self._replay_after:
            self._replay_after = t_changed_s

    def counters(self) -> dict[str, int]:
        """What the fusion dropped, rejected or worked around so far, by name (for Health):
        per channel ``late.*`` (older than the committed estimate when they came: replayed
        into it), ``late_dropped.*`` (too late to be replayed: older than the history or than
        what the learners have learnt from; left out), ``duplicated.*``, ``out_of_order.*``
        and ``spikes.*`` samples,
        its clock check's ``clock_steps.*``, ``clock_drifting.*`` (1 once a drift is found),
        ``clock_rejected.*`` samples and its current correction (``clock_ahead_us.*``: the
        host's stamps were ahead of the fusion's clock by that much; ``clock_behind_us.*``),
        per row ``rejected.*`` updates, ``frozen.*`` freezes found and ``taken_back.*`` soft
        re-acquisitions, ticks with ``missing_input`` (no pressure yet), sub-steps with
        ``unknown_input`` (missing, stale or frozen), estimators ``reacquired`` (restarted
        after every angle row was gated out for reacquire_after_s), ticks that ``replayed``
        late samples, estimators restarted on a state that was no longer finite
        (``nonfinite_restarts``)."""
        out = {"missing_input": self.missing_input, "unknown_input": self.unknown_input,
               "reacquired": self.reacquisitions, "replayed": self.replays,
               "nonfinite_restarts": self.nonfinite_restarts}
        for name, channel in self.channels.items():
            s = channel.stats
            check = self.clocks[name]
            offset_us = round(check.offset_s * 1e6)
            out.update({f"late.{name}": s.late, f"late_dropped.{name}": self.late_dropped.get(
                            name, 0), f"duplicated.{name}": s.duplicated,
                        f"out_of_order.{name}": s.out_of_order, f"spikes.{name}": s.spikes,
                        f"clock_steps.{name}": sum(e.kind == "clock_step"
                                                   for e in check.events),
                        f"clock_drifting.{name}": int(check.drifting),
                        f"clock_rejected.{name}": check.rejected,
                        f"clock_ahead_us.{name}": max(0, -offset_us),
                        f"clock_behind_us.{name}": max(0, offset_us)})
        out.update({f"rejected.{name}": n for name, n in self.rejected_counts.items()})
        out.update({f"frozen.{name}": n for name, n in self.frozen_counts.items()})
        out.update({f"taken_back.{name}": n for name, n in self.taken_back_counts.items()})
        return out

    def add_message(self, m: Message, t_arrival_s: float | None = None) -> bool:
        """Feed one sensor message to its channel (``imu/angles``, ``wire/sample``,
        ``valves/measured``, stamped at acquisition); False for a message the fusion does not
        take. The fusion service, replay and the tests feed the core through this one door.
        ``t_arrival_s``: when it was received, on the clock the fusion ticks on (the service's
        receive time); its stamp is checked against it (alignment.ClockCheck)."""
        t_s = m.t_ns * 1e-9
        if isinstance(m, ImuAngles):
            self.add_imu(t_s, m.theta_accel_rad, m.theta_gyro_rad, m.omega_gyro_rps,
                         accel_excess_mps2(m.accel_norm_base_mps2, m.accel_norm_tip_mps2),
                         t_arrival_s)
        elif isinstance(m, WireSample):
            self.add_wire(t_s, m.theta_wire_rad, t_arrival_s)
        elif isinstance(m, PressureMeasured):
            self.add_pressure(t_s, m.pressure_pa, t_arrival_s)
        else:
            return False
        return True

    def _done(self) -> float:
        return -math.inf if self.t_s is None else self.t_s

    # ---- estimation ------------------------------------------------------------------------

    def rows_at(self, t_s: float) -> tuple[list[Row], dict[str, str], float]:
        """The rows available at t_s, why the others are missing, and the newest stamp used.

        Returns
        -------
        rows : list of Row
            The measurements to fuse.
        missing : dict
            Row name -> "absent" (no bracketing samples, or its quantity missing from them)
            or "frozen" (its quantity repeated exactly for the row's frozen_s).
        newest : float
            The newest sample stamp behind the rows.
        """
        rows = []
        missing: dict[str, str] = {}
        newest = -math.inf
        for channel_name, channel_rows in self._active_rows:
            channel = self.channels[channel_name]
            found = channel.at(t_s)
            if found is None:
                for name, *_ in channel_rows:
                    missing[name] = "absent"
                continue
            value, stamp = found
            for name, component, index, cfg, r_var in channel_rows:
                z = self.bias.corrected(name, value[component])
                if z != z:
                    missing[name] = "absent"
                    continue
                if channel.frozen_for_s(t_s, component) >= cfg.frozen_s:
                    missing[name] = "frozen"
                    continue
                newest = max(newest, stamp)
                if name == "accel" and cfg.std_per_excess_rad_per_mps2 > 0.0:
                    # the IMUs feel more than gravity: the accelerometer angle is worth less
                    extra = cfg.std_per_excess_rad_per_mps2 * value[3]
                    r_var += extra * extra
                rows.append(Row(name, z, index, r_var, cfg.gate_nis))
        return rows, missing, newest

    def _start_from(self, est: Estimator, rows: list[Row]) -> None:
        """Put an estimator on the measurements: mean angle, measured rate, initial P."""
        angles = [r.z for r in rows if r.index == ANGLE]
        rates = [r.z for r in rows if r.index == RATE]
        est.start(sum(angles) / len(angles), rates[0] if rates else 0.0)

    def _watch_gates(self, name: str, est: Estimator, t_s: float, rows: list[Row],
                     results: list[RowResult], live: bool = True) -> None:
        """Restart an estimator whose every angle row has been gated out for too long
        (counted when ``live``: not when a replay restarts it again)."""
        angle_names = [row.name for row in rows if row.index == ANGLE]
        if not angle_names or any(r.status == "fused" for r in results
                                  if r.name in angle_names):
            self._gated_since[name] = None
            return
        since = self._gated_since[name]
        if since is None:
            self._gated_since[name] = t_s
        elif t_s - since >= self.settings.reacquire_after_s:
            self._start_from(est, rows)
            self._gated_since[name] = None
            self._ramps[name].clear()
            self.reacquisitions += live

    def _catch_nonfinite(self, name: str, est: Estimator, t_s: float, rows: list[Row],
                         live: bool) -> None:
        """A safety net: an estimator whose state or covariance is no longer finite (an
        overflow no input should reach) is put back to before this sub-step and started on
        the measurements' angle and rate if there are any; counted (``nonfinite_restarts``)
        and an event ("restarted"), so that what is published stays a number and the fault
        is seen, where a NaN would fail the service on its next estimate."""
        # on the estimator's own x and P (every one has them; output() builds new lists in the
        # kinematic one, on every sub-step): finite there, its output is finite too
        x, p = est.x, est.P
        if all(math.isfinite(v) for v in x) and all(math.isfinite(v) for r in p for v in r):
            return
        est.__dict__.update(_estimator_state_copy(self._history[-1][3][0][name]))
        if any(r.index == ANGLE for r in rows):
            self._start_from(est, rows)
        self._ramps[name].clear()
        if live:
            self.nonfinite_restarts += 1
            self.events.append(FusionEvent(t_s, name, "restarted"))

    def _input_at(self, t_s: float, count: bool = True) -> tuple[tuple[float, float, float], str]:
        """The input held at t_s and its status: "ok", "absent" (none yet, counted when
        ``count``), "stale" (older than pressure_max_gap_s) or "frozen" (all three repeated
        for pressure_frozen_s)."""
        channel = self.channels["pressure"]
        found = channel.latest_before(t_s)
        if found is None:
            self.missing_input += count
            return (0.0, 0.0, 0.0), "absent"
        value, stamp = found
        u = (value[0], value[1], value[2])
        if t_s - stamp > self.settings.pressure_max_gap_s:
            return u, "stale"
        if (channel.frozen_for_s(t_s) >= self.settings.pressure_frozen_s
                and channel.run_froze_moving):
            # (a set point the chambers have reached: a noise-free simulated monitor settles
            # exactly on it, by rounding; a stuck reading stops while the pressures move)
            return u, "frozen"
        return u, "ok"

    def input_psd_rad2_per_s3(self) -> float:
        """The white angular acceleration an unknown input may cause: the torque of half the
        pressures' observed range through alpha R(phi) (eq 3.2-3.3), over M(0), squared,
        times input_correlation_s."""
        var = 0.0
        for r, low, high in zip(self.joint.in_plane_row, self._p_low, self._p_high,
                                strict=True):
            if high >= low:
                var += (r * 0.5 * (high - low)) ** 2
        sigma_qdd = self.joint.alpha_nm_per_pa * math.sqrt(var) / self._m0
        return sigma_qdd * sigma_qdd * self.settings.input_correlation_s

    def _wire_slope(self, t_s: float) -> float | None:
        """The wire angle's slope over the last WireCalibration.SLOPE_S [rad/s], or None."""
        span = WireCalibration.SLOPE_S
        now, before = self.channels["wire"].at(t_s), self.channels["wire"].at(t_s - span)
        if now is None or before is None:
            return None
        slope = (now[0][0] - before[0][0]) / span
        return slope if slope == slope else None

    def _status_change(self, source: str, status: str, t_s: float) -> None:
        if self._status.get(source) != status:
            self._status[source] = status
            self.events.append(FusionEvent(t_s, source, status))
            if status == "frozen" and source in self.frozen_counts:
                self.frozen_counts[source] += 1

    def _eased(self, name: str, est: Estimator, rows: list[Row], t_s: float,
               returning: list[str], live: bool = True) -> list[Row]:
        """The rows with the soft re-acquisition of FusionSettings.outage_s applied: a row
        back after an outage starts with the variance its first innovation asks for (NIS 1),
        which fades to its own with time constant reacquire_ramp_s (counted and logged when
        ``live``: not when a replay takes it back again)."""
        ramps = self._ramps[name]
        if not ramps and not returning:
            return rows
        x, p = est.x, est.P
        out = []
        tau = self.settings.reacquire_ramp_s
        for row in rows:
            if row.name in returning:
                nu = row.z - x[row.index]
                excess = nu * nu - p[row.index][row.index] - row.r_var
                if excess > 0.0 and tau > 0.0:
                    ramps[row.name] = (t_s, excess)
                    if live and name == self.primary:
                        self.taken_back_counts[row.name] += 1
                        self.events.append(FusionEvent(t_s, row.name, "taken_back"))
            ramp = ramps.get(row.name)
            if ramp is not None:
                age = t_s - ramp[0]
                if age > 5.0 * tau:
                    del ramps[row.name]
                else:
                    row = Row(row.name, row.z, row.index,
                              row.r_var + ramp[1] * math.exp(-age / tau), row.gate_nis,
                              adapt=False)
            out.append(row)
        return out

    # ---- state, rewinds and replays ------------------------------------------------------

    def _state(self) -> tuple:
        """What a committed sub-step changes that the estimate depends on, copied: each
        estimator's attributes (``_estimator_state``), the rows' outages and soft
        re-acquisitions, the gate watch and the BiasMonitor. The learners are not in it:
        they learn ``_learn_delay_s`` late, and no rewind reaches further back."""
        return ({name: _estimator_state(est) for name, est in self.estimators.items()},
                dict(self._out_since), {name: dict(r) for name, r in self._ramps.items()},
                dict(self._gated_since), self.bias.state())

    def _restore(self, state: tuple) -> None:
        estimators, out_since, ramps, gated_since, bias = state
        for name, est in self.estimators.items():
            est.__dict__.update(_estimator_state_copy(estimators[name]))
        self._out_since = dict(out_since)
        self._ramps = {name: dict(r) for name, r in ramps.items()}
        self._gated_since = dict(gated_since)
        self.bias.restore(bias)

    def _replay(self, k: int) -> None:
        """Put everything back to before history[k] and run the sub-steps since then again
        on the channels as they are now (what the learners were to learn from them is
        dropped, and queued again by the replay). A replay logs no status, event or count
        again: those were found when they were found."""
        history = self._history
        self._restore(history[k][3])
        undone = history[k][0]
        self._to_learn = deque(item for item in self._to_learn if item[0] <= undone)
        steps = [history[i][:3] for i in range(k, len(history))]
        for _ in steps:
            history.pop()
        scratch: dict[str, dict[str, RowResult]] = {name: {} for name in self.estimators}
        for t0, t1, dt in steps:
            self._substep(t0, t1, dt, scratch, live=False)
        # the rows as the replay left them are the newest committed ones: a tick publishes
        # these (a row the steps after the replay fuse again is overwritten there)
        for name, rows in scratch.items():
            self._last_rows[name].update(rows)

    def _rewind(self, rows: list[str]) -> None:
        """Undo what the frozen runs of ``rows`` were fused into: put every estimator back to
        before the first sub-step that used a repeated value (the run's first sample is the
        last real one) and run the sub-steps since then again without them (rows_at now finds
        them frozen there too)."""
        since = min(self.channels[ROWS[r][0]].component_since_s[ROWS[r][1]] for r in rows)
        k = next((i for i, h in enumerate(self._history) if h[1] > since), None)
        if k is None:
            return
        self._replay(k)
        self.rewinds += 1

    def _replay_late(self) -> None:
        """Replay the sub-steps that samples which came late or out of order since the last
        tick would have changed (``_note_change``), now with them: the estimate is then the
        one those samples would have given on time (robot_localization's smooth_lagged_data:
        a history of states, reverted to before a late measurement and run forward again)."""
        t_changed, self._replay_after = self._replay_after, None
        k = next((i for i, h in enumerate(self._history) if h[1] > t_changed), None)
        if k is not None:
            self._replay(k)
            self.replays += 1

    # ---- estimation ------------------------------------------------------------------------

    def _frontier(self, t_est_s: float) -> float:
        """How far the estimate can be committed at t_est_s: up to every waited channel's
        newest sample (what is read up to there will not change), except a channel silent for
        longer than commit_wait_s (or its max_gap_s), which is absent from then on and waited
        for no more; a channel that has never sent anything is not waited for."""
        frontier = t_est_s
        wait = self.settings.commit_wait_s
        for name in self._waited:
            channel = self.channels[name]
            if not channel.times:
                continue
            newest = channel.times[-1]
            if t_est_s - newest <= min(wait, channel.max_gap_s):
                frontier = min(frontier, newest)
        return frontier

    def _substep(self, t0: float, t1: float, dt: float,
                 last_rows: dict[str, dict[str, RowResult]], live: bool) -> float:
        """One committed sub-step from t0 to t1: the input held at t0, every estimator
        predicted and updated with the rows at t1, the learners queued, the BiasMonitor
        stepped. ``live``: the first time (statuses, events and counts; a freeze found here
        is undone first), else a replay. Returns the newest sample stamp behind its rows."""
        u, input_status = self._input_at(t0, count=live)
        input_psd = 0.0
        if input_status != "ok":
            self.unknown_input += live
            input_psd = self.input_psd_rad2_per_s3()
        if live:
            self._status_change("input", input_status, t0)
        rows, missing, stamp = self.rows_at(t1)
        if live:
            newly_frozen = [r for r, why in missing.items()
                            if why == "frozen" and self._status.get(r) != "frozen"]
            if newly_frozen:
                self._rewind(newly_frozen)
                rows, missing, stamp = self.rows_at(t1)  # the replay may have found a bias
        self._history.append((t0, t1, dt, self._state()))
        returning = []
        for row in rows:
            since = self._out_since[row.name]
            if since is not None:
                self._out_since[row.name] = None
                if t1 - since >= self.settings.outage_s:
                    returning.append(row.name)
        for row_name in missing:
            if self._out_since[row_name] is None:
                self._out_since[row_name] = t1
        rate_row = next((r for r in rows if r.name == "gyro_rate"), None)
        wire_row = next((r for r in rows if r.name == "wire"), None)
        wire_alone = "accel" in missing and "gyro_rate" in missing
        wire_slope = (self._wire_slope(t1) if wire_row is not None and self.wire_calibrations
                      else None)
        by_name = {r.name: r.z for r in rows}
        found = len(self.bias.found)
        self.bias.step(t1, dt, by_name.get("accel"), by_name.get("gyro_rate"),
                       by_name.get("wire"))
        for t_found, row_name, size in self.bias.found[found:]:
            event = FusionEvent(t_found, row_name, "bias", size)
            if event not in self._bias_events:  # (a replay finds it again)
                self._bias_events.add(event)
                self.events.append(event)
        for name, est in self.estimators.items():
            est.input_psd_rad2_per_s3 = input_psd
            correction = self.corrections.get(name)
            x_before, u_est = est.x, u
            if correction is not None and rate_row is None:
                # the gyro is out: the model carries the rate, with what it learnt
                extra = correction.torque(x_before, u) / self.joint.alpha_nm_per_pa
                u_est = (u[0], u[1], u[2] + extra)
            est.predict(u_est, dt, rows)
            if correction is not None and rate_row is not None:
                rate_innovation = rate_row.z - est.x[1]  # against the prior
            rows_est = rows
            if wire_alone and not est.uses_input and wire_slope is not None:
                # no IMU and no model: the wire, as calibrated against the IMU, is all
                calibrated = self.wire_calibrations[name].row(wire_row, wire_slope)
                rows_est = [calibrated if r is wire_row else r for r in rows]
            row_results = est.update(self._eased(name, est, rows_est, t1, returning, live))
            fused = set()
            for result in row_results:
                last_rows[name][result.name] = result
                if result.status == "fused":
                    fused.add(result.name)
            if (correction is not None and "gyro_rate" in fused and input_status == "ok"
                    and "gyro_rate" not in self._ramps[name]):
                self._to_learn.append((t1, correction.learn, (x_before, u, dt,
                                                              rate_innovation)))
            if (not est.uses_input and {"accel", "gyro_rate", "wire"} <= fused
                    and not self._ramps[name] and wire_slope is not None):
                self._to_learn.append((t1, self.wire_calibrations[name].learn,
                                       (wire_row.z, wire_slope, est.output()[0][0], dt)))
            self._watch_gates(name, est, t1, rows, row_results, live)
            self._catch_nonfinite(name, est, t1, rows, live)
            for row_name, why in missing.items():
                status = "rejected" if why == "frozen" else "absent"
                last_rows[name][row_name] = RowResult(row_name, status, 0.0, 0.0, 0.0, why)
        if live:
            for row_name, result in last_rows[self.primary].items():
                reason = "fused" if result.status == "fused" else result.reason or result.status
                self._status_change(row_name, reason, t1)
        # learn from what is old enough that a freeze would have been found in it
        to_learn = self._to_learn
        while to_learn and to_learn[0][0] <= t1 - self._learn_delay_s:
            _, learn, args = to_learn.popleft()
            learn(*args)
        return stamp

    def _commit(self, t_s: float, last_rows: dict[str, dict[str, RowResult]]) -> float:
        """Advance every estimator from the committed time to t_s in sub-steps of at most
        max_substep_s; returns the newest sample stamp behind them."""
        span = t_s - self.t_s
        n = max(1, math.ceil(span / self.settings.max_substep_s - 1e-9))
        dt = span / n
        newest = -math.inf
        for j in range(n):
            t0 = self.t_s + j * dt
            newest = max(newest, self._substep(t0, t0 + dt, dt, last_rows, live=True))
        self.t_s = t_s
        return newest

    def _tail_steps(self, t_est_s: float, interpolated: bool
                    ) -> list[tuple[float, list[Row], float]]:
        """From the committed time to t_est_s: (end, rows, newest stamp behind them) per
        step, no step longer than max_substep_s. ``interpolated``: every row read at each
        end, as a committed sub-step reads them; else a step ends at every newer sample of a
        measurement channel with that channel's rows at its own stamp (the others have
        nothing to interpolate from yet), then on to t_est_s."""
        t_c = self.t_s
        max_dt = self.settings.max_substep_s
        if interpolated:
            n = max(1, math.ceil((t_est_s - t_c) / max_dt - 1e-9))
            out = []
            for j in range(1, n + 1):
                t1 = t_est_s if j == n else t_c + j * (t_est_s - t_c) / n
                rows, _, stamp = self.rows_at(t1)
                out.append((t1, rows, stamp))
            return out
        at: dict[float, set[str]] = {}
        for name, _ in self._active_rows:
            times = self.channels[name].times
            for i in range(bisect.bisect_right(times, t_c), len(times)):
                if times[i] > t_est_s:
                    break
                at.setdefault(times[i], set()).add(name)
        ends = sorted(at)
        if not ends or ends[-1] < t_est_s:
            ends.append(t_est_s)
        steps: list[tuple[float, list[Row], float]] = []
        t0 = t_c
        for t1 in ends:
            n = math.ceil((t1 - t0) / max_dt - 1e-9)
            for j in range(1, n):
                steps.append((t0 + j * (t1 - t0) / n, [], -math.inf))
            channels = at.get(t1)
            rows = []
            if channels:
                rows = [r for r in self.rows_at(t1)[0] if ROWS[r.name][0] in channels]
            steps.append((t1, rows, t1 if rows else -math.inf))
            t0 = t1
        return steps

    def _tail(self, t_est_s: float, interpolated: bool
              ) -> tuple[dict[str, tuple[list[float], list]], dict[str, dict[str, RowResult]],
                         float]:
        """Every estimator's estimate at t_est_s, predicted from the committed one through the
        samples newer than it (``_tail_steps``), what became of each row fused there, and the
        newest stamp behind them; nothing of it stays (the committed state is put back: these
        samples are committed, interpolated on the grid, once every channel has caught up)."""
        results: dict[str, dict[str, RowResult]] = {name: {} for name in self.estimators}
        saved = ({name: _estimator_state(est) for name, est in self.estimators.items()},
                 {name: dict(r) for name, r in self._ramps.items()})
        gyro_out = self._out_since["gyro_rate"] is not None
        imu_out = gyro_out and self._out_since["accel"] is not None
        newest = -math.inf
        t0 = self.t_s
        for t1, rows, stamp in self._tail_steps(t_est_s, interpolated):
            dt = t1 - t0
            u, input_status = self._input_at(t0, count=False)
            input_psd = self.input_psd_rad2_per_s3() if input_status != "ok" else 0.0
            wire_row = next((r for r in rows if r.name == "wire"), None)
            wire_slope = (self._wire_slope(t1) if wire_row is not None and imu_out
                          and self.wire_calibrations else None)
            newest = max(newest, stamp)
            for name, est in self.estimators.items():
                est.input_psd_rad2_per_s3 = input_psd
                correction = self.corrections.get(name)
                u_est = u
                if correction is not None and gyro_out:
                    extra = correction.torque(est.x, u) / self.joint.alpha_nm_per_pa
                    u_est = (u[0], u[1], u[2] + extra)
                est.predict(u_est, dt, rows)
                if not rows:
                    continue
                rows_est = rows
                if wire_slope is not None and not est.uses_input:
                    calibrated = self.wire_calibrations[name].row(wire_row, wire_slope)
                    rows_est = [calibrated if r is wire_row else r for r in rows]
                # the steps to now are as short as the stamps make them and are undone after:
                # they do not teach the noise adaptation (a 0.1 ms step would make one
                # innovation count as a window's)
                rows_est = [dataclasses.replace(r, adapt=False) for r in rows_est]
                for result in est.update(self._eased(name, est, rows_est, t1, [], live=False)):
                    results[name][result.name] = result
            t0 = t1
        out = {name: est.output() for name, est in self.estimators.items()}
        for name, est in self.estimators.items():
            est.__dict__.update(saved[0][name])
        self._ramps = saved[1]
        return out, results, newest

    def tick(self, t_est_s: float) -> dict[str, TickResult]:
        """Every estimator's estimate at t_est_s; returns their results (empty before the
        start, and for a time not after the last asked for).

        The estimate is committed (every sub-step as the module docstring says, on the grid
        of the times asked for) as far as every channel has caught up (``_frontier``), and
        predicted on from there through the newer samples (``_tail``). A tick first replays
        what samples that came late changed (``_replay_late``)."""
        if self.t_s is None:
            t_start = min(t_est_s, self._frontier(t_est_s))
            rows, _, _ = self.rows_at(t_start)
            angles = [r.z for r in rows if r.index == ANGLE]
            if not angles:
                return {}  # wait for a first angle: a filter started far off gates out the truth
            for est in self.estimators.values():
                self._start_from(est, rows)
            self.t_s = t_start
            return {}
        if t_est_s <= max(self._t_asked_s, self.t_s):
            return {}
        self._t_asked_s = t_est_s
        if self._replay_after is not None:
            self._replay_late()
        frontier = self._frontier(t_est_s)
        last_rows = self._last_rows
        # a tick with no sample (every channel gone quiet) predicts from the older ones: the
        # newest sample behind the estimate is still the newest ever used, and it ages
        newest = self.t_newest_used_s
        # committed on the grid of max_substep_s, whenever the ticks come (a row is fused once
        # per sub-step: sub-steps at the ticks' times would weigh the rows by the tick rate)
        limit = min(t_est_s, frontier)
        step = self.settings.max_substep_s
        target = min(limit, math.floor(limit / step + 1e-9) * step)
        # (a frontier a rounding short of a grid time leaves a sliver to the next one: not a
        # sub-step of its own, whose rows would be fused twice in 1e-15 s)
        if target > self.t_s + MIN_SUBSTEP_S:
            newest = max(newest, self._commit(target, last_rows))
        outputs, tail_rows = None, None
        if t_est_s > self.t_s:
            # every channel has caught up with t_est_s (a lag, or offline): read there as
            # the committed sub-steps do; else through the newer samples at their stamps
            outputs, tail_rows, tail_newest = self._tail(t_est_s,
                                                         interpolated=frontier >= t_est_s)
            newest = max(newest, tail_newest)
        self.t_newest_used_s = newest
        results: dict[str, TickResult] = {}
        for name, est in self.estimators.items():
            # each row as the newest step that had it left it: committed, or predicted on
            rows_now = dict(last_rows[name])
            if tail_rows is not None:
                rows_now.update(tail_rows[name])
            if name == self.primary:
                for row_name, result in rows_now.items():
                    if result.status == "rejected":
                        self.rejected_counts[row_name] += 1
            x, p = outputs[name] if outputs is not None else est.output()
            # the estimators assign new lists at every step: these stay as they are
            results[name] = TickResult(t_est_s, x, p, rows_now, newest)
        return results

    @property
    def primary(self) -> str:
        return next(iter(self.estimators))
