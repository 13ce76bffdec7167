"""An arm's open-loop world beside its fusion: the world's pieces from a forked process, and
the readings handed on in the order the fusion takes them (issue 17's cost target).

Open loop, the world (sim.chain_scenario.simulate: plant, IMUs, wires, mocap) does not depend
on the estimates, so it can run in a second process while this one runs the chain fusion on
what it has sent so far, as analysis.evaluation pipelines the planar eval. Here:

``world_pieces(scenario, chunk_s, pipeline)``
    the world in pieces of ``chunk_s`` of true time (sim.chain_scenario.OpenLoopWorld), each
    a ``WorldPiece``: its OpenLoopRun and ``complete_until_s``, a stamp before which every
    reading the fusion will ever get has now been handed over (the least stamp of the IMU and
    wire samples still to come: stamps are time plus jitter plus the host's offset, so a
    later sample can carry an earlier stamp). Pipelined (``pipeline=None``: when a fork
    can: ``analysis.forked_world.can_fork_world``), a forked process simulates and sends the
    pieces as arrays; else one piece, this process's simulate.
``StampOrderedFeed``
    takes the pieces' IMU and wire readings and gives, tick by tick, those stamped at or
    before the tick in the order analysis.chain_eval's run_estimator offers them (stamp, the
    IMU before the wires at a tie, then sample order), once ``ready(t)``.

``join_runs`` of the pieces' runs is the run ``simulate`` gives, to the last bit (the pieces
cross the process boundary as float64 arrays): the truth and the baselines are unchanged.

``after``: work on the whole run that the world process does once it has sent its last piece
(the fusion is then still catching up, so the world's core has time to spare: the eval's
single-sensor baselines); its result is ``WorldPieces.after_result`` once the pieces are all
taken, the same as ``after(join_runs(runs))`` in this process would give.

May import numpy and sim.* (analysis/ may import everything).
"""

from __future__ import annotations

import dataclasses
import heapq
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from analysis.forked_world import can_fork_world, forked_world
from sim.chain_scenario import (
    ChainScenario,
    OpenLoopRun,
    OpenLoopWorld,
    join_runs,
    load_chain_machine_code,
    simulate,
)
from sim.chain_sensors import (
    ChainImuReading,
    ChainMocapReading,
    ChainSensorSuite,
    ChainWireReading,
)

#: true time [s] per piece the world process sends
CHUNK_S = 0.5
#: the readings' kinds, in the order run_estimator breaks a tie of stamps
FUSED_KINDS = ("imu", "wire")
_READING_TYPES = {"imu": ChainImuReading, "wire": ChainWireReading, "mocap": ChainMocapReading}


@dataclass(frozen=True, slots=True)
class WorldPiece:
    """One piece of the world: its run (sim.chain_scenario.OpenLoopWorld.pieces') and the stamp
    [s] before which every IMU and wire reading of the whole run is in this piece or an
    earlier one (math.inf after the last)."""

    run: OpenLoopRun
    complete_until_s: float


def fused_stamps_after(suite: ChainSensorSuite) -> tuple[np.ndarray, np.ndarray]:
    """The least stamp of the fused readings (IMU, wires; dropped samples left out) taken at
    or after each time: ``(times_s, least_stamp_s)``, both (S,) sorted by time, so that the
    readings still to come after true time T are stamped at or after
    ``least_stamp_s[searchsorted(times_s, T, "right")]`` (math.inf past the end).

    ``suite``: the world's sensors (sim.chain_scenario.OpenLoopWorld.suite), whose streams
    have drawn their jitter, offsets and drops before anything runs."""
    times, stamps = [], []
    for kind in FUSED_KINDS:
        model = getattr(suite, kind)
        if model is None:
            continue
        stream = model.stream
        kept = [k for k in range(stream.count) if not stream.dropped[k]]
        times.append(np.array([stream.time_s(k) for k in kept], dtype=float))
        stamps.append(np.array([stream.stamp_s(k) for k in kept], dtype=float))
    t, s = np.concatenate(times), np.concatenate(stamps)
    order = np.argsort(t, kind="stable")
    # suffix minimum: the least stamp from each sample on
    return t[order], np.minimum.accumulate(s[order][::-1])[::-1]


def _pack(readings: list | None, kind: str) -> dict | None:
    """A piece's readings of ``kind`` as arrays for the pipe: which are dropped, their
    stamps, each array field stacked."""
    if readings is None:
        return None
    kept = [r for r in readings if r is not None]
    fields = [f.name for f in dataclasses.fields(_READING_TYPES[kind])][1:]
    return {"dropped": np.array([r is None for r in readings], dtype=bool),
            "t_stamp_s": np.array([r.t_stamp_s for r in kept], dtype=float),
            **{name: np.array([getattr(r, name) for r in kept], dtype=float)
               for name in fields}}


def _unpack(packed: dict | None, kind: str) -> list | None:
    """``_pack``'s inverse: the readings (None where dropped), each array a row of the
    stacked ones."""
    if packed is None:
        return None
    cls = _READING_TYPES[kind]
    fields = [f.name for f in dataclasses.fields(cls)][1:]
    stamps = packed["t_stamp_s"].tolist()
    out: list = []
    i = 0
    for dropped in packed["dropped"].tolist():
        if dropped:
            out.append(None)
            continue
        out.append(cls(stamps[i], *(packed[name][i] for name in fields)))
        i += 1
    return out


def _pack_run(run: OpenLoopRun) -> dict:
    return {"t_s": run.t_s, "q_rad": run.q_rad, "qd_rad_per_s": run.qd_rad_per_s,
            "pressure_pa": run.pressure_pa,
            **{kind: _pack(getattr(run, kind), kind) for kind in _READING_TYPES}}


def _unpack_run(packed: dict) -> OpenLoopRun:
    return OpenLoopRun(t_s=packed["t_s"], q_rad=packed["q_rad"],
                       qd_rad_per_s=packed["qd_rad_per_s"], pressure_pa=packed["pressure_pa"],
                       **{kind: _unpack(packed[kind], kind) for kind in _READING_TYPES})


def _with_promises(world: OpenLoopWorld, stamps_after: tuple[np.ndarray, np.ndarray],
                   chunk_s: float) -> Iterator[WorldPiece]:
    """The world's pieces with their completeness stamps (``stamps_after``: fused_stamps_after
    of its sensors)."""
    times, least = stamps_after
    for run in world.pieces(chunk_s):
        # conservative: the samples after this piece's last state sample are still to come
        # (a few of them may be in it already)
        after = int(np.searchsorted(times, float(run.t_s[-1]), side="right")) if (
            run.t_s.size) else 0
        yield WorldPiece(run, float(least[after]) if after < least.size else math.inf)


def _world_process(world: OpenLoopWorld, stamps_after: tuple[np.ndarray, np.ndarray],
                   chunk_s: float, after: Callable[[OpenLoopRun], object] | None,
                   conn) -> None:  # noqa: ANN001 - a Connection
    """The world's half: every piece as (packed run, complete_until_s), the last with
    math.inf, then ``after`` of the whole run (None without it), then None."""
    try:
        runs, held = [], None
        for piece in _with_promises(world, stamps_after, chunk_s):
            if held is not None:
                conn.send((_pack_run(held.run), held.complete_until_s))
            held = piece
            runs.append(piece.run)
        if held is not None:
            conn.send((_pack_run(held.run), math.inf))
        conn.send(("after", None if after is None or not runs else after(join_runs(runs))))
        conn.send(None)
    finally:
        conn.close()


class WorldPieces:
    """The world's pieces in order (iterate once), and ``after_result``: ``after`` of the
    whole run, set once the pieces are exhausted (the iteration has ended; None before, and
    without ``after``)."""

    def __init__(self, produce: Callable[[WorldPieces], Iterator[WorldPiece]]) -> None:
        self.after_result: object = None
        self._pieces = produce(self)  # a generator: nothing runs before the first piece

    def __iter__(self) -> Iterator[WorldPiece]:
        return self._pieces


def world_pieces(scenario: ChainScenario, *, chunk_s: float = CHUNK_S,
                 sample_hz: float | None = None, pipeline: bool | None = None,
                 after: Callable[[OpenLoopRun], object] | None = None) -> WorldPieces:
    """The open-loop world's pieces in order (the module's docstring), the sensors read.

    Pipelined, the world is set up here (sim.chain_scenario.OpenLoopWorld: the plant's
    substeps, the sensors' errors, the events; this process has time to spare, the world
    process has not) and its compiled kernels loaded (load_chain_machine_code: once per
    process, inherited by every fork), then the world process is forked at once: the
    caller's own set-up runs beside its start.

    Parameters
    ----------
    scenario : ChainScenario
        Open loop (``input = "pressure"``).
    chunk_s : float
        True time per piece [s] when pipelined.
    sample_hz : float, optional
        The state samples' rate [Hz]; the scenario's fusion_rate_hz by default.
    pipeline : bool, optional
        True: a forked process simulates; False: this one, one piece; None: pipelined when
        ``analysis.forked_world.can_fork_world`` says a fork can (two cores, one thread).
    after : callable, optional
        ``after(run)`` on the whole run (an OpenLoopRun), in the world process once its
        pieces are sent (this one's when not pipelined); its result must pickle.

    Returns
    -------
    WorldPieces
        The pieces; the last one's ``complete_until_s`` is math.inf. Raises RuntimeError
        (its exit code) when the world process failed.
    """
    sample_hz = scenario.fusion_rate_hz if sample_hz is None else sample_hz
    if pipeline is None:
        pipeline = can_fork_world()
    if not pipeline:
        return WorldPieces(lambda out: _alone(scenario, sample_hz, after, out))
    world = OpenLoopWorld(scenario, sample_hz=sample_hz, sensors=True)
    load_chain_machine_code()
    stamps = fused_stamps_after(world.suite)
    return WorldPieces(lambda out: _received(world, stamps, chunk_s, after, out))


def _alone(scenario: ChainScenario, sample_hz: float,
           after: Callable[[OpenLoopRun], object] | None,
           out: WorldPieces) -> Iterator[WorldPiece]:
    """The world simulated here, as one piece, then its ``after`` result into ``out``."""
    run = simulate(scenario, sample_hz=sample_hz, sensors=True)
    yield WorldPiece(run, math.inf)
    out.after_result = None if after is None else after(run)


def _received(world: OpenLoopWorld, stamps: object, chunk_s: float,
              after: Callable[[OpenLoopRun], object] | None,
              out: WorldPieces) -> Iterator[WorldPiece]:
    """The world process's pieces as they arrive, then its ``after`` result into ``out``."""
    what = "the arm's world process"
    with forked_world(_world_process, (world, stamps, chunk_s, after), what) as receiver:
        while (message := _received_or_failed(receiver, what)) is not None:
            if message[0] == "after":
                out.after_result = message[1]
                continue
            packed, complete_until_s = message
            yield WorldPiece(_unpack_run(packed), complete_until_s)


def _received_or_failed(receiver, what: str) -> object:  # noqa: ANN001 - a Connection
    """The next message; RuntimeError naming ``what`` if the process ended without its last
    (it failed: its traceback is on stderr above)."""
    try:
        return receiver.recv()
    except EOFError:
        raise RuntimeError(f"{what} ended before its last message (see its error above)"
                           ) from None


class StampOrderedFeed:
    """The fused readings (IMU, wires) of the world's pieces, handed on tick by tick in
    run_estimator's order: by stamp, the IMU before the wires at a tie, then sample order.

    ``add(piece)`` takes a piece's readings (dropped ones skipped); ``ready(t_s)`` says
    whether every reading stamped at or before t_s has been added (t_s before the last
    piece's ``complete_until_s``); ``take(t_s)`` returns those not yet taken, as (kind,
    reading) pairs in that order.
    """

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, int, object]] = []
        self._count = dict.fromkeys(FUSED_KINDS, 0)
        self.complete_until_s = -math.inf

    def add(self, piece: WorldPiece) -> None:
        for rank, kind in enumerate(FUSED_KINDS):
            for r in getattr(piece.run, kind) or ():
                if r is not None:
                    heapq.heappush(self._heap, (r.t_stamp_s, rank, self._count[kind], r))
                    self._count[kind] += 1
        self.complete_until_s = piece.complete_until_s

    def ready(self, t_s: float) -> bool:
        return t_s < self.complete_until_s

    def take(self, t_s: float) -> list[tuple[str, object]]:
        out = []
        while self._heap and self._heap[0][0] <= t_s:
            _, rank, _, r = heapq.heappop(self._heap)
            out.append((FUSED_KINDS[rank], r))
        return out
