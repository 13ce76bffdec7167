"""The chain fusion service: one EKF for an arm of N segments on chain/estimate (issue 17).

Runs ``services.fusion.chain_estimator.ChainEstimator`` for the arm of a robot file
(``robot_file``: a path or a name from ``robots/``, as ``softfuse eval --robot-file``) on the
arm's keys (README, "Message contract"):

* ``imu/{device}/raw`` (ImuRaw) of the devices ``base``, ``end1`` ... ``endN`` (N = 1 also
  takes ``tip`` for ``end1``). The messages of one reading round share one ``t_ns``: they are
  grouped by it (``RoundAssembler``) and offered together, (N + 1, 3) each. A round still
  missing a device when a newer round is complete, or ``round_wait_s`` after its first
  message, is offered with that device's rows not finite (the estimator leaves them out and
  counts the round in ``partial``); a message of a round already offered is dropped and counted
  (``late``). IMUs wired to several Pis (``imu_groups``: each host's devices) come in rounds of
  each host's devices on its own clock: each group's rounds are complete on their own, and go
  out merged in stamp order (``RoundAssembler``); the estimator fuses each row at its stamp
  (its other rows left out: counted in its ``partial``).
* ``segment/{j}/wire`` (SegmentWires), j = 1..N, grouped by ``t_ns`` the same way, (N, 3).
* ``segment/{j}/valves/applied`` (PressureCommand: the set points the valve service of segment
  j wrote to its DAC), or ``segment/{j}/valves/measured`` (PressureMeasured) when the
  estimator's ``pressure_input`` is ``"chamber"``: each segment's latest, offered as (N, 3) at
  every change (before the first, 0: the arm at rest).

Every ``1 / estimate_rate_hz`` it estimates at this host's time and publishes ChainEstimate:
per segment (Dx, Dy), their rates and 2 x 2 covariance, bend and direction with their sigmas,
the mount yaw; the tip's position (model.chain_dynamics.forward_kinematics); whether the rest
calibration is done; the newest sample's stamp. Nothing is published before the first sample.
Health's counters: the estimator's dropped, partial and repeated (a stuck device's) samples per
sensor, its channels taken back after an outage per kind (``taken_back.accel`` ...), and this
service's late and unknown-device messages.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import msgspec
import numpy as np

from model.chain_dynamics import forward_kinematics
from schemas import (
    ChainEstimate,
    ImuRaw,
    Message,
    PressureCommand,
    PressureMeasured,
    SegmentEstimate,
    SegmentWires,
    keys,
)
from schemas.config_files import ConfigError
from services.fusion.chain_estimator import ChainEstimator, ChainFusionSettings
from services.runtime import Service, run_service
from services.runtime.robot_file import load_robot

NS = 1e-9
ESTIMATOR_NAME = "chain_ekf"


class ChainFusionParams(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The chain fusion service's settings."""

    robot_file: str = "arm3"  # a robot file's path, or a name from robots/ (arm2, arm3)
    estimate_rate_hz: float = 50.0  # ChainEstimate messages per second
    round_wait_s: float = 0.1  # how long a reading round waits for its missing devices [s]
    #: the IMU devices read together, one list per host (each segment's sensors on its own
    #: Pi: [["base", "end1"], ["end2", "end3"]]); []: one host reads them all
    imu_groups: list[list[str]] = []
    #: the segments whose wires one host reads together ([[1], [2, 3]]); []: one host
    wire_groups: list[list[int]] = []
    estimator: ChainFusionSettings = ChainFusionSettings()

    def __post_init__(self) -> None:
        for name in ("estimate_rate_hz", "round_wait_s"):
            value = getattr(self, name)
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


class RoundAssembler:
    """Messages of one reading round (one ``t_ns``, one row each) put together in stamp order.

    Parameters
    ----------
    n_rows : int
        Rows of a round (the arm's IMUs, or its segments).
    width : int
        Values per row.
    offer : callable
        ``offer(t_s, rows)``, rows (n_rows, width) with a missing row's values NaN; called in
        increasing stamp order.
    wait_s : float
        A round older than the newest one's stamp by this much is offered as it is.
    groups : list of list of int, optional
        The rows that are read together (one host's devices, stamped on its clock), a
        partition of the rows; by default one group of every row. A round holds one group's
        rows and is complete once it has them all; it is offered once every group that is
        alive (a complete round within ``wait_s`` of the newest stamp) has a complete round
        at least as new, so that the hosts' rounds go out merged in stamp order; a round
        missing a row of its group is offered ``wait_s`` after the newest stamp, counted in
        ``partial``.
    """

    def __init__(self, n_rows: int, width: int, offer: Callable[[float, np.ndarray], None],
                 wait_s: float, groups: list[list[int]] | None = None) -> None:
        self.n_rows = n_rows
        self.width = width
        self.offer = offer
        self.wait_ns = int(wait_s * 1e9)
        self.pending: dict[int, np.ndarray] = {}
        self.last_offered_ns = -1
        self.late = 0
        self.partial = 0
        self.groups = [list(g) for g in groups] if groups else [list(range(n_rows))]
        self._group_of = {row: g for g, rows in enumerate(self.groups) for row in rows}
        self._complete_ns = [-1] * len(self.groups)  # each group's newest complete round
        self._newest_ns = -1

    def add(self, t_ns: int, row: int, values: tuple[float, ...] | np.ndarray) -> None:
        """Row ``row`` of the round stamped ``t_ns``."""
        if t_ns <= self.last_offered_ns:
            self.late += 1
            return
        rows = self.pending.get(t_ns)
        if rows is None:
            rows = self.pending[t_ns] = np.full((self.n_rows, self.width), np.nan)
        rows[row] = values
        if len(self.groups) == 1:
            if np.isfinite(rows).all():
                self._flush_until(t_ns)
            else:
                self._flush_until(t_ns - self.wait_ns - 1)
            return
        g = self._group_of[row]
        if np.isfinite(rows[self.groups[g]]).all():
            self._complete_ns[g] = max(self._complete_ns[g], t_ns)
        self._newest_ns = max(self._newest_ns, t_ns)
        alive = [c for c in self._complete_ns if c >= self._newest_ns - self.wait_ns]
        mark = min(alive) if alive else -1
        self._flush_until(max(mark, self._newest_ns - self.wait_ns - 1))

    def _incomplete(self, rows: np.ndarray) -> bool:
        """Whether a round lacks a row of a group it has rows of."""
        have = np.isfinite(rows).all(axis=1)
        return any(have[g].any() and not have[g].all() for g in self.groups)

    def _flush_until(self, t_ns: int) -> None:
        """Offer every pending round stamped up to ``t_ns``, oldest first."""
        for stamp in sorted(s for s in self.pending if s <= t_ns):
            rows = self.pending.pop(stamp)
            if self._incomplete(rows):
                self.partial += 1
            self.last_offered_ns = stamp
            self.offer(stamp * NS, rows)


class ArmInput:
    """The arm's chamber input as one stream from each segment's own messages (its valve
    service's ``segment/{j}/valves/applied`` or ``measured``): every segment's newest, offered
    as (N, 3) at each message, the stamps kept in order across the segments' hosts (a
    message stamped before the last offer is offered at the last offer's stamp)."""

    def __init__(self, n_segments: int, offer: Callable[[float, np.ndarray], None]) -> None:
        self.pressures = np.zeros((n_segments, 3))  # [Pa] before the first: the arm at rest
        self.t_s = -math.inf
        self.offer = offer

    def add(self, t_s: float, segment: int, pressure_pa: tuple[float, float, float]) -> None:
        """Segment ``segment`` (1..N)'s pressures [Pa], stamped t_s [s]."""
        self.pressures[segment - 1] = pressure_pa
        self.t_s = max(self.t_s, t_s)
        self.offer(self.t_s, self.pressures.copy())


def partition(names: list[list], every: list, field: str, source: str) -> list[list[int]]:
    """``names`` (lists of devices or segments read together, one list per host) as rows of
    ``every``'s: a ConfigError naming ``field`` unless each of ``every`` is in exactly one."""
    flat = [x for group in names for x in group]
    if sorted(map(str, flat)) != sorted(map(str, every)) or len(flat) != len(set(flat)):
        raise ConfigError(source, field, f"expected groups that hold each of {every} exactly "
                          f"once (one group per host), got {names}")
    return [[every.index(x) for x in group] for group in names]


def imu_rows(n_segments: int) -> dict[str, int]:
    """The arm's IMU devices and their rows: base 0, end j row j (N = 1: tip too)."""
    rows = {"base": 0, **{f"end{j}": j for j in range(1, n_segments + 1)}}
    if n_segments == 1:
        rows["tip"] = 1
    return rows


def segment_estimates(est, n_segments: int) -> list[SegmentEstimate]:  # noqa: ANN001
    """One SegmentEstimate per segment of a chain_estimator.ChainEstimate, base first."""
    out = []
    for j in range(n_segments):
        a, b = 2 * j, 2 * j + 1
        cov = est.q_cov
        out.append(SegmentEstimate(
            bend_x_rad=float(est.q_rad[a]), bend_y_rad=float(est.q_rad[b]),
            rate_x_rps=float(est.qd_rad_per_s[a]), rate_y_rps=float(est.qd_rad_per_s[b]),
            covariance_rad2=(float(cov[a, a]), float(cov[a, b]), float(cov[b, a]),
                             float(cov[b, b])),
            bend_rad=float(est.bend_rad[j]), bend_sigma_rad=float(est.bend_sigma_rad[j]),
            direction_rad=float(est.direction_rad[j]),
            direction_sigma_rad=float(est.direction_sigma_rad[j]),
            mount_yaw_rad=float(est.mount_yaw_rad[j])))
    return out


class ChainFusionService(Service):
    """Fuse an arm's IMUs, wires and valve set points; publish chain/estimate."""

    NAME = "chain_fusion"
    DESCRIPTION = ("Fuse an arm's imu/*/raw, segment/*/wire and segment/*/valves/applied into "
                   "chain/estimate.")
    Params = ChainFusionParams

    def __init__(self, node, params: ChainFusionParams) -> None:  # noqa: ANN001
        super().__init__(node, params)
        robot = load_robot(params.robot_file)
        self.chain = robot.chain
        self.n = n = robot.chain.n_segments
        self.estimator = ChainEstimator(robot.chain, robot.lags, params.estimator)
        self.lock = threading.Lock()
        self.rows = imu_rows(n)
        self.unknown = 0
        self.newest_ns = 0
        devices = ["base", *(f"end{j}" for j in range(1, n + 1))]
        imu_groups = (partition(params.imu_groups, devices, "imu_groups", self.NAME)
                      if params.imu_groups else None)
        wire_groups = (partition(params.wire_groups, list(range(1, n + 1)), "wire_groups",
                                 self.NAME) if params.wire_groups else None)
        self.imus = RoundAssembler(n + 1, 6, self._offer_imu, params.round_wait_s, imu_groups)
        self.wires = RoundAssembler(n, 3, self._offer_wire, params.round_wait_s, wire_groups)
        self.pressures = ArmInput(n, self.estimator.offer_pressure)
        self.publish = node.publisher(keys.CHAIN_ESTIMATE, ChainEstimate)
        node.stats.report_counters(self._counters)
        chamber = params.estimator.pressure_input == "chamber"
        node.subscribe("imu/*/raw", self._on_imu)
        for j in range(1, n + 1):
            node.subscribe(keys.segment_wire(j), self._on_wire)
            node.subscribe(keys.segment_valves(j, "measured" if chamber else "applied"),
                           self._on_pressure)

    def _counters(self) -> dict[str, int]:
        with self.lock:
            c = self.estimator.counters
            return {**{f"dropped.{k}": v for k, v in c["dropped"].items()},
                    **{f"partial.{k}": v for k, v in c["partial"].items()},
                    **{f"repeated.{k}": v for k, v in c["repeated"].items()},
                    "late.imu": self.imus.late, "late.wire": self.wires.late,
                    "late.step": c["late"],
                    **{f"taken_back.{kind}": sum(counts["taken_back"])
                       for kind, counts in self.estimator.channel_counts().items()},
                    "calibration_without_imus": c["calibration_without_imus"],
                    "unknown_device": self.unknown}

    # the assemblers' offers run under self.lock (from the handlers)
    def _offer_imu(self, t_s: float, rows: np.ndarray) -> None:
        self.estimator.offer_imu(t_s, rows[:, :3], rows[:, 3:])
        self.newest_ns = max(self.newest_ns, int(round(t_s * 1e9)))

    def _offer_wire(self, t_s: float, rows: np.ndarray) -> None:
        self.estimator.offer_wire(t_s, rows)
        self.newest_ns = max(self.newest_ns, int(round(t_s * 1e9)))

    def _on_imu(self, _key: str, m: Message) -> None:
        assert isinstance(m, ImuRaw)
        with self.lock:
            row = self.rows.get(m.device)
            if row is None:
                self.unknown += 1
                return
            self.imus.add(m.t_ns, row, (*m.accel_mps2, *m.gyro_rps))

    def _on_wire(self, _key: str, m: Message) -> None:
        assert isinstance(m, SegmentWires)
        with self.lock:
            self.wires.add(m.t_ns, m.segment - 1, m.lengths_m)

    def _on_pressure(self, key: str, m: Message) -> None:
        assert isinstance(m, PressureCommand | PressureMeasured)
        j = keys.segment_of(keys.relative_key(key))
        if j is None or not 1 <= j <= self.n:
            return
        with self.lock:
            self.pressures.add(m.t_ns * NS, j, m.pressure_pa)

    def run(self) -> None:
        for _ in self.node.every(self.params.estimate_rate_hz):
            with self.lock:
                if not self.newest_ns:
                    continue
                est = self.estimator.estimate(self.node.now_ns() * NS)
                newest_ns = self.newest_ns
            tip = forward_kinematics(est.q_rad, self.chain)[-1][1]
            self.publish.put(ChainEstimate(
                t_ns=int(round(est.t_s * 1e9)), estimator=ESTIMATOR_NAME,
                segments=segment_estimates(est, self.n),
                tip_position_m=(float(tip[0]), float(tip[1]), float(tip[2])),
                calibrated=bool(est.calibrated), t_newest_sample_ns=newest_ns,
                t_published_ns=time.time_ns()))


def main(argv: list[str] | None = None) -> int:
    return run_service(ChainFusionService, argv)
