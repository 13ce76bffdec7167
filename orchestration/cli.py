"""The ``softfuse`` command."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from orchestration.catalog import (
    EXTRAS,
    SERVICES,
    UnknownService,
    missing_extra,
    service_description,
    service_main,
)
from schemas.config_files import ConfigError
from services.runtime.config import DEFAULT_ROUTER_ENDPOINT
from services.runtime.service import add_identity_arguments, identity_from_args
from services.runtime.signals import stop_event

if TYPE_CHECKING:
    from orchestration.supervisor import Supervisor

DESCRIPTION = """\
softfuse: bending estimation (REKF over IMUs and draw-wire sensors) and LQG control of a
pneumatic soft robot joint, as Zenoh microservices.

Built so far: the message contract, the service runtime, the PCC model and its estimators
(REKF, EKF, UKF, kinematic KF, gyro-driven kinematic), the imu, wire, valves, fusion, lqg and
monitor services over real or emulated chips, the simulated robot, and the tools below."""

JOINT_HELP = ("the robot's joint from a parameter file (`softfuse sysid -o FILE`'s "
              "[params.joint]): the simulated robot's (scaled by the scenario's truth) and the "
              "fusion's and lqg's model (default: table B.1)")


def _run_help() -> str:
    rows = [f"  {name:12s} {service_description(name)}" for name in sorted(SERVICES)]
    return "services:\n" + "\n".join(rows) + "\n\n`softfuse run NAME --help` lists its flags."


def build_parser(describe_services: bool = False) -> argparse.ArgumentParser:
    """The ``softfuse`` parser; ``describe_services``: ``run``'s help lists every service with
    its description (importing each service's module: only for ``softfuse run --help``)."""
    parser = argparse.ArgumentParser(
        prog="softfuse", description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser(
        "sim", help="run the whole system here against the simulated robot",
        description="Embedded router plus every service of hosts.toml's `sim` host as separate "
        "processes; prints live figures and a final table of messages sent and received.",
    )
    p.set_defaults(handler=_sim)
    p.add_argument("--duration", type=float, default=30.0, metavar="S",
                   help="run the experiment for S seconds of plant time (default 30; Ctrl-C stops "
                   "earlier)")
    p.add_argument("--scenario", metavar="NAME",
                   help="scenario of the scenario file (default sine25; with --robot-file "
                        "the robot's NAME_open)")
    p.add_argument("--scenarios", dest="scenarios_file", metavar="FILE",
                   help="scenario file (default: the packaged copy of the benchmark; with "
                        "--robot-file sim/scenarios_arm.toml)")
    p.add_argument("--robot-file", metavar="FILE|NAME",
                   help="an arm of several segments (a robot file's path or a name from "
                        "robots/, e.g. arm3): its simulated world and its chain fusion as "
                        "processes, open loop")
    p.add_argument("--estimator", metavar="NAME", help="rekf (default), ekf, ukf or kf")
    p.add_argument("--joint", metavar="FILE", help=JOINT_HELP)
    p.add_argument("--hosts", metavar="FILE", help="hosts file (default: the packaged one)")
    p.add_argument("--json", action="store_true", help="print one JSON object at the end")

    p = sub.add_parser(
        "eval", help="accuracy tables on simulated time (deterministic per seed)",
        description="Plant, sensors, angle math and estimators in one process on simulated "
        "time: RMSE of every estimator and every single sensor against truth and mocap "
        "(thesis table 4.1). `sweep` covers the scenario file's sweep and writes a PNG like "
        "fig 4.8.",
    )
    p.set_defaults(handler=_eval)
    p.add_argument("scenarios", nargs="*", metavar="SCENARIO",
                   help="scenario names, `all` (default), `sweep`, or `bode [BASE]` (the "
                        "estimate's error over frequency)")
    p.add_argument("--scenarios", dest="scenarios_file", metavar="FILE",
                   help="scenario file (default: the packaged copy of the benchmark)")
    p.add_argument("--estimator", action="append", metavar="NAME",
                   help="rekf, ekf, ukf, kf (repeatable; default all four)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--png", metavar="FILE", help="where `sweep` writes its figure")
    p.add_argument("--jobs", type=int, metavar="N", help="parallel scenarios (default: cores)")
    p.add_argument("--joint", metavar="FILE", help=JOINT_HELP)
    from importlib import resources

    p.add_argument("--family", nargs="?", metavar="FILE",
                   const=str(resources.files("sim").joinpath("family.toml")),
                   help="draw scenarios from a sensor family file (default: the packaged copy "
                        "of the benchmark's family.toml): median and worst RMSE, 2-sigma "
                        "coverage, the worst draw")
    p.add_argument("--draws", type=int, metavar="N",
                   help="with --family: the number of draws (default: the file's)")
    p.add_argument("--seed", type=int, metavar="S",
                   help="with --family: the family's seed (default: the file's)")
    p.add_argument("--robot-file", metavar="FILE",
                   help="an arm of N segments (a robot file's path, or a name of the packaged "
                        "robots/ folder: arm3, arm2) on the arm scenarios (--scenarios, default "
                        "the packaged sim/scenarios_arm.toml): the chain EKF's bend, direction "
                        "and tip RMSE per scenario, closed loop the chain controller's tip "
                        "tracking on that estimate. The file replaces every scenario's robot "
                        "(the fusion's and controller's model and, scaled by the scenario's "
                        "truth, the simulated arm); no SCENARIO: every one of the file whose "
                        "own robot has as many segments, a named one for another number is an "
                        "error. Not with --estimator, --family, --joint, --png")

    p = sub.add_parser("bench", help="time one fusion step of each estimator, and eval's speed")
    p.set_defaults(handler=_bench)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--chain", action="store_true",
                   help="instead: the arm's cost against N = 1..4 segments (robots/arm3.toml's "
                        "segment repeated): the chain fusion's time per step and per second of "
                        "data, eval's speed (wall and CPU, best of 3, a 20 s open-loop twist), "
                        "the chain controller's command() time, and softfuse sim --robot-file's "
                        "latencies (acquisition -> estimate, -> DAC written, p99; a closed-loop "
                        "circle, --chain-sim S seconds per N, 0: none); a table and a plot "
                        "(--png)")
    p.add_argument("--png", metavar="FILE",
                   help="with --chain: where the plot goes (default chain_cost.png)")
    p.add_argument("--chain-max-n", type=int, default=4, help=argparse.SUPPRESS)
    p.add_argument("--chain-duration", type=float, default=20.0, help=argparse.SUPPRESS)
    p.add_argument("--chain-sim", type=float, default=10.0, metavar="S",
                   help="with --chain: simulated seconds of softfuse sim per N for the "
                        "latencies (default 10; 0: not measured)")

    p = sub.add_parser(
        "run", help="run one service in the foreground",
        description=_run_help() if describe_services else "`softfuse run --help` lists them.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("service", metavar="NAME", help="service to run")
    p.add_argument("args", nargs=argparse.REMAINDER, help="the service's own flags")

    p = sub.add_parser("up", help="start one host's services under a supervisor",
                       description="Start the services hosts.toml assigns to HOST (and its "
                       "router), restart any that crash (with backoff), stop all on SIGTERM.")
    p.set_defaults(handler=_up)
    p.add_argument("host", metavar="HOST")
    p.add_argument("--hosts", metavar="FILE", help="hosts file (default: the packaged one)")

    sub.add_parser("router", help="run a standalone Zenoh router (`softfuse router --help`)")

    p = sub.add_parser("log", help="watch, plot (rerun) and record (MCAP) what a robot publishes")
    p.set_defaults(handler=_log)
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="the robot's router (default tcp/127.0.0.1:7447, where softfuse sim "
                        "serves)")
    p.add_argument("--robot", default="trunk", help="robot name (default trunk)")
    p.add_argument("--keys", metavar="EXPR",
                   help="key expression below softfuse/{robot}/ (default: everything)")
    p.add_argument("--record", metavar="FILE.mcap", help="record every message to MCAP")
    p.add_argument("--rerun", action="store_true", help="plot in a rerun viewer spawned here")
    p.add_argument("--rerun-connect", metavar="URL", help="plot in a running rerun viewer")
    p.add_argument("--rrd", metavar="FILE.rrd", help="write the rerun plots to an .rrd file")
    p.add_argument("--robot-file", metavar="FILE|NAME", help="an arm's robot file (a path or "
                   "a name from robots/): chain/estimate draws its shape in 3-D")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")

    p = sub.add_parser("import", help="make a softfuse recording (MCAP) from other formats")
    fmt = p.add_subparsers(dest="format", metavar="FORMAT", required=True)
    q = fmt.add_parser("csv", help="the recorded-sensor CSV layout of ../shared/data/README.md, "
                       "or a pressure-driven one (pressures.csv)")
    q.set_defaults(handler=_import_csv)
    q.add_argument("folder", metavar="DIR", help="holds imu_<mount>.csv and truth.csv, or "
                   "pressures.csv and truth.csv (and imu_<mount>.csv if there are IMUs)")
    q.add_argument("-o", "--output", metavar="FILE.mcap", required=True)
    q.add_argument("--mount", metavar="NAME", help="which imu_<NAME>.csv (default: the only one)")
    q.add_argument("--rig", metavar="FILE", help="rig file: the IMUs' mounting for imu/angles")
    q.add_argument("--robot", default="trunk", help="robot name in the keys (default trunk)")

    p = sub.add_parser("replay", help="re-publish a recording on Zenoh, or re-run the fusion "
                       "on it offline (--fast)")
    p.set_defaults(handler=_replay)
    p.add_argument("recording", metavar="FILE.mcap")
    p.add_argument("--fast", action="store_true",
                   help="offline, as fast as possible, reporting RMSE against mocap/angle")
    p.add_argument("--speed", type=float, default=1.0, metavar="X",
                   help="re-publish at X times the recorded pace (default 1)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="router to publish through (default tcp/127.0.0.1:7447)")
    p.add_argument("--estimator", action="append", metavar="NAME",
                   help="estimator to run (repeatable; default: the rig's)")
    p.add_argument("--rig", metavar="FILE",
                   help="rig file: mounting and fusion settings (e.g. analysis/rigs/"
                        "imu_hinge.toml, or what softfuse calibrate wrote)")
    p.add_argument("--robot-file", metavar="FILE|NAME",
                   help="an arm's recording: its robot file (a path or a name from robots/, "
                        "e.g. arm3). With --fast, the chain fusion re-run on the recorded "
                        "sensors and scored per segment (bend, direction, 2-sigma coverage, "
                        "tip) against sim/chain_truth, beside the recorded chain/estimate and "
                        "the single-sensor baselines; not with --estimator or --rig")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")

    p = sub.add_parser("calibrate", help="identify each IMU's hinge axis from a recording")
    p.set_defaults(handler=_calibrate)
    p.add_argument("recording", metavar="FILE.mcap")
    p.add_argument("-o", "--output", metavar="RIG.toml", required=True)
    p.add_argument("--rig", metavar="FILE", help="the prior rig file (default: the defaults)")

    p = sub.add_parser("sysid", help="identify the joint (static gains, time constant, K, D, "
                       "alpha, allocation, rest angle, chamber lags) from recordings, with "
                       "intervals, identifiability and held-out validation")
    p.set_defaults(handler=_sysid)
    p.add_argument("recording", metavar="TRAIN.mcap", nargs="*",
                   help="training recordings (one or more)")
    p.add_argument("--validate", metavar="HELD_OUT.mcap", nargs="+", default=[],
                   help="held-out recordings: the model and two least-squares maps scored")
    p.add_argument("--prior", metavar="FILE", help="parameter file whose [params.joint] is "
                   "the prior (default table B.1)")
    p.add_argument("-o", "--output", metavar="FILE.toml",
                   help="parameter file for the fusion and lqg services (--config FILE)")
    p.add_argument("--json", action="store_true", help="the fit as one JSON object")
    p.add_argument("--bench", choices=["speed", "coverage", "arm"],
                   help="instead: the speed benchmark (an hour at 12 Hz), the 20-seed "
                        "coverage check, or the synthetic-arm train/validate run")

    p = sub.add_parser("report", help="the thesis's figures and table 4.1 from a recording "
                       "or an eval JSON: PNGs and index.html")
    p.set_defaults(handler=_report)
    p.add_argument("source", metavar="FILE.mcap|EVAL.json")
    p.add_argument("-o", "--output", metavar="DIR", required=True)
    p.add_argument("--rig", metavar="FILE", help="rig file, to fuse a recording without "
                   "state/estimate")
    p.add_argument("--params", metavar="FILE", help="softfuse sysid's parameter file for fig 3.6")
    p.add_argument("--robot-file", metavar="FILE|NAME",
                   help="an arm's recording: its robot file (a path or a name from robots/): "
                        "per segment the bend (the replayed and the live estimate, +-2 sigma, "
                        "against sim/chain_truth), the direction and the errors, and the tip's "
                        "error; not with --rig or --params")

    for name, text in (("reference", "ask the controller for an angle or chamber pressures "
                                     "(an arm: a tip position or every segment's bend)"),
                       ("estop", "engage (or --rearm) the valves' emergency stop")):
        q = sub.add_parser(name, help=text)
        q.set_defaults(handler=_reference if name == "reference" else _estop)
        q.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help="the robot's router (default tcp/127.0.0.1:7447)")
        q.add_argument("--robot", default="trunk", help="robot name (default trunk)")
        add_identity_arguments(q)
        if name == "reference":
            q.add_argument("--angle-deg", type=float, metavar="DEG", help="closed loop: q_ref")
            q.add_argument("--pressure-psi", type=float, nargs=3, metavar=("P1", "P2", "P3"),
                           help="open loop: chamber pressures")
            q.add_argument("--tip-m", type=float, nargs=3, metavar=("X", "Y", "Z"),
                           help="an arm (chain_lqg): the tip's position [m] in the base frame")
            q.add_argument("--bends-deg", type=float, nargs="+", metavar="DEG",
                           help="an arm (chain_lqg): every segment's bend and bending "
                                "direction [deg], from the base: B1 D1 B2 D2 ...")
            q.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
        else:
            q.add_argument("--rearm", action="store_true", help="leave the emergency stop")
            q.add_argument("--reason", default="", help="why (logged by the valves)")

    p = sub.add_parser("acl", help="write Zenoh access control and credentials for a robot")
    p.set_defaults(handler=_acl)
    p.add_argument("directory", metavar="DIR")
    p.add_argument("--tls", action="store_true",
                   help="also a private CA and a certificate per identity (mutual TLS)")
    p.add_argument("--router-name", action="append", metavar="NAME",
                   help="a name the router is reached by (default localhost); repeatable")
    p.add_argument("--router-ip", action="append", metavar="ADDR",
                   help="an address the router is reached at (default 127.0.0.1); repeatable")

    p = sub.add_parser("supervise", help="run one process of a host under the supervisor "
                       "(what each systemd unit runs)",
                       description="Start process NAME of hosts.toml's HOST (a service, or "
                       "`router`), restart it as `softfuse up` would; exit 2 if it exits with a "
                       "configuration error.")
    p.set_defaults(handler=_supervise)
    p.add_argument("host", metavar="HOST")
    p.add_argument("name", metavar="NAME")
    p.add_argument("--hosts", metavar="FILE", help="hosts file (default: the packaged one)")

    p = sub.add_parser("units", help="write systemd unit files for one host's services")
    p.set_defaults(handler=_units)
    p.add_argument("host", metavar="HOST")
    p.add_argument("--hosts", metavar="FILE", help="hosts file (default: the packaged one)")
    p.add_argument("-o", "--output", metavar="DIR", help="write files here (default: print)")
    return parser


# ---- one handler a command: (args) -> exit code; each imports its trade when it runs ------

def _sim(args: argparse.Namespace) -> int:
    if args.robot_file is not None:
        if args.estimator or args.joint:
            print("softfuse sim: --estimator and --joint do not go with --robot-file (the arm "
                  "has its own chain EKF and its robot file's model)", file=sys.stderr)
            return 2
        from orchestration.arm_sim_command import run_arm_sim

        return run_arm_sim(args.robot_file, args.duration, args.json, args.hosts,
                           args.scenario, args.scenarios_file)
    from orchestration.sim_command import run_sim

    return run_sim(args.duration, args.json, args.hosts, args.scenario or "sine25",
                   args.scenarios_file, args.estimator, args.joint)


def _eval(args: argparse.Namespace) -> int:
    if args.robot_file is not None:
        return _eval_arm(args)
    if args.family is not None and args.joint:
        print("softfuse eval: --joint does not go with --family (yet)", file=sys.stderr)
        return 2
    if args.family is not None:
        from analysis.family import run_family

        return run_family(args.family, args.scenarios, args.scenarios_file, args.estimator,
                          args.draws, args.seed, args.json, args.jobs)
    if args.draws is not None or args.seed is not None:
        print("softfuse eval: --draws and --seed go with --family", file=sys.stderr)
        return 2
    from analysis.eval_command import run_eval

    return run_eval(args.scenarios, args.scenarios_file, args.estimator, args.json, args.png,
                    args.jobs, args.joint)


def _eval_arm(args: argparse.Namespace) -> int:
    """``softfuse eval --robot-file``: the arm's evaluation (analysis.chain_eval_command)."""
    clashes = [flag for flag, given in (
        ("--estimator", args.estimator), ("--family", args.family is not None),
        ("--joint", args.joint), ("--png", args.png), ("--draws", args.draws is not None),
        ("--seed", args.seed is not None)) if given]
    if clashes:
        verb = "does" if len(clashes) == 1 else "do"
        print(f"softfuse eval: {', '.join(clashes)} {verb} not go with --robot-file (an arm "
              "has one estimator, the chain EKF, and its model is the robot file)",
              file=sys.stderr)
        return 2
    from analysis.chain_eval_command import run_chain_eval

    return run_chain_eval(args.robot_file, args.scenarios_file, args.scenarios, args.json,
                          args.jobs)


def _bench(args: argparse.Namespace) -> int:
    if not args.chain and (args.png is not None or args.chain_max_n != 4
                           or args.chain_duration != 20.0 or args.chain_sim != 10.0):
        print("softfuse bench: --png goes with --chain", file=sys.stderr)
        return 2
    from analysis.bench import run_bench
    from orchestration.arm_sim_latency import sim_latency

    return run_bench(args.json, chain=args.chain, png=args.png, chain_max_n=args.chain_max_n,
                     chain_duration_s=args.chain_duration, chain_sim_s=args.chain_sim,
                     chain_sim_latency=sim_latency)


def _up(args: argparse.Namespace) -> int:
    from orchestration.hosts import host_processes, host_spec, load_deployment
    from orchestration.supervisor import supervisor_for

    deployment, source = load_deployment(args.hosts)
    spec = host_spec(deployment, args.host, source)
    _run_until_stopped(supervisor_for(host_processes(deployment, args.host, spec),
                                      spec.router[0] if spec.router else None, spec.restart))
    return 0


def _run_until_stopped(supervisor: Supervisor) -> None:
    """Supervise until SIGINT or SIGTERM (or every child has a configuration error)."""
    stop_event(supervisor.stop)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    supervisor.run()


def _supervise(args: argparse.Namespace) -> int:
    from orchestration.hosts import host_processes, host_spec, load_deployment
    from orchestration.supervisor import CONFIG_ERROR_EXIT, supervisor_for

    deployment, source = load_deployment(args.hosts)
    spec = host_spec(deployment, args.host, source)
    processes = dict(host_processes(deployment, args.host, spec))
    if args.name not in processes:
        raise ConfigError(source, f"hosts.{args.host}",
                          f"runs no {args.name!r} (it runs: {', '.join(processes)})")
    supervisor = supervisor_for([(args.name, processes[args.name])], None, spec.restart)
    _run_until_stopped(supervisor)
    return CONFIG_ERROR_EXIT if supervisor.given_up() else 0


def _units(args: argparse.Namespace) -> int:
    from orchestration.hosts import host_spec, load_deployment
    from orchestration.units import units

    deployment, source = load_deployment(args.hosts)
    spec = host_spec(deployment, args.host, source)
    for name, text in units(deployment, args.host, spec, args.hosts).items():
        if args.output:
            Path(args.output).mkdir(parents=True, exist_ok=True)
            (Path(args.output) / name).write_text(text)
            print(f"wrote {Path(args.output) / name}")
        else:
            print(f"# {name}\n{text}")
    return 0


def _log(args: argparse.Namespace) -> int:
    from orchestration.log_command import run_log

    return run_log(args.connect or [DEFAULT_ROUTER_ENDPOINT], args.robot, args.keys,
                   args.record, args.rerun, args.rerun_connect, args.rrd, args.duration,
                   args.robot_file)


def _import_csv(args: argparse.Namespace) -> int:
    from analysis.recording_commands import run_import_csv

    return run_import_csv(args.folder, args.output, args.mount, args.rig, args.robot)


def _replay(args: argparse.Namespace) -> int:
    from analysis.recording_commands import run_replay

    return run_replay(args.recording, args.fast, args.estimator, args.rig, args.json,
                      args.speed, args.connect, args.robot_file)


def _reference(args: argparse.Namespace) -> int:
    from orchestration.operator_commands import run_reference

    return run_reference(args.connect or [DEFAULT_ROUTER_ENDPOINT], args.robot, args.angle_deg,
                         args.pressure_psi, args.duration, identity_from_args(args),
                         args.tip_m, args.bends_deg)


def _estop(args: argparse.Namespace) -> int:
    from orchestration.operator_commands import run_estop

    return run_estop(args.connect or [DEFAULT_ROUTER_ENDPOINT], args.robot, args.rearm,
                     args.reason, identity_from_args(args))


def _acl(args: argparse.Namespace) -> int:
    from orchestration.acl import write_acl, write_certificates

    paths = write_acl(args.directory)
    if args.tls:
        paths += write_certificates(args.directory, tuple(args.router_name or ["localhost"]),
                                    tuple(args.router_ip or ["127.0.0.1"]))
    for path in paths:
        print(f"wrote {path}")
    return 0


def _report(args: argparse.Namespace) -> int:
    from analysis.recording_commands import run_report

    return run_report(args.source, args.output, args.rig, args.params, args.robot_file)


def _sysid(args: argparse.Namespace) -> int:
    from analysis.recording_commands import run_sysid

    if args.bench:
        from analysis.sysid_bench import run_bench

        return run_bench(args.bench, args.json)
    return run_sysid(args.recording, args.validate, args.prior, args.output, args.json)


def _calibrate(args: argparse.Namespace) -> int:
    from analysis.recording_commands import run_calibrate

    return run_calibrate(args.recording, args.output, args.rig)


def command_names() -> list[str]:
    """Every ``softfuse`` command (the parser's sub-commands)."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return list(sub.choices)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # `run NAME ...` and `router ...` hand every later flag to the service or router parser
    if len(argv) >= 2 and argv[0] == "run" and not argv[1].startswith("-"):
        try:
            entry = service_main(argv[1])
        except UnknownService as exc:
            print(f"softfuse run: {exc}", file=sys.stderr)
            return 2
        except ModuleNotFoundError as exc:
            if (exc.name or "").split(".")[0] not in EXTRAS:
                raise
            print(f"softfuse run {argv[1]}: {missing_extra(exc)}", file=sys.stderr)
            return 2
        return entry(argv[2:])
    if argv and argv[0] == "router":
        from orchestration.router import main as router_main

        return router_main(argv[1:])
    parser = build_parser(describe_services=argv[:1] == ["run"])
    args = parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 0
    try:
        return handler(args)
    except ConfigError as exc:
        print(f"softfuse {args.command}: configuration error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        if (exc.name or "").split(".")[0] not in EXTRAS:
            raise  # our own code is missing: a broken install, not a user's error
        print(f"softfuse {args.command}: {missing_extra(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
