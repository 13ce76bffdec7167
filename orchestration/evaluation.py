"""Offline evaluation: plant, sensors, angle math and estimators in one process, simulated time.

The same model, sensor models, angle trackers, alignment and estimators as the distributed
system, run deterministically per seed and much faster than real time (``softfuse eval``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from model.parameters import NOMINAL, PSI_TO_PA
from model.sensor_geometry import accel_excess_mps2
from schemas import (
    ImuAngles,
    ImuRaw,
    Message,
    MocapAngle,
    PressureCommand,
    PressureMeasured,
    ReferenceMode,
    SimTruth,
    WireSample,
    keys,
)
from services.fusion.core import FusionCore, FusionSettings
from services.imu.angles import ImuAngleTracker
from services.lqg.control import Controller, LqgSettings
from services.valves.safety import ValveSafety, ValveSafetyConfig
from services.wire.angle import WireAngleTracker
from sim.plant import Plant, PneumaticLag
from sim.scenario import Scenario
from sim.sensors import SensorSuite, TrueState
from sim.waveforms import ScenarioReference

SENSOR_NAMES = ("accel", "gyro", "wire")
DIVERGED_DEG = 10.0


@dataclass
class ScenarioResult:
    name: str
    rmse_deg: dict[str, float]
    rmse_mocap_deg: dict[str, float]
    max_error_deg: dict[str, float]
    diverged: list[str]
    series: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)
    rejected: dict[str, int] = field(default_factory=dict)
    wire_rejected_after_s: float | None = None
    #: estimator -> row -> mean NIS of its fused updates after settle_s (about 1 if consistent)
    mean_nis: dict[str, dict[str, float]] = field(default_factory=dict)
    #: closed loop: RMSE of the true q against q_ref over [settle_s, duration_s] (else None)
    tracking_rmse_deg: float | None = None

    def as_json(self) -> dict:
        out = {
            "name": self.name,
            "rmse_deg": self.rmse_deg,
            "rmse_mocap_deg": self.rmse_mocap_deg,
            "diverged": self.diverged,
        }
        if self.tracking_rmse_deg is not None:
            out["tracking_rmse_deg"] = self.tracking_rmse_deg
        return out


#: t = 0 of a simulated recording: 2026-01-01T00:00:00Z (stamps are unsigned, and a sample's
#: jitter or its host's clock offset can put it just before t = 0)
RECORD_EPOCH_NS = 1_767_225_600_000_000_000


def _record_ns(t_s: float) -> int:
    return RECORD_EPOCH_NS + round(t_s * 1e9)


def _vec(v) -> tuple[float, float, float]:  # noqa: ANN001 - numpy or plain floats
    return (float(v[0]), float(v[1]), float(v[2]))


def _rmse_deg(t: np.ndarray, values: np.ndarray, ref_t: np.ndarray, ref: np.ndarray,
              lo: float, hi: float) -> tuple[float, float]:
    mask = (t >= lo) & (t <= hi) & (t >= ref_t[0]) & (t <= ref_t[-1])
    err = values[mask] - np.interp(t[mask], ref_t, ref)
    if err.size == 0:
        return math.nan, math.nan
    return math.degrees(math.sqrt(float(np.mean(err * err)))), math.degrees(
        float(np.max(np.abs(err)))
    )


def evaluate(
    scenario: Scenario,
    estimators: list[str],
    settings: FusionSettings | None = None,
    keep_series: bool = False,
    lqg: LqgSettings | None = None,
    record: Callable[[str, Message], None] | None = None,
) -> ScenarioResult:
    """Simulate ``scenario`` once and run every estimator on the same sensor streams.

    Open loop (input = "pressure"), the plant follows the scenario's pressure waveform. Closed
    loop (input = "angle"), the LQG controller (services.lqg) closes the loop on the first
    estimator's estimate at control_rate_hz, through the valves' safety logic; the other
    estimators run alongside on the same sensor streams.

    ``record(relative_key, message)``, if given, receives what the services would have
    published: imu/*/raw, imu/angles, wire/sample, valves/measured, valves/command (the
    regulators' set point at each pressure sample), mocap/angle and sim/truth, with t_ns the
    sample's time stamp from t = 0 at RECORD_EPOCH_NS (``sim.recording`` writes them to MCAP).
    """
    settings = settings or FusionSettings(fusion_rate_hz=scenario.fusion_rate_hz)
    truth = scenario.truth
    joint_true = NOMINAL.scaled(
        stiffness=truth.stiffness_scale, damping=truth.damping_scale, alpha=truth.alpha_scale
    )
    plant = Plant(joint_true, PneumaticLag(inflate_tau_s=truth.inflate_tau_s,
                                           deflate_tau_s=truth.deflate_tau_s))
    suite = SensorSuite(scenario, joint_true)
    imu_angles = ImuAngleTracker()
    wire_angle = WireAngleTracker(scenario.wire.radial_distance_m)
    core = FusionCore(settings=settings, estimator_names=estimators)
    reference = ScenarioReference(scenario)
    closed_loop = reference.mode == ReferenceMode.ANGLE
    controller = Controller(NOMINAL, scenario.control_rate_hz, lqg) if closed_loop else None
    valves = ValveSafety(ValveSafetyConfig(p_max_pa=scenario.p_max_psi * PSI_TO_PA))
    held_command: tuple[float, float, float] = (0.0, 0.0, 0.0)
    latest: tuple[float, float] | None = None  # the controlled estimator's newest (q, q_dot)
    tracking_sq: list[float] = []
    ref_t: list[float] = []
    ref_q: list[float] = []

    # every event, in time order: (true time, priority, kind, index)
    events: list[tuple[float, int, str, int]] = []
    for priority, (kind, model) in enumerate(suite.models().items()):
        events += [(model.stream.time_s(k), priority, kind, k) for k in range(model.stream.count)]
    tick_period = 1.0 / scenario.fusion_rate_hz
    n_ticks = int(math.floor(scenario.duration_s / tick_period)) + 1
    events += [(m * tick_period, 9, "tick", m) for m in range(n_ticks)]
    if closed_loop:
        control_period = 1.0 / scenario.control_rate_hz
        n_control = int(math.floor(scenario.duration_s / control_period)) + 1
        events += [(m * control_period, 10, "control", m) for m in range(n_control)]
    events.sort()

    truth_t: list[float] = [0.0]
    truth_q: list[float] = [0.0]
    est_t: list[float] = []
    est_q: dict[str, list[float]] = {name: [] for name in estimators}
    sensor_t: dict[str, list[float]] = {name: [] for name in SENSOR_NAMES}
    sensor_true_t: dict[str, list[float]] = {name: [] for name in SENSOR_NAMES}
    sensor_v: dict[str, list[float]] = {name: [] for name in SENSOR_NAMES}
    mocap_t: list[float] = []
    mocap_v: list[float] = []
    wire_rejections: list[float] = []
    nis_sum: dict[str, dict[str, float]] = {name: {} for name in estimators}
    nis_n: dict[str, dict[str, int]] = {name: {} for name in estimators}

    def command(t_s: float) -> tuple[float, float, float]:
        return reference.at(t_s)[3]

    def advance_to(t_s: float) -> None:
        if plant.t_s < t_s - 1e-12:
            plant.advance(t_s - plant.t_s, held_command if closed_loop else command)

    for t_s, _, kind, k in events:
        if t_s > scenario.duration_s:
            break
        advance_to(t_s)
        if truth_t[-1] < t_s:
            truth_t.append(t_s)
            truth_q.append(plant.x[0])
        qdd = plant.qdd_rps2 if kind == "imu" else math.nan  # only the IMUs feel acceleration
        state = TrueState(t_s, plant.x[0], plant.x[1], qdd, plant.pressure_pa)
        if kind == "imu":
            r = suite.imu.read(k, state)
            if r is None:
                continue
            a = imu_angles.update(r.t_stamp_s, r.accel_base_mps2, r.gyro_base_rps,
                                  r.accel_tip_mps2, r.gyro_tip_rps)
            core.add_imu(r.t_stamp_s, a.theta_accel_rad, a.theta_gyro_rad, a.omega_gyro_rps,
                         accel_excess_mps2(a.accel_norm_base_mps2, a.accel_norm_tip_mps2))
            if record is not None:
                t_ns = _record_ns(r.t_stamp_s)
                record(keys.imu_raw("base"), ImuRaw(t_ns=t_ns, seq=k, device="base",
                                                    accel_mps2=_vec(r.accel_base_mps2),
                                                    gyro_rps=_vec(r.gyro_base_rps)))
                record(keys.imu_raw("tip"), ImuRaw(t_ns=t_ns, seq=k, device="tip",
                                                   accel_mps2=_vec(r.accel_tip_mps2),
                                                   gyro_rps=_vec(r.gyro_tip_rps)))
                record(keys.IMU_ANGLES, ImuAngles(
                    t_ns=t_ns, seq=k, theta_accel_rad=float(a.theta_accel_rad),
                    theta_gyro_rad=float(a.theta_gyro_rad),
                    omega_gyro_rps=float(a.omega_gyro_rps),
                    accel_norm_base_mps2=float(a.accel_norm_base_mps2),
                    accel_norm_tip_mps2=float(a.accel_norm_tip_mps2)))
            for name, value in (("accel", a.theta_accel_rad), ("gyro", a.theta_gyro_rad)):
                sensor_t[name].append(r.t_stamp_s)
                sensor_true_t[name].append(t_s)
                sensor_v[name].append(value)
        elif kind == "wire":
            r = suite.wire.read(k, state)
            if r is None:
                continue
            theta = wire_angle.update(r.t_stamp_s, r.l1_m, r.l2_m)
            core.add_wire(r.t_stamp_s, theta)
            if record is not None:
                record(keys.WIRE_SAMPLE, WireSample(t_ns=_record_ns(r.t_stamp_s), seq=k,
                                                    l1_m=float(r.l1_m), l2_m=float(r.l2_m),
                                                    theta_wire_rad=float(theta),
                                                    raw_codes=(0, 0)))
            sensor_t["wire"].append(r.t_stamp_s)
            sensor_true_t["wire"].append(t_s)
            sensor_v["wire"].append(theta)
        elif kind == "pressure":
            r = suite.pressure.read(k, state)
            if r is not None:
                core.add_pressure(r.t_stamp_s, r.pressure_pa)
            if record is not None:
                t_ns = _record_ns(t_s)
                record(keys.VALVES_COMMAND, PressureCommand(
                    t_ns=t_ns, seq=k, pressure_pa=_vec(plant.command_pa), t_source_ns=t_ns))
                record(keys.SIM_TRUTH, SimTruth(
                    t_ns=t_ns, seq=k, theta_rad=float(plant.x[0]), omega_rps=float(plant.x[1]),
                    alpha_rps2=float(plant.qdd_rps2), pressure_pa=_vec(plant.pressure_pa),
                    command_pa=_vec(plant.command_pa)))
                if r is not None:
                    record(keys.VALVES_MEASURED, PressureMeasured(
                        t_ns=_record_ns(r.t_stamp_s), seq=k, pressure_pa=_vec(r.pressure_pa)))
        elif kind == "control":  # the lqg service on pi-high's clock, the valves on pi-low
            _, q_ref, w_ref, _ = reference.at(t_s)
            if reference.resting(t_s):
                valves.command(t_s, (0.0, 0.0, 0.0), k + 1)
            elif latest is not None:
                p_cmd = controller.step(latest[0], latest[1], q_ref, w_ref)
                valves.command(t_s, p_cmd, k + 1)
            held_command = valves.tick(t_s)
            ref_t.append(t_s)
            ref_q.append(q_ref)
            if t_s >= scenario.settle_s:
                tracking_sq.append((plant.x[0] - q_ref) ** 2)
        elif kind == "mocap":
            r = suite.mocap.read(k, state)
            if r is not None:
                mocap_t.append(r.t_stamp_s)
                mocap_v.append(r.value)
                if record is not None:
                    record(keys.MOCAP_ANGLE, MocapAngle(t_ns=_record_ns(r.t_stamp_s), seq=k,
                                                        frame=k, theta_rad=float(r.value),
                                                        tracking_valid=True))
        else:  # fusion tick on pi-high's clock
            t_est = t_s - settings.lag_s
            results = core.tick(t_est)
            if not results:
                continue
            est_t.append(t_est)
            primary = results.get(core.primary)
            if primary is not None:
                latest = (primary.x[0], primary.x[1])
            for name, res in results.items():
                est_q[name].append(res.x[0])
                if t_est >= scenario.settle_s:
                    for row in res.rows.values():
                        if row.status == "fused":
                            nis_sum[name][row.name] = nis_sum[name].get(row.name, 0.0) + row.nis
                            nis_n[name][row.name] = nis_n[name].get(row.name, 0) + 1
            wire_row = results[core.primary].rows.get("wire")
            if wire_row is not None and wire_row.status == "rejected":
                wire_rejections.append(t_est)

    lo, hi = scenario.settle_s, scenario.duration_s
    tt, tq = np.array(truth_t), np.array(truth_q)
    mt, mq = np.array(mocap_t), np.array(mocap_v)
    et = np.array(est_t)
    rmse, rmse_mocap, max_err, series = {}, {}, {}, {"truth": (tt, tq), "mocap": (mt, mq)}
    for name in estimators:
        values = np.array(est_q[name])
        rmse[name], max_err[name] = _rmse_deg(et, values, tt, tq, lo, hi)
        rmse_mocap[name], _ = _rmse_deg(et, values, mt, mq, lo, hi)
        series[name] = (et, values)
    for name in SENSOR_NAMES:
        values = np.array(sensor_v[name])
        rmse[name], max_err[name] = _rmse_deg(np.array(sensor_true_t[name]), values, tt, tq,
                                              lo, hi)
        rmse_mocap[name], _ = _rmse_deg(np.array(sensor_t[name]), values, mt, mq, lo, hi)
        series[name] = (np.array(sensor_t[name]), values)
    diverged = [n for n in estimators if not max_err[n] <= DIVERGED_DEG]
    wire_after = None
    for fault in scenario.faults:
        if fault.sensor == "wire" and fault.kind == "stuck":
            after = [t for t in wire_rejections if t >= fault.from_s]
            wire_after = (after[0] - fault.from_s) if after else None
    if closed_loop:
        series["reference"] = (np.array(ref_t), np.array(ref_q))
    tracking = (math.degrees(math.sqrt(sum(tracking_sq) / len(tracking_sq)))
                if tracking_sq else None)
    return ScenarioResult(
        tracking_rmse_deg=tracking,
        name=scenario.name,
        rmse_deg=rmse,
        rmse_mocap_deg=rmse_mocap,
        max_error_deg=max_err,
        diverged=diverged,
        series=series if keep_series else {},
        rejected=dict(core.rejected_counts),
        wire_rejected_after_s=wire_after,
        mean_nis={e: {r: nis_sum[e][r] / nis_n[e][r] for r in nis_sum[e]} for e in estimators},
    )
