"""``softfuse report --robot-file``: an arm's recording drawn per segment, PNGs and one HTML page
(issue 17), as analysis.report draws the planar robot's.

From analysis.chain_replay.replay_arm (the chain fusion re-run offline on the recorded sensors,
the recorded live ``chain/estimate``, the truth ``sim/chain_truth``):

* ``segment{j}.png`` per segment j: its bend (the truth, the live estimate, the replayed one
  with its +-2 sigma band), its bending direction (where the bend exceeds
  analysis.chain_eval.DIRECTION_MIN_BEND_DEG: elsewhere it is not defined) and, with truth,
  each estimate's bend error with the replayed one's +-2 sigma band;
* ``tip_error.png``, with truth: each estimate's tip distance from the true tip;
* ``index.html``: the figures and, per estimate source and baseline, the per-segment table of
  ``softfuse replay --fast --robot-file`` (bend and direction RMSE, 2 sigma coverage, mean
  sigma; the tip's RMSE).

A recording without truth gets the estimates and their bands alone, and says so.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from analysis.chain_eval import DIRECTION_MIN_BEND_DEG
from analysis.chain_replay import ArmReplay, replay_arm, tip_error_mm
from analysis.report import _html as write_page  # the planar report's page, reused
from services.runtime.robot_file import Robot

_LABELS = {"replayed": "replayed (offline)", "live": "live chain/estimate",
           "wires": "wires alone", "accel": "accelerometers alone"}


def _bend_direction(q_rad: np.ndarray, j: int) -> tuple[np.ndarray, np.ndarray]:
    """Segment j's bend and direction [rad] from q (T, 2N)."""
    dx, dy = q_rad[:, 2 * j], q_rad[:, 2 * j + 1]
    return np.hypot(dx, dy), np.arctan2(dy, dx)


def _tables(summary: dict) -> list[tuple[str, dict[str, float]]]:
    """One table per estimate source and baseline: per segment its scores; the tip's RMSE."""
    sources = {name: summary[name] for name in ("replayed", "live") if summary[name]}
    sources.update(summary["baselines"])
    tables = []
    for name, s in sources.items():
        table: dict[str, float] = {}
        for j, row in enumerate(s["segments"], 1):
            for key, label in (("bend_rmse_deg", "bend RMSE [deg]"),
                               ("direction_rmse_deg", "direction RMSE [deg]"),
                               ("bend_coverage_2sigma", "2-sigma coverage"),
                               ("mean_bend_sigma_deg", "mean bend sigma [deg]")):
                if key in row:
                    value = row[key]
                    table[f"segment {j}: {label}"] = math.nan if value is None else value
        if s.get("tip_rmse_mm") is not None or name in ("replayed", "live"):
            tip = s.get("tip_rmse_mm")
            table["tip RMSE [mm]"] = math.nan if tip is None else tip
        tables.append((_LABELS[name], table))
    return tables


def report_arm_recording(path: str | Path, out_dir: str | Path, robot: Robot,
                         replayed: ArmReplay | None = None) -> Path:
    """Write the arm's figures and index.html (the module's docstring) to ``out_dir``.

    Parameters
    ----------
    path : str or Path
        The arm's recording (MCAP).
    out_dir : str or Path
        Created if missing.
    robot : Robot
        Its robot file (services.runtime.robot_file.load_robot).
    replayed : ArmReplay, optional
        replay_arm(path, robot, keep_series=True) already run (else run here).

    Returns
    -------
    Path
        The page, ``out_dir/index.html``.

    Raises
    ------
    RecordingError
        Not a recording of this arm (analysis.chain_replay.read_arm_recording).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    replayed = replayed or replay_arm(path, robot, keep_series=True)
    summary, series = replayed.as_json(), replayed.series
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    truth_t, truth_q, _ = series["truth"]
    has_truth = truth_t.size >= 2
    estimates = {name: series[name] for name in ("live", "replayed") if series[name][0].size}
    figures: list[tuple[str, str]] = []
    deg = np.degrees
    min_bend = math.radians(DIRECTION_MIN_BEND_DEG)
    settle_s = summary["settle_s"]

    def save(fig, name: str, caption: str) -> None:  # noqa: ANN001 - a matplotlib Figure
        fig.tight_layout()
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        figures.append((name, caption))

    for j in range(robot.chain.n_segments):
        panels = 3 if has_truth else 2
        settled: list[np.ndarray] = []   # the error panel's values after settle_s: its scale
        fig, axes = plt.subplots(panels, 1, figsize=(8, 2.6 * panels), sharex=True)
        ax_bend, ax_dir = axes[0], axes[1]
        if has_truth:
            bend, direction = _bend_direction(truth_q, j)
            ax_bend.plot(truth_t, deg(bend), color="k", lw=1.2, label="truth")
            ax_dir.plot(truth_t, deg(np.where(bend > min_bend, direction, np.nan)), color="k",
                        lw=1.2, label="truth")
        for name, (t, q, sigma) in estimates.items():
            bend, direction = _bend_direction(q, j)
            line, = ax_bend.plot(t, deg(bend), lw=0.9, label=_LABELS[name])
            if name == "replayed":
                ax_bend.fill_between(t, deg(bend - 2 * sigma[:, j]), deg(bend + 2 * sigma[:, j]),
                                     color=line.get_color(), alpha=0.25, lw=0,
                                     label="replayed +-2 sigma")
            ax_dir.plot(t, deg(np.where(bend > min_bend, direction, np.nan)), lw=0.9,
                        color=line.get_color(), label=_LABELS[name])
            if has_truth:
                inside = (t >= truth_t[0]) & (t <= truth_t[-1])
                true_bend = np.hypot(np.interp(t[inside], truth_t, truth_q[:, 2 * j]),
                                     np.interp(t[inside], truth_t, truth_q[:, 2 * j + 1]))
                error = bend[inside] - true_bend
                axes[2].plot(t[inside], deg(error), lw=0.8, color=line.get_color(),
                             label=_LABELS[name])
                settled.append(np.abs(error[t[inside] >= settle_s]))
                if name == "replayed":
                    band = 2 * sigma[inside, j]
                    axes[2].fill_between(t[inside], deg(-band), deg(band), alpha=0.2,
                                         color=line.get_color(), lw=0, label="+-2 sigma")
                    settled.append(band[t[inside] >= settle_s])
        ax_bend.set_ylabel("bend [deg]")
        ax_bend.legend(loc="upper left", fontsize=7)
        ax_dir.set_ylabel("direction [deg]")
        if has_truth:
            axes[2].set_ylabel("bend error [deg]")
            top = max((float(np.max(v)) for v in settled if v.size), default=0.0)
            if top > 0.0:   # the rest calibration's wide band left to run off the panel
                axes[2].set_ylim(-1.2 * deg(top), 1.2 * deg(top))
            axes[2].legend(loc="upper left", fontsize=7)
        axes[-1].set_xlabel("t [s] (from the first sim/chain_truth)" if has_truth
                            else "t [s] (from the first sensor sample)")
        save(fig, f"segment{j + 1}.png",
             f"Segment {j + 1}: bend with the replayed estimate's +-2 sigma band, bending "
             f"direction (where the bend exceeds {DIRECTION_MIN_BEND_DEG:g} deg)"
             + (", bend error" if has_truth else "; no truth recorded"))
    if has_truth and estimates:
        fig, ax = plt.subplots(figsize=(8, 3.2))
        for name, (t, q, _) in estimates.items():
            te, e = tip_error_mm(robot, t, q, (truth_t, truth_q))
            ax.plot(te, e, lw=0.8, label=_LABELS[name])
        ax.set_xlabel("t [s] (from the first sim/chain_truth)")
        ax.set_ylabel("tip error [mm]")
        ax.legend(loc="upper left", fontsize=7)
        save(fig, "tip_error.png", "The tip's distance from the true tip (forward kinematics "
             "of the estimate and of the truth)")
    title = f"softfuse report: {Path(path).name} ({robot.name}, {robot.chain.n_segments} segments)"
    tables = _tables(summary)
    if not has_truth:
        tables.insert(0, (summary.get("note", "no truth"), {}))
    return write_page(out, title, figures, tables)
