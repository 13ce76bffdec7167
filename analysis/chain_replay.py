"""``softfuse replay --fast --robot-file``: an arm's chain fusion re-run offline on a recording
and scored per segment (issue 17).

``replay_arm(path, robot)`` reads a recording (recording.mcap_file.read_recording) of an arm of
the robot file's N segments and

* re-runs services.fusion.chain_estimator.ChainEstimator (the robot file's arm, the chain
  fusion service's settings: ``ChainFusionParams().estimator``) on the recorded sensor streams
  as the chain fusion service takes them: ``imu/{device}/raw`` grouped into reading rounds by
  ``t_ns`` (services.fusion.chain_service.RoundAssembler and imu_rows, the service's own),
  ``segment/{j}/wire`` the same way, each segment's newest ``segment/{j}/valves/applied`` (or
  ``measured``, for ``pressure_input = "chamber"``) as one (N, 3) input; every message in
  acquisition-time order (``t_ns``; at a tie the IMUs, the wires, then the valves), and an
  estimate at every tick of the fusion's estimate rate (the recorded ``chain/estimate``'s,
  else the service's default), after every message stamped at or before it, as
  analysis.chain_eval.run_estimator feeds its readings;
* scores that replayed estimate, the recorded live ``chain/estimate`` and, with wires and IMUs
  recorded, analysis.chain_eval's single-sensor baselines (wires alone, accelerometers alone)
  against the recording's truth, ``sim/chain_truth``, with analysis.chain_eval.score (per
  segment the bend and direction RMSE, the direction only where the true bend exceeds 5 deg,
  the bend's 2 sigma coverage; the tip's RMSE), after ``settle_s`` and within the truth's span.

Times are seconds from the experiment's t = 0: the first ``sim/chain_truth`` (the simulated
world publishes its t = 0 first), else the first sensor message. A recording without truth is
replayed and reported without scores (each estimate's mean bend sigma, the samples counted,
how far the replayed estimate is from the live one).

May import everything below analysis/ (services.fusion's pure classes, sim's readings).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from analysis.chain_baselines import accel_baseline
from analysis.chain_eval import (
    BASELINE_EVERY,
    TIP_EVERY,
    real_time_factor,
    score,
    wire_baseline,
)
from analysis.chain_eval_command import strict_json
from recording.mcap_file import RecordingError, read_recording
from schemas import (
    ChainEstimate,
    ImuRaw,
    Message,
    PressureCommand,
    PressureMeasured,
    SegmentWires,
    SimChainTruth,
    keys,
)
from services.fusion.chain_estimator import ChainEstimator, ChainFusionSettings
from services.fusion.chain_service import (
    ArmInput,
    ChainFusionParams,
    RoundAssembler,
    imu_rows,
)
from services.runtime.robot_file import Robot
from sim.chain_plant import tip_positions_m
from sim.chain_scenario import OpenLoopRun
from sim.chain_sensors import ChainImuReading, ChainWireReading

#: scores start this long after t = 0 [s] (sim/scenarios_arm.toml's settle_s)
SETTLE_S = 2.0
#: the estimates' sources, as the result names them
SOURCES = ("replayed", "live")
_NS = 1e-9
#: the order of the sensor kinds at a tie of stamps (run_estimator's: the IMUs first)
_IMU, _WIRE, _VALVES = 0, 1, 2


def arm_evidence(path: str | Path) -> str | None:
    """The first key of a recording that only an arm publishes (``segment/{j}/...``,
    ``chain/...``, ``sim/chain_truth``, ``imu/end{j}/raw``), or None: a planar robot's."""
    for r in read_recording(path):
        relative = keys.relative_key(r.key)
        if (relative.startswith((f"{keys.SEGMENT_ROOT}/", "chain/"))
                or relative == keys.SIM_CHAIN_TRUTH
                or isinstance(r.message, ImuRaw) and r.message.device.startswith("end")):
            return relative
    return None


@dataclass
class ArmStreams:
    """What an arm's recording holds, on the experiment's time (seconds from ``t0_ns``).

    Attributes
    ----------
    sensors : list of (int, int, str, Message)
        (t_ns, tie order, key, message) of every IMU, wire and valve message the fusion takes,
        sorted.
    truth_t_s : (T,) ndarray; truth_q_rad, truth_qd_rad_per_s : (T, 2N) ndarray
        sim/chain_truth's bending components (Dx, Dy per segment, base first) and their
        rates; T = 0: none.
    live_t_s : (L,) ndarray; live_q_rad : (L, 2N); live_sigma_rad : (L, N)
        The recorded chain/estimate's bending components and bend sigmas.
    counts : dict of str to int
        Messages per kind (imu, wire, valves, truth, live_estimate).
    duration_s : float
        From the first sensor message's stamp to the last's [s] (what a replay covers).
    """

    t0_ns: int
    sensors: list[tuple[int, int, str, Message]]
    truth_t_s: np.ndarray
    truth_q_rad: np.ndarray
    truth_qd_rad_per_s: np.ndarray
    live_t_s: np.ndarray
    live_q_rad: np.ndarray
    live_sigma_rad: np.ndarray
    counts: dict[str, int]
    duration_s: float


def _bends(segments: list) -> list[float]:
    return [c for s in segments for c in (s.bend_x_rad, s.bend_y_rad)]


def _rates(segments: list) -> list[float]:
    return [c for s in segments for c in (s.rate_x_rps, s.rate_y_rps)]


def read_arm_recording(path: str | Path, robot: Robot,
                       settings: ChainFusionSettings) -> ArmStreams:
    """An arm recording's streams for ``robot`` (its N segments).

    Raises
    ------
    RecordingError
        No messages, no arm streams (a planar robot's recording), or an arm of another number
        of segments than the robot file's (named with the keys that say so).
    """
    n = robot.chain.n_segments
    rows = imu_rows(n)
    valves = "measured" if settings.pressure_input == "chamber" else "applied"
    sensors, truth, live = [], [], []
    counts = dict.fromkeys(("imu", "wire", "valves", "truth", "live_estimate"), 0)
    seen: dict[int, str] = {}    # segment numbers the recording names -> a key naming it
    first_ns = None
    for r in read_recording(path):
        m, relative = r.message, keys.relative_key(r.key)
        first_ns = m.t_ns if first_ns is None else min(first_ns, m.t_ns)
        if isinstance(m, ImuRaw):
            if m.device.startswith("end") and m.device[3:].isdigit():
                seen.setdefault(int(m.device[3:]), relative)
            if m.device in rows:
                sensors.append((m.t_ns, _IMU, relative, m))
                counts["imu"] += 1
        elif isinstance(m, SegmentWires | PressureCommand | PressureMeasured):
            j = keys.segment_of(relative)
            if j is None:
                continue    # the planar robot's wire/sample, valves/*
            seen.setdefault(j, relative)
            if isinstance(m, SegmentWires):
                sensors.append((m.t_ns, _WIRE, relative, m))
                counts["wire"] += 1
            elif relative == keys.segment_valves(j, valves):
                sensors.append((m.t_ns, _VALVES, relative, m))
                counts["valves"] += 1
        elif isinstance(m, SimChainTruth | ChainEstimate):
            seen.setdefault(len(m.segments), relative)
            if isinstance(m, SimChainTruth):
                truth.append((m.t_ns, _bends(m.segments), _rates(m.segments)))
                counts["truth"] += 1
            else:
                live.append((m.t_ns, _bends(m.segments),
                             [s.bend_sigma_rad for s in m.segments]))
                counts["live_estimate"] += 1
    if first_ns is None:
        raise RecordingError(f"{path}: no messages")
    if not seen:
        raise RecordingError(
            f"{path}: no arm streams (imu/end{{j}}/raw, segment/{{j}}/wire, chain/estimate, "
            "sim/chain_truth): a recording of the planar robot? Replay it without --robot-file")
    if max(seen) != n:
        j = max(seen)
        raise RecordingError(
            f"{path}: the recorded arm has {j} segments ({seen[j]}), the robot file "
            f"{robot.name} ({robot.source}) has {n}")
    sensors.sort(key=lambda e: e[:3])
    truth.sort(key=lambda e: e[0])
    live.sort(key=lambda e: e[0])
    t0_ns = truth[0][0] if truth else (sensors[0][0] if sensors else first_ns)
    width = 2 * n
    return ArmStreams(
        t0_ns=t0_ns, sensors=sensors,
        truth_t_s=np.array([(t - t0_ns) * _NS for t, _, _ in truth]),
        truth_q_rad=np.array([q for _, q, _ in truth]).reshape(-1, width),
        truth_qd_rad_per_s=np.array([qd for _, _, qd in truth]).reshape(-1, width),
        live_t_s=np.array([(t - t0_ns) * _NS for t, _, _ in live]),
        live_q_rad=np.array([q for _, q, _ in live]).reshape(-1, width),
        live_sigma_rad=np.array([s for _, _, s in live]).reshape(-1, n),
        counts=counts,
        duration_s=(sensors[-1][0] - sensors[0][0]) * _NS if sensors else 0.0)


@dataclass
class FusedArm:
    """The chain fusion re-run on a recording: ticks (T,), q (T, 2N), bend sigma (T, N), the
    estimator's (wall, CPU) seconds, the estimator, and the complete rounds it was offered
    (the baselines' readings; a round missing a device is the estimator's alone)."""

    t_s: np.ndarray
    q_rad: np.ndarray
    sigma_rad: np.ndarray
    seconds: tuple[float, float]
    estimator: ChainEstimator
    imu: list[ChainImuReading] = field(default_factory=list)
    wire: list[ChainWireReading] = field(default_factory=list)
    partial_rounds: dict[str, int] = field(default_factory=dict)


def fuse_arm(streams: ArmStreams, robot: Robot, settings: ChainFusionSettings,
             rate_hz: float, round_wait_s: float = ChainFusionParams().round_wait_s) -> FusedArm:
    """ChainEstimator on the streams (the module's docstring), an estimate every 1 / rate_hz
    from the first IMU or wire round on, until the last sensor message."""
    n = robot.chain.n_segments
    est = ChainEstimator(robot.chain, robot.lags, settings)
    rows = imu_rows(n)
    t0 = streams.t0_ns
    imus: list[ChainImuReading] = []
    wires: list[ChainWireReading] = []

    def offer_imu(t_s: float, r: np.ndarray) -> None:
        est.offer_imu(t_s, r[:, :3], r[:, 3:])
        if np.isfinite(r).all():
            imus.append(ChainImuReading(t_s, r[:, :3].copy(), r[:, 3:].copy()))

    def offer_wire(t_s: float, r: np.ndarray) -> None:
        est.offer_wire(t_s, r)
        if np.isfinite(r).all():
            wires.append(ChainWireReading(t_s, r.copy()))

    # the service's assemblers (which take stamps > 0), on stamps from just before the first
    # sensor message: integers, so a round's messages still share one
    base_ns = (streams.sensors[0][0] - 1) if streams.sensors else t0
    shift_s = (base_ns - t0) * _NS
    imu_rounds = RoundAssembler(n + 1, 6, lambda t, r: offer_imu(t + shift_s, r), round_wait_s)
    wire_rounds = RoundAssembler(n, 3, lambda t, r: offer_wire(t + shift_s, r), round_wait_s)
    pressures = ArmInput(n, est.offer_pressure)
    period = 1.0 / rate_hz
    ticks, q, sigma = [], [], []
    next_tick = None
    spent = cpu = 0.0
    start, start_cpu = time.perf_counter(), time.process_time()
    for t_ns, kind, relative, m in streams.sensors:
        t_s = (t_ns - t0) * _NS
        while next_tick is not None and next_tick < t_s:
            e = est.estimate(next_tick)
            ticks.append(next_tick)
            q.append(e.q_rad)
            sigma.append(e.bend_sigma_rad)
            next_tick += period
        if kind == _IMU:
            imu_rounds.add(t_ns - base_ns, rows[m.device], (*m.accel_mps2, *m.gyro_rps))
        elif kind == _WIRE:
            wire_rounds.add(t_ns - base_ns, m.segment - 1, m.lengths_m)
        else:   # one input stream for the arm, as the service offers it
            pressures.add(t_s, keys.segment_of(relative), m.pressure_pa)
        if next_tick is None and (imus or wires or imu_rounds.partial or wire_rounds.partial):
            next_tick = t_s + period   # the service publishes from its first sample on
    spent += time.perf_counter() - start
    cpu += time.process_time() - start_cpu
    width = 2 * n
    return FusedArm(t_s=np.array(ticks), q_rad=np.array(q).reshape(-1, width),
                    sigma_rad=np.array(sigma).reshape(-1, n), seconds=(spent, cpu),
                    estimator=est, imu=imus, wire=wires,
                    partial_rounds={"imu": imu_rounds.partial, "wire": wire_rounds.partial})


@dataclass(frozen=True)
class _Wires:
    radial_distance_m: float


@dataclass(frozen=True)
class RecordedArm:
    """A recording as analysis.chain_baselines.ScoredArm (what analysis.chain_eval.score and
    the baselines read of a scenario): its name, its model robot, the settle time and the
    wires' radial distance."""

    name: str
    robot: Robot
    settle_s: float
    wire: _Wires

    def model_robot(self) -> Robot:
        return self.robot


def _truth_at(t_s: np.ndarray, streams: ArmStreams) -> tuple[np.ndarray, np.ndarray]:
    """(inside, q_true): which of the times the truth spans, and its q (linear) there."""
    tt = streams.truth_t_s
    inside = (t_s >= tt[0]) & (t_s <= tt[-1])
    q = np.stack([np.interp(t_s[inside], tt, col) for col in streams.truth_q_rad.T], axis=1)
    return inside, q


def score_against_truth(arm: RecordedArm, streams: ArmStreams, t_s: np.ndarray,
                        q_rad: np.ndarray, sigma_rad: np.ndarray | None = None,
                        tip_every: int = TIP_EVERY) -> dict | None:
    """analysis.chain_eval.score of an estimate (t_s (T,), q (T, 2N), bend sigma (T, N)) at
    the times the truth spans, after settle_s; None when no such time (or no truth)."""
    if streams.truth_t_s.size < 2 or t_s.size == 0:
        return None
    inside, q_true = _truth_at(t_s, streams)
    if not (inside & (t_s >= arm.settle_s)).any():
        return None
    return score(arm, t_s[inside], q_rad[inside], q_true,
                 None if sigma_rad is None else sigma_rad[inside], tip_every=tip_every)


def _with_sigma(scores: dict | None, t_s: np.ndarray, sigma_rad: np.ndarray, settle_s: float,
                n: int) -> dict:
    """Each segment's row with its mean bend sigma [deg] after settle_s (null scores without
    truth)."""
    settled = sigma_rad[t_s >= settle_s]
    mean_sigma = (np.degrees(np.mean(settled, axis=0)).tolist() if settled.size
                  else [math.nan] * n)
    if scores is None:
        rows = [{"bend_rmse_deg": None, "direction_rmse_deg": None,
                 "bend_coverage_2sigma": None, "direction_scored_share": None}
                for _ in range(n)]
        scores = {"segments": rows, "tip_rmse_mm": None}
    for row, s in zip(scores["segments"], mean_sigma, strict=True):
        row["mean_bend_sigma_deg"] = s
    return scores


def baselines(arm: RecordedArm, streams: ArmStreams, fused: FusedArm,
              calibration_s: float) -> tuple[dict, str]:
    """analysis.chain_eval's single-sensor baselines on the recorded complete rounds, scored
    at every BASELINE_EVERY-th tick the truth spans: ({"wires": .., "accel": ..}, why not
    when they did not run)."""
    if streams.truth_t_s.size < 2:
        return {}, f"no {keys.SIM_CHAIN_TRUTH} to score them against"
    if not fused.imu:
        return {}, "no complete IMU round"
    sparse = fused.t_s[::BASELINE_EVERY]
    inside, q_true = _truth_at(sparse, streams)
    sparse = sparse[inside]
    if not (sparse >= arm.settle_s).any():
        return {}, "no tick after the settle time within the truth's span"
    n = arm.robot.chain.n_segments
    # the recording's run: the truth at its own samples, the rounds the fusion was offered;
    # the chambers' true pressures are not recorded (the baselines do not read them)
    run = OpenLoopRun(t_s=streams.truth_t_s, q_rad=streams.truth_q_rad,
                      qd_rad_per_s=streams.truth_qd_rad_per_s,
                      pressure_pa=np.full((streams.truth_t_s.size, n, 3), np.nan),
                      imu=fused.imu, wire=fused.wire or None)
    out = {}
    try:
        if run.wire is not None:
            out["wires"] = score(arm, sparse, wire_baseline(arm, run, sparse, calibration_s),
                                 q_true, tip_every=1)
        out["accel"] = score(arm, sparse, accel_baseline(arm, run, sparse, calibration_s),
                             q_true, tip_every=1)
    except ValueError as exc:   # no reading in the rest calibration
        return out, str(exc)
    return out, ""


def estimate_rate_hz(streams: ArmStreams) -> float:
    """The recorded chain/estimate's rate (the median interval), else the service's default."""
    if streams.live_t_s.size >= 2:
        interval = float(np.median(np.diff(streams.live_t_s)))
        if interval > 0.0:
            return 1.0 / interval
    return ChainFusionParams().estimate_rate_hz


@dataclass
class ArmReplay:
    """What ``replay_arm`` found: ``as_json`` has every figure; ``series`` (with
    ``keep_series``) what chain_report draws: "truth", "replayed", "live" as (t_s, q_rad,
    sigma_rad or None)."""

    summary: dict
    series: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]] = field(
        default_factory=dict, repr=False)

    def as_json(self) -> dict:
        """Every figure; NaN (nothing to score) as null."""
        return strict_json(self.summary)


def replay_arm(path: str | Path, robot: Robot, settings: ChainFusionSettings | None = None,
               settle_s: float = SETTLE_S, keep_series: bool = False) -> ArmReplay:
    """Re-run the chain fusion on an arm's recording and score it, the live estimate and the
    baselines per segment against the recorded truth (the module's docstring).

    Parameters
    ----------
    path : str or Path
        The recording (MCAP).
    robot : Robot
        The arm's robot file (services.runtime.robot_file.load_robot).
    settings : ChainFusionSettings, optional
        The fusion's (default: the chain fusion service's).
    settle_s : float
        Scores start this long after t = 0 [s].
    keep_series : bool
        Keep the estimates' and the truth's series (``ArmReplay.series``).

    Raises
    ------
    RecordingError
        An unreadable file, or not a recording of this arm (read_arm_recording).
    """
    started = time.perf_counter()
    settings = settings or ChainFusionParams().estimator
    streams = read_arm_recording(path, robot, settings)
    n = robot.chain.n_segments
    arm = RecordedArm(Path(path).name, robot, settle_s, _Wires(settings.wire_radial_distance_m))
    rate = estimate_rate_hz(streams)
    fused = fuse_arm(streams, robot, settings, rate)
    has_truth = streams.truth_t_s.size >= 2
    summary: dict = {"recording": str(path), "robot": robot.name, "robot_file": robot.source,
                     "n_segments": n, "duration_s": streams.duration_s,
                     "truth": keys.SIM_CHAIN_TRUTH if has_truth else None,
                     "settle_s": settle_s, "estimate_rate_hz": rate, "samples": streams.counts}
    if not has_truth:
        summary["note"] = (f"no {keys.SIM_CHAIN_TRUTH} in the recording: nothing to score "
                           "against; the estimates' mean bend sigma and the samples counted")
    if fused.t_s.size:
        est = fused.estimator
        replayed = _with_sigma(score_against_truth(arm, streams, fused.t_s, fused.q_rad,
                                                   fused.sigma_rad),
                               fused.t_s, fused.sigma_rad, settle_s, n)
        spent, cpu = fused.seconds
        replayed.update({
            "estimates": int(fused.t_s.size), "calibrated": bool(est.calibrated),
            "estimator_s": spent, "estimator_cpu_s": cpu,
            "real_time_factor": real_time_factor(streams.duration_s, spent),
            "counters": {"dropped": dict(est.counters["dropped"]),
                         "partial": dict(est.counters["partial"]),
                         "late": est.counters["late"],
                         "repeated": dict(est.counters["repeated"]),
                         "partial_rounds": fused.partial_rounds}})
        summary["replayed"] = replayed
    else:
        summary["replayed"] = None
        summary.setdefault("note", f"no {robot.name} IMU or wire samples: nothing to replay")
    if streams.live_t_s.size:
        live = _with_sigma(score_against_truth(arm, streams, streams.live_t_s,
                                               streams.live_q_rad, streams.live_sigma_rad),
                           streams.live_t_s, streams.live_sigma_rad, settle_s, n)
        live["estimates"] = int(streams.live_t_s.size)
        summary["live"] = live
        if fused.t_s.size:
            summary["replayed_vs_live_bend_rms_deg"] = _bend_difference_deg(
                fused.t_s, fused.q_rad, streams.live_t_s, streams.live_q_rad, settle_s)
    else:
        summary["live"] = None
    summary["baselines"], why = baselines(arm, streams, fused,
                                          _calibration_end_s(fused, settings))
    if why:
        summary["baselines_not_run"] = why
    summary["seconds"] = time.perf_counter() - started
    summary["real_time_factor_total"] = real_time_factor(streams.duration_s,
                                                         summary["seconds"])
    out = ArmReplay(summary)
    if keep_series:
        out.series = {"truth": (streams.truth_t_s, streams.truth_q_rad, None),
                      "replayed": (fused.t_s, fused.q_rad, fused.sigma_rad),
                      "live": (streams.live_t_s, streams.live_q_rad, streams.live_sigma_rad)}
    return out


def _calibration_end_s(fused: FusedArm, settings: ChainFusionSettings) -> float:
    """The baselines' rest: the readings of the fusion's calibration, from its first sample."""
    first = [r[0].t_stamp_s for r in (fused.imu, fused.wire) if r]
    return (min(first) if first else 0.0) + settings.calibration_s


def _bend_difference_deg(t_a: np.ndarray, q_a: np.ndarray, t_b: np.ndarray, q_b: np.ndarray,
                         settle_s: float) -> list[float]:
    """Per segment, the RMS [deg] of bend(a) - bend(b) at b's times after settle_s within
    a's span (a linear between its ticks)."""
    n = q_a.shape[1] // 2
    keep = (t_b >= max(settle_s, t_a[0])) & (t_b <= t_a[-1])
    if not keep.any():
        return [math.nan] * n
    a = np.stack([np.interp(t_b[keep], t_a, col) for col in q_a.T], axis=1).reshape(-1, n, 2)
    b = q_b[keep].reshape(-1, n, 2)
    d = np.hypot(a[..., 0], a[..., 1]) - np.hypot(b[..., 0], b[..., 1])
    return np.degrees(np.sqrt(np.mean(d ** 2, axis=0))).tolist()


def tip_error_mm(robot: Robot, t_s: np.ndarray, q_rad: np.ndarray,
                 streams_truth: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """The tip's distance [mm] from the true tip, at the times (T,) the truth spans: (t, e).

    ``streams_truth``: the truth's (t_s (K,), q_rad (K, 2N)); tips by forward kinematics of
    both (sim.chain_plant.tip_positions_m), as analysis.chain_eval.score measures them."""
    tt, tq = streams_truth
    inside = (t_s >= tt[0]) & (t_s <= tt[-1])
    q_true = np.stack([np.interp(t_s[inside], tt, col) for col in tq.T], axis=1)
    d = tip_positions_m(q_rad[inside], robot.chain) - tip_positions_m(q_true, robot.chain)
    return t_s[inside], 1e3 * np.linalg.norm(d, axis=1)
