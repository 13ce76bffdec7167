"""The chain controller service: an arm toward chain/reference (issue 17, item 5 running).

Runs ``services.lqg.chain_control.ChainController`` for the arm of a robot file (the robot
file's model, not the truth) on every ``chain/estimate`` (once its rest calibration is done
and a ``chain/reference`` has come). A tip reference (mode ``tip``): least-pressure inverse
kinematics of the tip, then as for bends; a bends reference (mode ``bends``: every segment's
(Dx, Dy) and rates, ``softfuse reference --bends-deg``): static and damping feedforward
through the chambers' lag, gain-scheduled LQR, allocation per segment in [0, p_max]. A bends
reference with another number of segments than the robot file's, or asking a segment for more
than ``max_bend_deg``, is dropped and counted (``reference_segments_mismatch``,
``reference_out_of_range``). Each step's set points go out as ``segment/{j}/valves/command``
(PressureCommand, ``t_source_ns`` the newest sample behind the estimate). Until then, and
while the estimate or the reference is older than ``stale_s``, it sends nothing: each
segment's valve service (``valves`` with ``segment = j``; ``valves.j`` on one host, as
``softfuse sim --robot-file`` runs them) vents on its watchdog when its commands stop, and is
armed again by the next.
"""

from __future__ import annotations

import logging
import math
import threading
import time

import msgspec
import numpy as np

from schemas import (
    ChainEstimate,
    ChainReference,
    ChainReferenceMode,
    Message,
    PressureCommand,
    keys,
)
from services.lqg.chain_control import ChainController, ChainControlSettings
from services.runtime import Service, run_service
from services.runtime.robot_file import load_robot

log = logging.getLogger("softfuse")
NS = 1e-9


class ChainLqgParams(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The chain controller service's settings."""

    robot_file: str = "arm3"  # a robot file's path, or a name from robots/ (arm2, arm3)
    stale_s: float = 0.5  # an estimate or reference older than this stops the commands [s]
    #: a bends reference asking a segment for more than this is dropped and counted [deg]
    max_bend_deg: float = 90.0
    controller: ChainControlSettings = ChainControlSettings()

    def __post_init__(self) -> None:
        if not self.stale_s > 0.0:
            raise ValueError(f"stale_s must be > 0, got {self.stale_s!r}")
        if not 0.0 < self.max_bend_deg <= 180.0:
            raise ValueError(f"max_bend_deg must be in (0, 180], got {self.max_bend_deg!r}")


class ChainLqgService(Service):
    """chain/estimate and chain/reference -> segment/{j}/valves/command."""

    NAME = "chain_lqg"
    DESCRIPTION = ("Steer an arm (its tip, or every segment's bend): chain/estimate and "
                   "chain/reference -> segment/*/valves/command.")
    Params = ChainLqgParams

    def __init__(self, node, params: ChainLqgParams) -> None:  # noqa: ANN001
        super().__init__(node, params)
        robot = load_robot(params.robot_file)
        self.n = robot.chain.n_segments
        self.controller = ChainController(robot.chain, robot.lags, params.controller)
        self.lock = threading.Lock()
        self.reference: ChainReference | None = None
        self.wake = threading.Event()
        self.estimate: ChainEstimate | None = None
        self.commands = [node.publisher(keys.segment_valves(j, "command"), PressureCommand)
                         for j in range(1, self.n + 1)]
        node.subscribe(keys.CHAIN_ESTIMATE, self._on_message)
        node.subscribe(keys.CHAIN_REFERENCE, self._on_message)

    def _on_message(self, _key: str, m: Message) -> None:
        with self.lock:
            if isinstance(m, ChainReference):
                if m.mode == ChainReferenceMode.BENDS and len(m.segments) != self.n:
                    self.node.stats.count("reference_segments_mismatch")
                    log.warning("chain/reference names %d segments, the arm has %d: dropped",
                                len(m.segments), self.n)
                    return
                if m.mode == ChainReferenceMode.BENDS and max(
                        math.hypot(r.bend_x_rad, r.bend_y_rad) for r in m.segments) > (
                        math.radians(self.params.max_bend_deg)):
                    self.node.stats.count("reference_out_of_range")
                    return
                self.reference = m
            elif isinstance(m, ChainEstimate) and len(m.segments) == self.n:
                self.estimate = m
                self.wake.set()

    def run(self) -> None:
        stale_ns = int(self.params.stale_s * 1e9)
        stepped_ns = 0
        while not self.node.stop.is_set():
            if not self.wake.wait(0.1):
                continue
            self.wake.clear()
            with self.lock:
                est, ref = self.estimate, self.reference
            now_ns = self.node.now_ns()
            if (est is None or ref is None or not est.calibrated or est.t_ns <= stepped_ns
                    or now_ns - est.t_ns > stale_ns or now_ns - ref.t_ns > stale_ns):
                continue
            stepped_ns = est.t_ns
            q = np.array([c for s in est.segments for c in (s.bend_x_rad, s.bend_y_rad)])
            qd = np.array([c for s in est.segments for c in (s.rate_x_rps, s.rate_y_rps)])
            if ref.mode == ChainReferenceMode.BENDS:
                set_points = self.controller.command_bends(
                    est.t_ns * NS, q, qd,
                    np.array([c for r in ref.segments for c in (r.bend_x_rad, r.bend_y_rad)]),
                    np.array([c for r in ref.segments for c in (r.rate_x_rps, r.rate_y_rps)]))
            else:
                set_points = self.controller.command(
                    est.t_ns * NS, q, qd, np.array(ref.tip_position_m),
                    np.array(ref.tip_velocity_mps))
            t_ns = time.time_ns()
            for j, pub in enumerate(self.commands):
                pub.put(PressureCommand(t_ns=t_ns,
                                        pressure_pa=tuple(map(float, set_points[j])),
                                        t_source_ns=est.t_newest_sample_ns))


def main(argv: list[str] | None = None) -> int:
    return run_service(ChainLqgService, argv)
