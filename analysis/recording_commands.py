"""``softfuse import csv``, ``softfuse replay`` and ``softfuse calibrate``: recordings in, figures
and rig files out. Every user error is one line on stderr and exit status 2."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import msgspec

from analysis.rig import load_rig
from recording.csv_import import CsvLayoutError, import_folder
from recording.mcap_file import RecordingError, RecordingWriter
from services.fusion.estimators import ESTIMATORS


def _fail(command: str, message: str) -> int:
    print(f"softfuse {command}: {message}", file=sys.stderr)
    return 2


def run_import_csv(folder: str, output: str, mount: str | None, rig_file: str | None,
                   robot: str) -> int:
    rig = load_rig(rig_file)
    out = Path(output)
    partial = out.with_name(out.name + ".partial")
    try:
        with RecordingWriter(partial) as writer:
            counts = import_folder(folder, writer, mount, rig.imu, robot)
    except CsvLayoutError as exc:
        partial.unlink(missing_ok=True)
        return _fail("import", str(exc))
    partial.replace(out)
    total = sum(counts.values())
    print(f"wrote {out}: {total} messages")
    for key, n in sorted(counts.items()):
        print(f"  {key:40s} {n:7d}")
    return 0


def run_replay(path: str, fast: bool, estimators: list[str] | None, rig_file: str | None,
               as_json: bool, speed: float = 1.0, connect: list[str] | None = None,
               robot_file: str | None = None) -> int:
    from analysis.replay import replay_offline, republish

    if robot_file is not None:
        return _replay_arm(path, fast, estimators, rig_file, as_json, robot_file)
    if not fast:
        from services.runtime.signals import stop_on_signals

        if not (math.isfinite(speed) and speed > 0):
            return _fail("replay", f"--speed must be > 0, got {speed!r}")
        if estimators:
            return _fail("replay", "--estimator re-runs the fusion offline: add --fast")
        with stop_on_signals() as stop:
            try:
                counts = republish(path, speed, connect or ["tcp/127.0.0.1:7447"], stop)
            except RecordingError as exc:
                return _fail("replay", str(exc))
        print(f"re-published {sum(counts.values())} messages of {path} at {speed:g}x")
        return 0
    for name in estimators or []:
        if name not in ESTIMATORS:
            return _fail("replay", f"no estimator {name!r} (known: {', '.join(ESTIMATORS)})")
    rig = load_rig(rig_file)
    try:
        _not_an_arm("replay", path)
        # the peers (complementary filter; VQF when installed) always run offline: they cost
        # a fraction of the fusion's time and say what the estimate is worth
        result = replay_offline(path, rig, estimators, peers=True)
    except RecordingError as exc:
        return _fail("replay", str(exc))
    if as_json:
        print(json.dumps(result.as_json()))
        return 0
    _print_replay(path, result)
    return 0


def _not_an_arm(command: str, path: str) -> None:
    """RecordingError if ``path`` is an arm's recording (which needs its robot file)."""
    from analysis.chain_replay import arm_evidence

    evidence = arm_evidence(path)
    if evidence is not None:
        raise RecordingError(f"{path}: an arm's recording ({evidence}): give its robot file, "
                             f"softfuse {command} --robot-file FILE|NAME (e.g. arm3)")


def _arm_robot(robot_file: str):  # noqa: ANN202 - services.runtime.robot_file.Robot
    """The robot file --robot-file names, from its absolute path (ConfigError if bad)."""
    from services.runtime.robot_file import load_robot, robot_path

    return load_robot(robot_path(robot_file).resolve())


def _replay_arm(path: str, fast: bool, estimators: list[str] | None, rig_file: str | None,
                as_json: bool, robot_file: str) -> int:
    """``softfuse replay --fast --robot-file``: analysis.chain_replay.replay_arm."""
    from analysis.chain_replay import replay_arm
    from schemas.config_files import ConfigError

    if not fast:
        return _fail("replay", "--robot-file re-runs the arm's chain fusion offline: add --fast "
                     "(without it, replay re-publishes every recorded message, an arm's too, "
                     "and needs no robot file)")
    if estimators or rig_file:
        return _fail("replay", "--estimator and --rig are the planar robot's: an arm has one "
                     "estimator, the chain EKF, and its model is the robot file")
    try:
        result = replay_arm(path, _arm_robot(robot_file))
    except (ConfigError, RecordingError) as exc:
        return _fail("replay", str(exc))
    if as_json:
        print(json.dumps(result.as_json()))
        return 0
    _print_arm_replay(result.as_json())
    return 0


#: the arm's estimates and baselines, as the table names them
_ARM_LABELS = {"replayed": "replayed (offline)", "live": "live chain/estimate",
               "wires": "wires alone", "accel": "accelerometers alone"}


def _number(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _print_arm_replay(r: dict) -> None:
    """The per-segment table of ``softfuse replay --fast --robot-file``."""
    print(f"{r['recording']}: {r['robot']} ({r['n_segments']} segments), "
          f"{r['duration_s']:.1f} s of sensor streams; " + (
              f"scored against {r['truth']} from {r['settle_s']:g} s" if r["truth"]
              else r["note"]))
    replayed = r["replayed"]
    if replayed is not None:
        print(f"  replayed at {r['estimate_rate_hz']:.0f} Hz: {replayed['estimates']} estimates, "
              f"fusion {replayed['estimator_s']:.2f} s ({replayed['real_time_factor']:.0f}x real "
              f"time; the whole replay {r['real_time_factor_total']:.0f}x)"
              + ("" if replayed["calibrated"] else "; the rest calibration never ended"))
    elif "note" in r:
        print(f"  {r['note']}")
    sources = {name: r[name] for name in ("replayed", "live") if r[name] is not None}
    sources.update(r["baselines"])
    head = ("segment", "source", "bend RMSE [deg]", "direction RMSE [deg]", "2-sigma",
            "mean sigma [deg]")
    body = [(str(j + 1), _ARM_LABELS[name], _number(row["bend_rmse_deg"], 3),
             _number(row["direction_rmse_deg"], 2),
             _number(row.get("bend_coverage_2sigma"), 2),
             _number(row.get("mean_bend_sigma_deg"), 3))
            for j in range(r["n_segments"]) for name, s in sources.items()
            for row in (s["segments"][j],)]
    widths = [max(len(row[i]) for row in (head, *body)) for i in range(len(head))]
    for row in (head, *body):
        print("  " + "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())
    if r["truth"]:
        print("  tip RMSE [mm]: " + ", ".join(f"{_ARM_LABELS[name]} "
                                              f"{_number(s['tip_rmse_mm'], 2)}"
                                              for name, s in sources.items()))
    if r.get("replayed_vs_live_bend_rms_deg"):
        print("  replayed - live bend, RMS [deg]: " + " ".join(
            _number(v, 3) for v in r["replayed_vs_live_bend_rms_deg"]))
    if r.get("baselines_not_run"):
        print(f"  baselines not run: {r['baselines_not_run']}")


_LABELS = {"accel": "accelerometer angle alone", "gyro": "integrated gyro alone",
           "complementary": "complementary filter (peer)", "vqf": "VQF 6D (peer)"}


def _cell(value: float, width: int = 9, digits: int = 3) -> str:
    return f"{value:{width}.{digits}f}" if math.isfinite(value) else f"{'n/a':>{width}s}"


def _print_replay(path: str, result) -> None:  # noqa: ANN001 - analysis.replay.ReplayResult
    from analysis.replay import MAX_MOCAP_LAG_S

    if result.picked:
        print(f"{path}: {result.picked}")
    lag = result.mocap_lag_s
    lag_text = (f"mocap/angle lag {lag * 1e3:+.1f} ms (its stamps minus the IMUs', estimated on "
                f"{result.default})" if math.isfinite(lag) else "no mocap/angle to score on")
    print(f"{path}: RMSE against mocap/angle [deg] (default estimator: {result.default}); "
          f"{lag_text}")
    if math.isfinite(lag) and abs(lag) >= MAX_MOCAP_LAG_S - 1e-9:
        print(f"  the lag is at its bound ({MAX_MOCAP_LAG_S:g} s): the estimate does not follow "
              "mocap/angle (a mounting of the opposite sign? --rig)")
    print(f"  {'':30s} {'recorded':>9s} {'lag-corr.':>9s} {'2-sigma':>9s}")
    for name, value in result.rmse_mocap_deg.items():
        coverage = result.coverage_2sigma.get(name)
        print(f"  {_LABELS.get(name, name):30s} {_cell(value)} "
              f"{_cell(result.rmse_mocap_deg_lag_corrected.get(name, math.nan))} "
              + (_cell(coverage) if coverage is not None else ""))
    for name, rows in result.mean_nis.items():
        parts = [f"{row} {_cell(nis, 0, 2)} ({result.rejected_share[name][row]:.1%} rejected)"
                 for row, nis in rows.items()]
        if parts:
            print(f"  mean NIS of {name}: " + ", ".join(parts))
    for name, why in result.peers_unavailable.items():
        print(f"  peer {name} not run: {why}")


def run_calibrate(path: str, output: str, rig_file: str | None) -> int:
    from analysis.calibrate import calibrate, write_calibration

    rig = load_rig(rig_file)
    try:
        new, report = calibrate(path, rig)
    except (RecordingError, ValueError) as exc:
        return _fail("calibrate", str(exc))
    write_calibration(output, new, report, path)
    print(f"wrote {output}")
    print(f"  base axis {tuple(round(v, 4) for v in report['base_axis'])} "
          f"({report['base_axis_moved_deg']:.1f} deg from the prior)")
    print(f"  tip axis  {tuple(round(v, 4) for v in report['tip_axis'])} "
          f"({report['tip_axis_moved_deg']:.1f} deg from the prior)")
    print(f"  median residual of the hinge constraint {report['residual_median_rps']:.4f} "
          f"rad/s over {report['samples']} samples; accelerometer-gyro agreement "
          f"{report['accel_gyro_correlation']:.3f}")
    return 0


def run_sysid(train: list[str], validate: list[str], prior_file: str | None,
              output: str | None, as_json: bool) -> int:
    from analysis.sysid import identify, load_prior, parameter_file
    from model.parameters import NOMINAL

    if not train:
        return _fail("sysid", "give at least one training recording (or --bench)")
    try:
        prior = load_prior(prior_file) if prior_file else NOMINAL
        result = identify(train, validate, prior)
    except (RecordingError, ValueError, OSError) as exc:
        return _fail("sysid", str(exc))
    report = result.report
    if output:
        Path(output).write_text(parameter_file(result, train))
    if as_json:
        print(json.dumps(report))
        return 0
    print(f"sysid: {len(train)} training recording(s), {report['samples']['angles']} mocap "
          f"angles; input: {report['input']}")
    opt = report["optimizer"]
    print(f"  optimiser: status {opt['status']} ({opt['message']}), {opt['nfev']} evaluations")
    print(f"  {'parameter':28s} {'value':>12s} {'95 % interval':>27s}  identifiable")
    for name, p in report["parameters"].items():
        ci = f"[{p['ci95'][0]:11.4g}, {p['ci95'][1]:11.4g}]" if p["ci95"] else "held at prior"
        print(f"  {name:28s} {p['value']:12.5g} {ci:>27s}  {'yes' if p['identifiable'] else 'NO'}")
    selection = report["model_selection"]
    if selection:
        print(f"  model selection (BIC on {selection['effective_samples']:.0f} effective "
              "samples; Delta BIC > 10 supports a term):")
        for term, row in selection["terms"].items():
            print(f"    {term:20s} Delta BIC {row['delta_bic']:10.1f}  "
                  f"{'supported' if row['supported'] else 'NOT supported'} (vs {row['without']})")
    v = report["validation"]
    print(f"  angle RMSE [deg] on {v['on']}: model {v['rmse_deg']['model']:.3f}, static LS "
          f"{v['rmse_deg']['static_ls']:.3f}, lag-filtered LS {v['rmse_deg']['lag_ls']:.3f} "
          f"(tau {v['lag_ls_tau_s']:.3g} s)")
    for row in v["per_recording"]:
        print(f"    {row['recording']}: {row['model']:.3f} / {row['static_ls']:.3f} / "
              f"{row['lag_ls']:.3f}")
    for w in report["warnings"]:
        print(f"  warning: {w}")
    print(f"  {report['seconds']:.1f} s")
    if output:
        print(f"wrote {output}")
    return 0


def run_report(source: str, output: str, rig_file: str | None, params_file: str | None,
               robot_file: str | None = None) -> int:
    from analysis.report import report_eval, report_recording

    if robot_file is not None:
        return _report_arm(source, output, rig_file, params_file, robot_file)
    rig = load_rig(rig_file)
    joint = None
    if params_file:
        from model.parameters import JointParameters
        from services.runtime.config import load_config, load_params

        class _JointOnly(msgspec.Struct, kw_only=True):
            joint: JointParameters

        joint = load_params(load_config(params_file), _JointOnly, params_file).joint
    try:
        if source.endswith(".json"):
            page = report_eval(source, output)
        else:
            _not_an_arm("report", source)
            page = report_recording(source, output, rig, joint)
    except (RecordingError, OSError, ValueError, KeyError) as exc:
        return _fail("report", str(exc))
    print(f"wrote {page}")
    return 0


def _report_arm(source: str, output: str, rig_file: str | None, params_file: str | None,
                robot_file: str) -> int:
    """``softfuse report --robot-file``: analysis.chain_report.report_arm_recording."""
    from analysis.chain_report import report_arm_recording
    from schemas.config_files import ConfigError

    if rig_file or params_file:
        return _fail("report", "--rig and --params are the planar robot's: an arm's model is "
                     "its robot file")
    if source.endswith(".json"):
        return _fail("report", f"{source}: --robot-file reports an arm's recording (MCAP); "
                     "an eval JSON is reported without it")
    try:
        page = report_arm_recording(source, output, _arm_robot(robot_file))
    except (ConfigError, RecordingError, OSError) as exc:
        return _fail("report", str(exc))
    print(f"wrote {page}")
    return 0
