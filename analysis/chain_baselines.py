"""The accelerometers-alone baseline of analysis.chain_eval, compiled (issue 17's cost target).

``accel_baseline`` is analysis.chain_eval.accel_baseline's twin: the same tilt chain (segment j
turns segment j-1's end's gravity direction into IMU j's; mount tilt from the rest, yaw 0),
the same Gauss-Newton (3 iterations from the previous tick's answer, on every tick, a tick
whose newest reading did not change included), the same rest calibration; its inner loops
run in one numba kernel instead of ~10 numpy calls per iteration (0.7 s -> ~10 ms for arm3 on
20 s of data at N = 3). Not bit-identical to the numpy version: S_j^T y is summed in a fixed
order where numpy's matrix-vector product goes through BLAS, so q differs by a few ulp
(tests/test_chain_baselines.py holds the two within 1e-12 rad).

``latest_reading_index`` is chain_eval._latest as indices: the newest reading stamped at or
before each tick.

May import numpy, numba, model.* and services.fusion's pure helpers (analysis/ may import
everything).
"""

from __future__ import annotations

import math
from typing import Protocol

import numba
import numpy as np

from model import chain_generated as gen
from services.fusion.chain_estimator import smallest_rotation
from services.runtime.robot_file import Robot
from sim.chain_scenario import OpenLoopRun

#: Gauss-Newton iterations per segment and tick (chain_eval._solve_segment's default)
ITERATIONS = 3

_bend_coefficients = numba.njit(gen.bend_coefficients)


@numba.njit(cache=True)
def _rotation_jet(dx, dy, s, ds):  # noqa: ANN001
    """S = I + b [v]x + c [v]x^2 (v = (-Dy, Dx, 0)) into s (3, 3) and dS/d(Dx, Dy) into ds
    (2, 3, 3): model.chain_kinematics.segment_rotation_jets's first two outputs for one
    segment, term by term in its order (db = 2 q_a b'(s), dc = 2 q_a c'(s))."""
    coeff = _bend_coefficients(dx * dx + dy * dy)
    b0, b1, c0, c1 = coeff[0], coeff[1], coeff[4], coeff[5]
    v = np.zeros((3, 3))
    v[0, 2], v[1, 2], v[2, 0], v[2, 1] = dx, dy, -dx, -dy
    v2 = np.zeros((3, 3))
    v2[0, 0], v2[1, 1], v2[2, 2] = -dx * dx, -dy * dy, -(dx * dx + dy * dy)
    v2[0, 1] = v2[1, 0] = -dx * dy
    v2_d = np.zeros((2, 3, 3))
    v2_d[0, 0, 0], v2_d[0, 2, 2] = -2.0 * dx, -2.0 * dx
    v2_d[0, 0, 1] = v2_d[0, 1, 0] = -dy
    v2_d[1, 1, 1], v2_d[1, 2, 2] = -2.0 * dy, -2.0 * dy
    v2_d[1, 0, 1] = v2_d[1, 1, 0] = -dx
    e = np.zeros((2, 3, 3))      # d[v]x / dDx, d[v]x / dDy
    e[0, 0, 2], e[0, 2, 0] = 1.0, -1.0
    e[1, 1, 2], e[1, 2, 1] = 1.0, -1.0
    q = (dx, dy)
    for i in range(3):
        for c in range(3):
            s[i, c] = (1.0 if i == c else 0.0) + b0 * v[i, c] + c0 * v2[i, c]
    for a in range(2):
        db, dc = 2.0 * q[a] * b1, 2.0 * q[a] * c1
        for i in range(3):
            for c in range(3):
                ds[a, i, c] = (db * v[i, c] + b0 * e[a, i, c] + dc * v2[i, c]
                               + c0 * v2_d[a, i, c])


@numba.njit(cache=True)
def _tilt_chain(accel, latest, mounts, g_hat, iterations, rcond, out):  # noqa: ANN001
    """out[k] = the tilt chain's q (2N,) at tick k from reading latest[k] of accel
    (R, N + 1, 3) (-1: none yet, out[k] left as is), warm-started from the last solved tick.

    Per segment j: w = R_m,j f_j / |R_m,j f_j|, y = -F^T g_hat (F the product of the solved
    segments' S before j), then ``iterations`` Gauss-Newton steps on S(q_j)^T y = w, each
    the least-squares solution (LAPACK gelsd, numpy's own, with numpy's rcond) of
    [dS/dq_a^T y] dq = S^T y - w; then F <- F S(q_j)."""
    n = mounts.shape[0]
    q = np.zeros(2 * n)
    frame, following = np.empty((3, 3)), np.empty((3, 3))
    s, ds = np.empty((3, 3)), np.empty((2, 3, 3))
    y, w = np.empty(3), np.empty(3)
    residual, jac = np.empty((3, 1)), np.empty((3, 2))
    for k in range(latest.shape[0]):
        r = latest[k]
        if r < 0:
            continue
        for i in range(3):
            for c in range(3):
                frame[i, c] = 1.0 if i == c else 0.0
        for j in range(n):
            for i in range(3):
                w[i] = (mounts[j, i, 0] * accel[r, j + 1, 0] + mounts[j, i, 1] * accel[r, j + 1, 1]
                        + mounts[j, i, 2] * accel[r, j + 1, 2])
            norm = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
            for i in range(3):
                w[i] /= norm
                y[i] = -(frame[0, i] * g_hat[0] + frame[1, i] * g_hat[1]
                         + frame[2, i] * g_hat[2])
            for _ in range(iterations):
                _rotation_jet(q[2 * j], q[2 * j + 1], s, ds)
                for i in range(3):
                    residual[i, 0] = s[0, i] * y[0] + s[1, i] * y[1] + s[2, i] * y[2] - w[i]
                    for a in range(2):
                        jac[i, a] = ds[a, 0, i] * y[0] + ds[a, 1, i] * y[1] + ds[a, 2, i] * y[2]
                step = np.linalg.lstsq(jac, residual, rcond)[0]
                q[2 * j] -= step[0, 0]
                q[2 * j + 1] -= step[1, 0]
            _rotation_jet(q[2 * j], q[2 * j + 1], s, ds)
            for i in range(3):
                for c in range(3):
                    following[i, c] = (frame[i, 0] * s[0, c] + frame[i, 1] * s[1, c]
                                       + frame[i, 2] * s[2, c])
            frame[:, :] = following
        out[k] = q


class _WireGeometry(Protocol):
    radial_distance_m: float  # [m] the wires' distance from the segment's axis


class ScoredArm(Protocol):
    """What the arm's scoring and single-sensor baselines read of an arm scenario
    (analysis.chain_eval.score, wire_baseline; accel_baseline): its name (for errors), its
    model robot, the settle time [s] before scores count and the wires' radial distance.
    sim.chain_scenario.ChainScenario is one; analysis.chain_replay.RecordedArm is a
    recording's."""

    name: str
    settle_s: float
    wire: _WireGeometry

    def model_robot(self) -> Robot: ...


def latest_reading_index(stamps_s: np.ndarray, ticks_s: np.ndarray) -> tuple[np.ndarray,
                                                                             np.ndarray]:
    """The readings in stamp order and, per tick, the newest one stamped at or before it.

    Parameters
    ----------
    stamps_s : (R,) array_like
        The readings' stamps [s], in the order they were taken (ties keep that order, as
        chain_eval._readings' stable sort does).
    ticks_s : (T,) array_like
        Increasing tick times [s].

    Returns
    -------
    order : (R,) int ndarray
        Reading positions sorted by stamp (stable).
    latest : (T,) int ndarray
        Per tick, the position in ``order`` of its newest reading; -1 before the first.
    """
    stamps = np.asarray(stamps_s, dtype=float)
    order = np.argsort(stamps, kind="stable")
    latest = np.searchsorted(stamps[order], np.asarray(ticks_s, dtype=float), side="right") - 1
    return order, latest


def rest_mean(values: list, what: str, scenario_name: str, calibration_s: float) -> np.ndarray:
    """Each device's mean (D, 3) of the rest readings ``values`` (R of (D, 3)) over its finite
    rows (a device out during the rest: sim.chain_faults' dropout, leaves its rows NaN).

    Raises
    ------
    ValueError
        No reading at all, or a device without a finite one, at or before calibration_s
        (named: ``what``, the scenario, the time).
    """
    if not values:
        raise ValueError(f"{scenario_name}: no {what} reading at or before calibration_s "
                         f"({calibration_s} s) to take the rest from")
    stacked = np.array(values, dtype=float)
    finite = np.isfinite(stacked).all(axis=2)                        # (R, D)
    if not finite.any(axis=0).all():
        silent = [int(d) for d in np.flatnonzero(~finite.any(axis=0))]
        raise ValueError(f"{scenario_name}: {what} rows {silent} have no reading at or before "
                         f"calibration_s ({calibration_s} s) to take the rest from")
    total = np.where(finite[:, :, None], stacked, 0.0).sum(axis=0)
    return total / finite.sum(axis=0)[:, None]


def held_where_missing(values: np.ndarray, before: np.ndarray) -> np.ndarray:
    """``values`` (R, D, 3) in time order with every device's non-finite row (a device out:
    sim.chain_faults' dropout) replaced by its last finite one, ``before`` (D, 3) where it has
    had none yet: a single sensor alone can only hold what it last read."""
    values = np.array(values, dtype=float)
    finite = np.isfinite(values).all(axis=2)                      # (R, D)
    if finite.all():
        return values
    rows = np.arange(values.shape[0])[:, None]
    last = np.maximum.accumulate(np.where(finite, rows, -1), axis=0)   # (R, D): -1 none yet
    held = values[np.maximum(last, 0), np.arange(values.shape[1])[None, :]]
    return np.where((last >= 0)[:, :, None], held, before[None])


def accel_baseline(scenario: ScoredArm, run: OpenLoopRun, ticks: np.ndarray,
                   calibration_s: float) -> np.ndarray:
    """q (T, 2N) [rad] from the accelerometers' gravity directions alone: a tilt chain (the
    module's docstring), analysis.chain_eval.accel_baseline's results within 1e-12 rad.

    Parameters
    ----------
    scenario : ScoredArm
        Its model robot's chain (N segments, gravity).
    run : OpenLoopRun
        Its ``imu`` readings (None: dropped) are used.
    ticks : (T,) ndarray
        Increasing times [s] to solve at.
    calibration_s : float
        Readings stamped at or before it [s] average into the rest (the mounts' tilt).

    Returns
    -------
    (T, 2N) ndarray
        Zero at ticks before the first reading.

    Raises
    ------
    ValueError
        No IMU reading at or before ``calibration_s`` to calibrate on.
    """
    robot = scenario.model_robot()
    n = robot.chain.n_segments
    g = np.asarray(robot.chain.gravity_mps2, dtype=float)
    g_hat = g / np.linalg.norm(g)
    rows = [r for r in run.imu if r is not None]
    rest = rest_mean([r.accel_mps2[1:] for r in rows if r.t_stamp_s <= calibration_s],
                     "IMU", scenario.name, calibration_s)
    mounts = np.array([smallest_rotation(rest[j], -g_hat) for j in range(n)])
    order, latest = latest_reading_index([r.t_stamp_s for r in rows], ticks)
    accel = held_where_missing(
        np.array([rows[i].accel_mps2 for i in order], dtype=float).reshape(-1, n + 1, 3),
        np.concatenate([-g_hat[None] * np.linalg.norm(g), rest]))
    out = np.zeros((np.asarray(ticks).size, 2 * n))
    # numpy's lstsq default rcond (None): machine epsilon times the larger dimension (3 x 2)
    rcond = float(np.finfo(float).eps) * 3.0
    _tilt_chain(accel, latest, mounts, g_hat, ITERATIONS, rcond, out)
    return out
