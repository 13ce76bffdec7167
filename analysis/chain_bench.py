"""``softfuse bench --chain``: what an arm costs against its number of segments N = 1..4.

A benchmark, not a timed test: it measures on this machine and reports; nothing asserts on it.
For each N the arm is robots/arm3.toml's segment repeated N times (a robot file written to a
temporary folder, nothing packaged), and the scenario is sim/scenarios_arm.toml's ``arm3_open``
(its sensors, truth and twist: every segment 15 psi) cut to ``duration_s`` (20 s). Measured, in
this process (its BLAS threads as the environment sets them: ``OPENBLAS_NUM_THREADS`` is
reported), best of ``rounds`` (3) each, wall clock and CPU time (this process's; eval's
with its waited-for children's, so a world process forked beside the fusion is counted):

* the chain fusion (services.fusion.chain_estimator.ChainEstimator, as analysis.chain_eval
  runs it: samples offered, an estimate at the scenario's 100 Hz): its time per second of
  data, its real-time factor, and that time over its filter steps (``filter_rate_hz``, 20 per
  second of data): ``fusion_step_us``, the mean cost of one filter step with the offers and
  estimates between steps;
* eval's speed: simulated seconds per second of the whole open-loop evaluation as
  ``softfuse eval --robot-file`` runs it (the arm's RK4 plant and its sensors, the fusion, the
  two single-sensor baselines); the issue's target is 50 times real time at N = 3;
* the chain controller's ``command()`` per call (analysis.chain_closed_loop.command_time_us:
  a 30 mm tip circle at the control rate, the gain schedule's construction excluded);
* the sim's latencies as ``softfuse sim`` reports them for N = 1 (its ``latency_ms``):
  ``softfuse sim --robot-file`` run as a separate process on a router port of its own
  (``orchestration.arm_sim_latency.sim_latency``, handed in by ``softfuse bench``: this layer
  does not start processes of the layer above; a closed-loop tip circle scaled to the arm
  (``circle_scenario_file``), ``sim_s`` (10 s) of it, the
  wires only where the ADS1263's ten inputs hold them, N <= 3), acquisition of the newest
  sample -> estimate published (p99) and -> the valves' DAC written (p99), wall clock under
  real time: what the loaded machine adds shows here, so the other figures are measured
  first.
"""

from __future__ import annotations

import json
import math
import os
import resource
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import msgspec
import tomli_w

from analysis.chain_closed_loop import command_time_us
from analysis.chain_eval import default_settings, evaluate_chain, real_time_factor
from model.chain_parameters import MAX_SEGMENTS
from schemas.config_files import read_toml
from services.runtime.robot_file import load_robot, robot_path
from sim.chain_scenario import ChainScenario, chain_scenario_named, write_chain_scenarios

BASE_ROBOT = "arm3"
BASE_SCENARIO = "arm3_open"
AMPLITUDE_PSI = 15.0
#: simulated seconds of ``softfuse sim --robot-file`` per N for the latency row
SIM_S = 10.0
#: the wires' N: one ADS1263 has ten inputs (services.wire.chain_service)
MAX_WIRED_SEGMENTS = 3
EVAL_TARGET_X_REALTIME = 50.0   # at N = 3 (issue 17's targets)


def write_repeated_robot(n_segments: int, folder: Path) -> Path:
    """A robot file of ``n_segments`` copies of robots/arm3.toml's first segment (its
    defaults, gravity and lags), written into ``folder`` as ``arm3_segment_xN.toml``."""
    data = read_toml(robot_path(BASE_ROBOT))
    data["n_segments"] = n_segments
    data["segment"] = [dict(data["segment"][0]) for _ in range(n_segments)]
    path = folder / f"{BASE_ROBOT}_segment_x{n_segments}.toml"
    path.write_text(tomli_w.dumps(data))
    return path


def twist_scenario(robot_file: Path, n_segments: int, duration_s: float) -> ChainScenario:
    """``arm3_open`` on the robot file, ``duration_s`` long, every segment's amplitude
    AMPLITUDE_PSI."""
    base = chain_scenario_named(BASE_SCENARIO)
    pressure = msgspec.structs.replace(base.pressure, amplitude_psi=[AMPLITUDE_PSI] * n_segments)
    return msgspec.structs.replace(base, name=f"{BASE_SCENARIO}_x{n_segments}",
                                   robot=str(robot_file), duration_s=duration_s,
                                   pressure=pressure)


def _cpu_with_children_s() -> float:
    """This process's CPU time [s] plus its waited-for children's (a world process that
    runs beside the fusion, analysis.chain_pipeline, is counted once joined)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def circle_scenario_file(robot_file: Path, n_segments: int, folder: Path) -> Path:
    """sim/scenarios_arm.toml's [defaults] and one closed-loop scenario ``circle_xN`` on the
    robot file: the tip on arm3_circle's 0.1 Hz circle scaled to the arm (radius 10 mm per
    segment, its centre 1 mm per segment below the straight tip), wires where they fit."""
    length_m = load_robot(robot_file).chain.segments[0].length_m
    return write_chain_scenarios(folder / f"circle_x{n_segments}.toml", {
        f"circle_x{n_segments}": {
            "robot": str(robot_file), "input": "tip", "duration_s": 63.0,
            "wires": n_segments <= MAX_WIRED_SEGMENTS,
            "tip": {"center_m": [0.0, 0.0, round(n_segments * (length_m - 0.001), 4)],
                    "radius_m": round(0.01 * n_segments, 3), "frequency_hz": 0.1,
                    "ramp_s": 5.0}}})


def bench_eval(scenario: ChainScenario, rounds: int) -> dict[str, float]:
    """The fusion's and the whole evaluation's time on one open-loop scenario, best of
    ``rounds`` per figure (the module's docstring): a dict of seconds (``eval_s``,
    ``eval_cpu_s``, ``fusion_s``, ``fusion_cpu_s``)."""
    best = {key: math.inf for key in ("eval_s", "eval_cpu_s", "fusion_s", "fusion_cpu_s")}
    for _ in range(rounds):
        start, start_cpu = time.perf_counter(), _cpu_with_children_s()
        result = evaluate_chain(scenario)   # the world simulated inside, as eval runs it
        seconds = {"eval_s": time.perf_counter() - start,
                   "eval_cpu_s": _cpu_with_children_s() - start_cpu,
                   "fusion_s": result["estimator_s"], "fusion_cpu_s": result["estimator_cpu_s"]}
        best = {key: min(best[key], seconds[key]) for key in best}
    return best


def bench_n(n_segments: int, folder: Path, duration_s: float, rounds: int,
            calls: int) -> dict:
    """One row of the cost table: N segments (the module's docstring), without the sim's
    latencies (``sim_latency``, run after every row's timings)."""
    scenario = twist_scenario(write_repeated_robot(n_segments, folder), n_segments, duration_s)
    t = bench_eval(scenario, rounds)
    steps = math.floor(duration_s * default_settings(scenario).filter_rate_hz + 1e-9)
    command_us, command_cpu_us = command_time_us(n_segments, calls)
    return {
        "n_segments": n_segments,
        "fusion_step_us": 1e6 * t["fusion_s"] / steps,
        "fusion_step_cpu_us": 1e6 * t["fusion_cpu_s"] / steps,
        "fusion_ms_per_s_of_data": 1e3 * t["fusion_s"] / duration_s,
        "fusion_cpu_ms_per_s_of_data": 1e3 * t["fusion_cpu_s"] / duration_s,
        "fusion_x_realtime": real_time_factor(duration_s, t["fusion_s"]),
        "fusion_x_realtime_cpu": real_time_factor(duration_s, t["fusion_cpu_s"]),
        "eval_x_realtime": real_time_factor(duration_s, t["eval_s"]),
        "eval_x_realtime_cpu": real_time_factor(duration_s, t["eval_cpu_s"]),
        "controller_command_us": command_us,
        "controller_command_cpu_us": command_cpu_us,
    }


def check_arguments(max_n: int, duration_s: float, rounds: int = 3, calls: int = 200,
                    sim_s: float = SIM_S) -> None:
    """Raise ValueError (naming the argument) unless bench_chain can run with these."""
    settle_s = chain_scenario_named(BASE_SCENARIO).settle_s
    if not 1 <= max_n <= MAX_SEGMENTS:
        raise ValueError(f"max_n must be 1 to {MAX_SEGMENTS}, got {max_n!r}")
    if not (math.isfinite(duration_s) and duration_s > settle_s):
        raise ValueError(f"duration_s must be longer than {BASE_SCENARIO}'s settle_s "
                         f"({settle_s} s), got {duration_s!r}")
    if rounds < 1 or calls < 1:
        raise ValueError(f"rounds and calls must be >= 1, got {rounds!r} and {calls!r}")
    if not (math.isfinite(sim_s) and sim_s >= 0.0):
        raise ValueError(f"sim_s must be >= 0 seconds (0: no sim latencies), got {sim_s!r}")


def bench_chain(max_n: int = 4, duration_s: float = 20.0, rounds: int = 3,
                calls: int = 200, sim_s: float = SIM_S,
                sim_latency: Callable[[int, Path, float], dict] | None = None) -> dict:
    """The cost table for N = 1..max_n.

    Parameters
    ----------
    max_n : int
        1..model.chain_parameters.MAX_SEGMENTS.
    duration_s : float
        The scenario's length [s], longer than its settle_s (2 s).
    rounds : int
        Evaluations per N (the best kept).
    calls : int
        command() calls timed per N.
    sim_s : float
        Simulated seconds of ``softfuse sim --robot-file`` per N for the latencies (0: not
        measured).
    sim_latency : callable, optional
        ``sim_latency(n_segments, folder, sim_s) -> dict`` (orchestration.arm_sim_latency's):
        without it, not measured.

    Returns
    -------
    dict
        ``{"robot", "scenario", "duration_s", "rounds", "sim_s", "openblas_num_threads",
        "cpu_count", "eval_target_x_realtime_at_n3", "rows": [..]}``, a row per N (bench_n's
        keys and ``"sim"``: sim_latency's result, or None when not measured).

    Raises
    ------
    ValueError
        max_n, duration_s, rounds or calls out of range (named).
    """
    check_arguments(max_n, duration_s, rounds, calls, sim_s)
    with tempfile.TemporaryDirectory(prefix="softfuse_chain_bench_") as folder:
        rows = [bench_n(n, Path(folder), duration_s, rounds, calls)
                for n in range(1, max_n + 1)]
        for n, row in enumerate(rows, 1):   # real time last: its load spoils no timing
            row["sim"] = (sim_latency(n, Path(folder), sim_s)
                          if sim_s > 0 and sim_latency is not None else None)
    return {"robot": BASE_ROBOT, "scenario": BASE_SCENARIO, "duration_s": duration_s,
            "rounds": rounds, "sim_s": sim_s,
            "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
            "cpu_count": os.cpu_count(),
            "eval_target_x_realtime_at_n3": EVAL_TARGET_X_REALTIME, "rows": rows}


def _latency(row: dict, name: str) -> float:
    """A row's sim latency ``name`` (e.g. "command_p99") [ms], NaN when not measured."""
    sim = row.get("sim") or {}
    return float(sim.get("latency_ms", {}).get(name, math.nan))


def cost_png(result: dict, path: str) -> None:
    """Three panels against N: the fusion's time per filter step, the real-time factors
    (eval's and the fusion's alone, the 50x target), the controller's command() time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    n = [r["n_segments"] for r in rows]
    fig, (ax1, ax2, ax3, ax4) = plt.subplots(4, 1, figsize=(6.5, 10), sharex=True)
    ax1.plot(n, [r["fusion_step_us"] / 1e3 for r in rows], "o-", label="wall")
    ax1.plot(n, [r["fusion_step_cpu_us"] / 1e3 for r in rows], "s--", label="CPU")
    ax1.set_ylabel("fusion per filter step [ms]")
    ax1.legend()
    for key, label, style in (("eval_x_realtime", "eval, wall", "o-"),
                              ("eval_x_realtime_cpu", "eval, CPU", "s--"),
                              ("fusion_x_realtime", "fusion alone, wall", "^-"),
                              ("fusion_x_realtime_cpu", "fusion alone, CPU", "v--")):
        ax2.plot(n, [r[key] for r in rows], style, label=label)
    ax2.axhline(result["eval_target_x_realtime_at_n3"], color="k", lw=0.8, ls=":",
                label="target at N = 3")
    ax2.set_yscale("log")
    ax2.set_ylabel("x real time")
    ax2.legend(fontsize=7, ncol=2, loc="best")
    ax3.plot(n, [r["controller_command_us"] / 1e3 for r in rows], "o-", label="wall")
    ax3.plot(n, [r["controller_command_cpu_us"] / 1e3 for r in rows], "s--", label="CPU")
    ax3.set_ylabel("controller command() [ms]")
    ax3.legend()
    for key, label, style in (("estimate_p99", "acquisition -> estimate, p99", "o-"),
                              ("command_p99", "acquisition -> DAC written, p99", "s-")):
        ax4.plot(n, [_latency(r, key) for r in rows], style, label=label)
    ax4.set_ylabel(f"softfuse sim latency [ms]\n({result['sim_s']:g} s each)")
    ax4.set_xlabel("segments N")
    ax4.set_xticks(n)
    ax4.legend(fontsize=7)
    fig.suptitle(f"the arm's cost: {result['robot']}'s segment x N, {result['duration_s']:g} s "
                 f"twist, best of {result['rounds']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def table(result: dict) -> str:
    """The text ``softfuse bench --chain`` prints: a row per figure, a column per N."""
    rows = result["rows"]
    lines = [f"the arm's cost: {result['robot']}'s segment repeated N times, "
             f"{result['scenario']} cut to {result['duration_s']:g} s, best of "
             f"{result['rounds']}; OPENBLAS_NUM_THREADS="
             f"{result['openblas_num_threads'] or 'unset'}, {result['cpu_count']} cores",
             f"{'N':34s}" + "".join(f"{r['n_segments']:>10d}" for r in rows)]
    figures = (("fusion per filter step [us]", "fusion_step_us", ".0f"),
               ("  CPU [us]", "fusion_step_cpu_us", ".0f"),
               ("fusion per s of data [ms]", "fusion_ms_per_s_of_data", ".1f"),
               ("  CPU [ms]", "fusion_cpu_ms_per_s_of_data", ".1f"),
               ("fusion alone [x real time]", "fusion_x_realtime", ".1f"),
               ("  CPU", "fusion_x_realtime_cpu", ".1f"),
               ("eval [x real time]", "eval_x_realtime", ".1f"),
               ("  CPU", "eval_x_realtime_cpu", ".1f"),
               ("controller command() [us]", "controller_command_us", ".0f"),
               ("  CPU [us]", "controller_command_cpu_us", ".0f"))
    for label, key, fmt in figures:
        lines.append(f"{label:34s}" + "".join(f"{format(r[key], fmt):>10s}" for r in rows))
    if any(r["sim"] is not None for r in rows):
        for label, key in (("sim: acquisition -> estimate p99", "estimate_p99"),
                           ("sim: acquisition -> DAC p99 [ms]", "command_p99")):
            lines.append(f"{label:34s}" + "".join(f"{_latency(r, key):>10.1f}" for r in rows))
        for r in rows:
            if r["sim"] and "error" in r["sim"]:
                lines.append(f"  N = {r['n_segments']}: {r['sim']['error']}")
    else:
        lines.append("sim latencies: not measured")
    lines.append(f"eval target: {result['eval_target_x_realtime_at_n3']:g}x real time at N = 3")
    return "\n".join(lines)


def run_chain_bench(as_json: bool, png: str | None, *, max_n: int = 4,
                    duration_s: float = 20.0, sim_s: float = SIM_S,
                    sim_latency: Callable[[int, Path, float], dict] | None = None) -> int:
    """``softfuse bench --chain [--json] [--png FILE]``: the table (or one JSON object, its
    ``"png"`` the plot's path) and the plot (default chain_cost.png)."""
    try:
        check_arguments(max_n, duration_s, sim_s=sim_s)
    except ValueError as exc:
        print(f"softfuse bench --chain: {exc}", file=sys.stderr)
        return 2
    result = bench_chain(max_n, duration_s, sim_s=sim_s, sim_latency=sim_latency)
    png = png or "chain_cost.png"
    cost_png(result, png)
    if as_json:
        print(json.dumps(dict(result, png=png)))
        return 0
    print(table(result))
    print(f"wrote {png}")
    return 0
