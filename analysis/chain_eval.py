"""How well the chain fusion estimates an arm in an open-loop scenario, against two baselines.

``evaluate_chain(scenario)`` runs the true arm with its sensors (sim.chain_scenario.simulate),
feeds the readings in stamp order to services.fusion.chain_estimator.ChainEstimator (given the
robot file's arm, ``scenario.model_robot()``, not the scaled truth; the set points of the
scenario's pressure pattern at every fusion tick, as the valves would send them), estimates at
``fusion_rate_hz`` and scores after ``settle_s``. The result is a plain dict for JSON::

    {"scenario": .., "robot": .., "n_segments": N, "duration_s": ..,
     "segments": [{"bend_rmse_deg", "direction_rmse_deg", "bend_coverage_2sigma",
                   "direction_scored_share"}, ...],
     "tip_rmse_mm": .., "estimator_s": .., "real_time_factor": .., (wall clock; and the
     process's CPU time: "estimator_cpu_s", "real_time_factor_cpu"),
     "max_step_ratio": .., "linearisations": .., "counters": {..},
     "baselines": {"wires": {"segments": [..], "tip_rmse_mm": ..},
                   "accel": {"segments": [..], "tip_rmse_mm": ..}}}

Scores per segment j: the bend angle |q_j| and the bending direction atan2(Dy, Dx) (wrapped,
only where the true bend exceeds ``DIRECTION_MIN_BEND_DEG``), the tip (the last end's position
by model.chain_dynamics.forward_kinematics, estimate vs truth, every ``TIP_EVERY``-th tick),
the share of ticks whose bend error is within 2 sigma. ``max_step_ratio``: the largest change
of the estimate between consecutive ticks over the largest true change plus 3 sigma of the
noise (a jump through the straight pose shows here).

Baselines (scored every ``BASELINE_EVERY``-th tick), each a single sensor with the same rest
calibration: ``wires`` inverts each
segment's three lengths statically (least squares, no lag); ``accel`` solves each segment's
bend from the gravity directions of consecutive IMUs (tilt chain, mount yaw unknown: 0).

``EstimatorObserver`` wraps the fusion as analysis.chain_closed_loop's observer.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Iterable

import msgspec
import numpy as np

from analysis.chain_baselines import ScoredArm, accel_baseline, held_where_missing, rest_mean
from analysis.chain_pipeline import StampOrderedFeed, WorldPiece, WorldPieces, world_pieces
from services.fusion.chain_estimator import ChainEstimator, ChainFusionSettings
from services.runtime.robot_file import Robot
from sim.chain_plant import tip_positions_m
from sim.chain_scenario import (
    ChainScenario,
    OpenLoopRun,
    chain_scenario_named,
    join_runs,
    twist_pressures_pa,
)

DIRECTION_MIN_BEND_DEG = 5.0
#: the tip is scored every TIP_EVERY-th tick, the baselines at every BASELINE_EVERY-th
TIP_EVERY = 5
BASELINE_EVERY = 5


def default_settings(scenario: ChainScenario) -> ChainFusionSettings:
    """The fusion's settings for a scenario: its wires' geometry, lag and play."""
    return ChainFusionSettings(wire_radial_distance_m=scenario.wire.radial_distance_m,
                               wire_lag_s=scenario.wire.lag_s,
                               wire_backlash_m=scenario.wire.backlash_m)


def real_time_factor(duration_s: float, seconds: float) -> float:
    """Simulated seconds per second spent (inf for no time spent)."""
    return duration_s / seconds if seconds > 0.0 else math.inf


def _ticks(scenario: ChainScenario) -> np.ndarray:
    period = 1.0 / scenario.fusion_rate_hz
    return period * np.arange(int(math.floor(scenario.duration_s / period + 1e-9)) + 1)


def _truth_at(t_s: np.ndarray, run: OpenLoopRun) -> np.ndarray:
    """The true q at the ticks, (T, 2N) (linear between the run's samples)."""
    return np.stack([np.interp(t_s, run.t_s, col) for col in run.q_rad.T], axis=1)


def _readings(run: OpenLoopRun) -> list[tuple[float, int, str, object]]:
    events = [(r.t_stamp_s, 0, "imu", r) for r in run.imu if r is not None]
    if run.wire is not None:
        events += [(r.t_stamp_s, 1, "wire", r) for r in run.wire if r is not None]
    events.sort(key=lambda e: (e[0], e[1]))
    return events


def run_estimator(scenario: ChainScenario, run: OpenLoopRun,
                  settings: ChainFusionSettings | None = None,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float],
                             ChainEstimator]:
    """The fusion on a run: ticks (T,), q (T, 2N), bend sigma (T, N), the estimator's (wall,
    CPU) seconds, and the estimator (its counters)."""
    ticks, q, sigma, seconds, est, _ = fuse_pieces(scenario, [WorldPiece(run, math.inf)],
                                                   settings)
    return ticks, q, sigma, seconds, est


def fuse_pieces(scenario: ChainScenario, pieces: Iterable[WorldPiece],
                settings: ChainFusionSettings | None = None,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, float],
                           ChainEstimator, OpenLoopRun]:
    """run_estimator on the world's pieces as they come (analysis.chain_pipeline.world_pieces:
    a tick is estimated once every reading stamped at or before it is in), and the whole run
    (sim.chain_scenario.join_runs of the pieces')."""
    robot = scenario.model_robot()
    settings = settings or default_settings(scenario)
    ticks = _ticks(scenario)
    angles = np.array([s.chamber_angles_rad for s in robot.chain.segments])
    commands = twist_pressures_pa(ticks, scenario, angles)
    n = robot.chain.n_segments
    q = np.empty((ticks.size, 2 * n))
    sigma = np.empty((ticks.size, n))
    spent = cpu = 0.0
    start, start_cpu = time.perf_counter(), time.process_time()
    est = ChainEstimator(robot.chain, robot.lags, settings)
    spent += time.perf_counter() - start
    cpu += time.process_time() - start_cpu
    feed, runs, k = StampOrderedFeed(), [], 0
    for piece in pieces:
        feed.add(piece)
        runs.append(piece.run)
        while k < ticks.size and feed.ready(ticks[k]):
            t = ticks[k]
            start, start_cpu = time.perf_counter(), time.process_time()
            est.offer_pressure(t, commands[k])
            for kind, r in feed.take(t):   # by stamp, the IMU first at a tie
                if kind == "imu":
                    est.offer_imu(r.t_stamp_s, r.accel_mps2, r.gyro_rps)
                else:
                    est.offer_wire(r.t_stamp_s, r.lengths_m)
            e = est.estimate(t)
            spent += time.perf_counter() - start
            cpu += time.process_time() - start_cpu
            q[k] = e.q_rad
            sigma[k] = e.bend_sigma_rad
            k += 1
    return ticks, q, sigma, (spent, cpu), est, join_runs(runs)


def _latest(events: list, kind: str, ticks: np.ndarray) -> list:
    """The newest reading of ``kind`` stamped at or before each tick (None before the first)."""
    out, i, last = [], 0, None
    rows = [e for e in events if e[2] == kind]
    for t in ticks:
        while i < len(rows) and rows[i][0] <= t:
            last = rows[i][3]
            i += 1
        out.append(last)
    return out


def wire_baseline(scenario: ScoredArm, run: OpenLoopRun, ticks: np.ndarray,
                  calibration_s: float) -> np.ndarray:
    """q (T, 2N) from each segment's wires alone: (d_w (cos a_i, sin a_i))^+ (l - l_rest)."""
    robot = scenario.model_robot()
    d_w = scenario.wire.radial_distance_m
    inverse = [np.linalg.pinv(d_w * np.stack([np.cos(s.chamber_angles_rad),
                                              np.sin(s.chamber_angles_rad)], axis=1))
               for s in robot.chain.segments]
    rows = [r for r in (run.wire or []) if r is not None]
    if not rows:
        raise ValueError(f"{scenario.name}: no wires to invert (wires = false)")
    rest = rest_mean([r.lengths_m for r in rows if r.t_stamp_s <= calibration_s], "wire",
                     scenario.name, calibration_s)
    latest = _latest(_readings(run), "wire", ticks)
    have = [k for k, r in enumerate(latest) if r is not None]   # ticks before the first: 0
    out = np.zeros((ticks.size, 2 * robot.chain.n_segments))
    if not have:
        return out
    # a segment whose wires are out (NaN: a dropout) holds its last lengths, alone as it is
    held = held_where_missing(np.array([latest[k].lengths_m for k in have]), rest)
    for k, lengths in zip(have, held, strict=True):
        out[k] = np.concatenate([inv @ (lengths[j] - rest[j]) for j, inv in enumerate(inverse)])
    return out


class EstimatorObserver:
    """The chain fusion as a closed loop's observer: ``(t_s, plant, readings) -> (q, q_dot)``.

    ``readings``: the (kind, reading) pairs since the last call, in time order: "imu", "wire"
    (sim.chain_sensors' readings), "pressure" (a ``t_stamp_s`` and the chambers' measured
    ``pressure_pa``, so the fusion is built with ``pressure_input = "chamber"``); "mocap" and
    dropped (None) readings are skipped, the plant (the truth) is not looked at.
    """

    def __init__(self, robot: Robot, settings: ChainFusionSettings | None = None) -> None:
        settings = msgspec.structs.replace(settings or ChainFusionSettings(),
                                           pressure_input="chamber")
        self.estimator = ChainEstimator(robot.chain, robot.lags, settings)

    def __call__(self, t_s: float, plant: object, readings: list) -> tuple[np.ndarray,
                                                                           np.ndarray]:
        del plant
        est = self.estimator
        for kind, r in readings:
            if r is None:
                continue
            if kind == "imu":
                est.offer_imu(r.t_stamp_s, r.accel_mps2, r.gyro_rps)
            elif kind == "wire":
                est.offer_wire(r.t_stamp_s, r.lengths_m)
            elif kind == "pressure":
                est.offer_pressure(r.t_stamp_s, r.pressure_pa)
        e = est.estimate(t_s)
        return e.q_rad, e.qd_rad_per_s


def _wrap(angle_rad: np.ndarray) -> np.ndarray:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def score(scenario: ScoredArm, ticks: np.ndarray, q_est: np.ndarray, q_true: np.ndarray,
          bend_sigma: np.ndarray | None = None, tip_every: int = TIP_EVERY) -> dict:
    """Per segment bend and direction RMSE [deg] (and 2 sigma coverage), tip RMSE [mm]."""
    robot = scenario.model_robot()
    n = robot.chain.n_segments
    scored = ticks >= scenario.settle_s
    est, true = q_est[scored].reshape(-1, n, 2), q_true[scored].reshape(-1, n, 2)
    bend_e, bend_t = np.hypot(est[..., 0], est[..., 1]), np.hypot(true[..., 0], true[..., 1])
    dir_e, dir_t = np.arctan2(est[..., 1], est[..., 0]), np.arctan2(true[..., 1], true[..., 0])
    segments = []
    for j in range(n):
        err = bend_e[:, j] - bend_t[:, j]
        mask = bend_t[:, j] > math.radians(DIRECTION_MIN_BEND_DEG)
        row = {"bend_rmse_deg": math.degrees(math.sqrt(float(np.mean(err ** 2)))),
               "direction_rmse_deg": (math.degrees(math.sqrt(float(np.mean(
                   _wrap(dir_e[mask, j] - dir_t[mask, j]) ** 2)))) if mask.any() else None),
               "direction_scored_share": float(np.mean(mask))}
        if bend_sigma is not None:
            row["bend_coverage_2sigma"] = float(np.mean(
                np.abs(err) <= 2.0 * bend_sigma[scored][:, j]))
        segments.append(row)
    at = np.flatnonzero(scored)[::tip_every]
    tips = np.linalg.norm(tip_positions_m(q_est[at], robot.chain)
                          - tip_positions_m(q_true[at], robot.chain), axis=1)
    return {"segments": segments,
            "tip_rmse_mm": 1e3 * math.sqrt(float(np.mean(np.square(tips))))}


def max_step_ratio(ticks: np.ndarray, q_est: np.ndarray, q_true: np.ndarray,
                   noise_rad: float) -> float:
    """max |q_est(k+1) - q_est(k)| over (max |q_true(k+1) - q_true(k)| + 3 noise_rad), every
    component, from the first tick on."""
    del ticks
    est_step = float(np.max(np.abs(np.diff(q_est, axis=0))))
    true_step = float(np.max(np.abs(np.diff(q_true, axis=0))))
    return est_step / (true_step + 3.0 * noise_rad)


def evaluate_chain(scenario: ChainScenario | str, *, settings: ChainFusionSettings | None = None,
                   baselines: bool = True, run: OpenLoopRun | None = None,
                   pipeline: bool | None = None) -> dict:
    """The fusion's scores on one open-loop arm scenario (a name of sim/scenarios_arm.toml or
    a ChainScenario), with the single-sensor baselines; a plain dict (the module's docstring).
    Without ``run``, the world is simulated beside the fusion (analysis.chain_pipeline:
    ``pipeline`` None pipelines when a fork can, False never): the same result either way.
    """
    if isinstance(scenario, str):
        scenario = chain_scenario_named(scenario)
    settings = settings or default_settings(scenario)
    sparse = _ticks(scenario)[::BASELINE_EVERY]
    after = (functools.partial(baseline_estimates, scenario, sparse=sparse,
                               calibration_s=settings.calibration_s) if baselines else None)
    if run is not None:
        pieces: Iterable[WorldPiece] = [WorldPiece(run, math.inf)]
    else:   # the baselines in the world process, once it has sent its pieces
        pieces = world_pieces(scenario, pipeline=pipeline, after=after)
    ticks, q_est, sigma, (spent, cpu), est, run = fuse_pieces(scenario, pieces, settings)
    q_true = _truth_at(ticks, run)
    result = {"scenario": scenario.name, "robot": scenario.robot,
              "n_segments": scenario.model_robot().chain.n_segments,
              "duration_s": scenario.duration_s}
    result.update(score(scenario, ticks, q_est, q_true, sigma))
    noise = math.radians(0.05)
    result.update({
        "estimator_s": spent,
        "estimator_cpu_s": cpu,
        "real_time_factor": real_time_factor(scenario.duration_s, spent),
        "real_time_factor_cpu": real_time_factor(scenario.duration_s, cpu),
        "max_step_ratio": max_step_ratio(ticks, q_est, q_true, noise),
        "linearisations": est.linearisations,
        "counters": {"dropped": dict(est.counters["dropped"]),
                     "partial": dict(est.counters["partial"]), "late": est.counters["late"],
                     "repeated": dict(est.counters["repeated"]),
                     "calibration_outliers": dict(est.counters["calibration_outliers"]),
                     **est.channel_counts()},
        "noise_sigma": est.channel_sigmas(),
        "mount_yaw_deg": np.degrees(est.x[est.iy]).tolist(),
    })
    if after is not None:
        estimates = (pieces.after_result if isinstance(pieces, WorldPieces) else after(run))
        sparse_true = q_true[::BASELINE_EVERY]
        result["baselines"] = {kind: score(scenario, sparse, q, sparse_true, tip_every=1)
                               for kind, q in estimates.items()}
    return result


def baseline_estimates(scenario: ChainScenario, run: OpenLoopRun, *, sparse: np.ndarray,
                       calibration_s: float) -> dict[str, np.ndarray]:
    """The single-sensor baselines' q (T, 2N) at the ticks ``sparse`` (T,): ``wires`` (when
    the run has wires) and ``accel``, each with the rest calibration of ``calibration_s``."""
    out = {}
    if run.wire is not None:
        out["wires"] = wire_baseline(scenario, run, sparse, calibration_s)
    out["accel"] = accel_baseline(scenario, run, sparse, calibration_s)
    return out
