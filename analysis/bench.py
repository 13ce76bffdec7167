"""``softfuse bench``: how long one fusion step and one controller step take, how fast ``eval``
runs (open and closed loop).

A benchmark, not a timed test: it measures on this machine and reports; nothing asserts on it.
One fusion step is a predict plus an update with three measurements (accelerometer angle,
gyro rate, wire angle) of each estimator on the same PCC model, as the fusion runs it (the
default FusionSettings: the process noise matched to the rate's innovations included), of the
REKF with its noise fixed (``rekf_fixed_noise``: without the matching), and of filterpy's
ExtendedKalmanFilter given that same model (its ``predict`` is linear, so the PCC step is
supplied by overriding ``predict_x`` and ``F``, as DESIGN.md's pitfalls say).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from model.discretize import step
from model.parameters import NOMINAL, PSI_TO_PA
from services.fusion.core import FusionSettings
from services.fusion.estimators import ANGLE, RATE, Row, make_estimator
from sim.scenario import load_scenarios

U = (0.0, 0.0, 20.0 * PSI_TO_PA)
DT = 0.01


def _rows(k: int) -> list[Row]:
    wobble = 1e-3 * ((k * 7919) % 13 - 6)
    return [
        Row("accel", 0.30 + wobble, ANGLE, 0.02**2),
        Row("gyro_rate", 0.05 - wobble, RATE, 0.003**2),
        Row("wire", 0.30 - wobble, ANGLE, 0.05**2),
    ]


def _median_us(fn, n: int) -> float:
    samples = []
    for k in range(n):
        t0 = time.perf_counter_ns()
        fn(k)
        samples.append(time.perf_counter_ns() - t0)
    return statistics.median(samples) / 1000.0


class PccFilterpyEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the PCC model's nonlinear prediction."""

    def predict_x(self, u=0):  # noqa: ANN001 - filterpy's signature
        x_next, f_mat, _ = step((float(self.x[0, 0]), float(self.x[1, 0])), U, DT, NOMINAL)
        self.F = np.array(f_mat)
        self.x = np.array([[x_next[0]], [x_next[1]]])


def bench_steps(n: int = 20000, rounds: int = 5) -> dict[str, float]:
    """Median step time of each estimator; the estimators take turns over ``rounds`` rounds
    and the best round's median is kept, so that a burst of load on the machine does not
    land on one estimator alone."""
    settings = FusionSettings()
    rows = [_rows(k) for k in range(64)]
    steps = {}
    for name, adaptation in (("rekf", settings.adaptation), ("rekf_fixed_noise", None),
                             ("ekf", settings.adaptation), ("ukf", settings.adaptation)):
        est = make_estimator(name.removesuffix("_fixed_noise"), settings.tuning, settings.rekf,
                             adaptation=adaptation)

        def one(k: int, est=est) -> None:
            r = rows[k % 64]
            est.predict(U, DT, r)
            est.update(r)

        steps[name] = one
    fp = PccFilterpyEKF(dim_x=2, dim_z=3)
    fp.x = np.array([[0.3], [0.0]])
    fp.P = np.diag([1e-3, 1e-2])
    fp.Q = np.array([[1e-8, 5e-7], [5e-7, 1e-4]])
    fp.R = np.diag([0.02**2, 0.003**2, 0.05**2])
    h = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    zs = [np.array([[r[0].z], [r[1].z], [r[2].z]]) for r in rows]

    def one_fp(k: int) -> None:
        fp.predict()
        fp.update(zs[k % 64], lambda _x: h, lambda x: h @ x)

    steps["filterpy_ekf"] = one_fp
    best = {name: float("inf") for name in steps}
    per_round = max(n // rounds, 200)
    for _ in range(rounds):
        for name, fn in steps.items():
            best[name] = min(best[name], _median_us(fn, per_round))
    return best


def bench_controller(n: int = 20000, rounds: int = 5) -> float:
    """Median time of one LQG step (gain interpolation, feedforward, integral, allocation):
    the gains are precomputed, no Riccati equation is solved in the loop."""
    from services.lqg.control import Controller

    controller = Controller(NOMINAL, 100.0)
    states = [(0.3 + 1e-3 * ((k * 7919) % 13 - 6), 0.01 * ((k * 104729) % 7 - 3))
              for k in range(64)]

    def one(k: int) -> None:
        q, w = states[k % 64]
        controller.step(q, w, 0.3, 0.05)

    return min(_median_us(one, max(n // rounds, 200)) for _ in range(rounds))


def bench_eval(name: str = "sine25", estimators: tuple[str, ...] = ("rekf",),
               pipeline: bool | None = None, rounds: int = 3) -> float:
    """Simulated seconds per wall-clock second of ``softfuse eval`` on one scenario, best of
    ``rounds`` after a warm-up run (which loads or compiles the plant's machine code once per
    process: see ``bench_startup_s``)."""
    from analysis.evaluation import evaluate

    scenario = load_scenarios()[name]
    settings = FusionSettings(fusion_rate_hz=scenario.fusion_rate_hz)
    best = float("inf")
    for _ in range(rounds):
        t0 = time.perf_counter()
        evaluate(scenario, list(estimators), settings, pipeline=pipeline)
        best = min(best, time.perf_counter() - t0)
    return scenario.duration_s / best


def bench_startup_s() -> float:
    """The one-time cost in a fresh process before the first evaluation: importing numba and
    loading (or, the first time on a machine, compiling) the plant's integrator."""
    code = ("import time; t = time.perf_counter(); from sim.plant import load_machine_code; "
            "load_machine_code(); print(time.perf_counter() - t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return float(out.stdout.strip())


def run_bench(as_json: bool, *, chain: bool = False, png: str | None = None,
              chain_max_n: int = 4, chain_duration_s: float = 20.0,
              chain_sim_s: float = 10.0, chain_sim_latency=None) -> int:  # noqa: ANN001
    """``softfuse bench``; ``chain``: instead, the arm's cost against N = 1..chain_max_n
    (analysis.chain_bench), its plot to ``png``."""
    if chain:
        from analysis.chain_bench import run_chain_bench

        return run_chain_bench(as_json, png, max_n=chain_max_n, duration_s=chain_duration_s,
                               sim_s=chain_sim_s, sim_latency=chain_sim_latency)
    steps = bench_steps()
    control_us = bench_controller()
    startup_s = bench_startup_s()
    speed = bench_eval()
    speed_one_core = bench_eval(pipeline=False)
    speed_all = bench_eval(estimators=("rekf", "ekf", "ukf", "kf"))
    speed_closed = bench_eval("lqg_slow")
    if as_json:
        print(json.dumps({"fusion_step_us": {k: round(v, 2) for k, v in steps.items()},
                          "controller_step_us": round(control_us, 2),
                          "eval_speed_x_realtime": round(speed, 1),
                          "eval_speed_x_realtime_one_core": round(speed_one_core, 1),
                          "eval_speed_x_realtime_all_estimators": round(speed_all, 1),
                          "eval_speed_x_realtime_closed_loop": round(speed_closed, 1),
                          "eval_startup_s": round(startup_s, 2)}))
        return 0
    print("one fusion step (predict + update with 3 measurements, the noise matched to the "
          "innovations as the fusion runs), median:")
    for name, us in steps.items():
        print(f"  {name:16s} {us:7.2f} us")
    ratio = steps["filterpy_ekf"] / steps["rekf"]
    print(f"  rekf is {ratio:.1f}x faster than filterpy's EKF on the same model")
    print(f"one LQG controller step, median: {control_us:.2f} us (no Riccati solve in the loop)")
    print(f"eval of a 60 s scenario: {speed:.0f}x real time (rekf; the world and the "
          f"estimators on two cores), {speed_one_core:.0f}x on one core, {speed_all:.0f}x with "
          f"all four estimators, {speed_closed:.0f}x closed loop (lqg_slow, one core); once per "
          f"process before the first: {startup_s:.2f} s (numba and the plant's machine code)")
    return 0
