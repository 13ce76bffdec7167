"""Faults of an arm's sensors: an IMU or a segment's wires that freeze or fall silent.

The planar robot's faults (sim.scenario.Fault) act on its two IMUs together or on its one wire
pair; an arm has N + 1 IMUs and N segments of three wires, each of which can fail alone, as a
real arm's do (one chip's I2C read hangs, one draw-wire's cable snags). A scenario of
sim/scenarios_arm*.toml lists them::

    faults = [ { sensor = "imu.end2", kind = "stuck", from_s = 12.0, for_s = 4.0 } ]

``sensor``: ``"imu"`` (every IMU), ``"imu.base"``, ``"imu.endJ"`` (the IMU on segment J's end,
J = 1..N), ``"wire"`` (every segment's wires) or ``"wire.J"`` (segment J's three). ``kind``:

* ``stuck``: the device's reading repeats exactly, its value at the first sample at or after
  ``from_s``, for ``for_s`` seconds (a hung I2C read returns the last registers; a wire's cable
  that snags holds its length): the samples keep coming, on time, with nothing new in them.
* ``dropout``: the device's samples are missing for ``for_s`` seconds (a NACKing chip, an
  unplugged pot): its rows are NaN (the fusion leaves a non-finite row out), and a sample of
  which every device is out is dropped whole.

A FaultWindow turns a scenario's faults into what the sensor models apply to their arrays,
sample index by sample index (``apply``), the same whether the samples are read one by one
(the emulated chips of ``softfuse sim``) or many at once (``softfuse eval``): a stuck value is
the device's reading at the first sample read in the fault's window (``softfuse eval`` reads
every sample: its first; an emulated chip read a little late: the first it was read at).
"""

from __future__ import annotations

import math
import re
from typing import Literal

import msgspec
import numpy as np

_DEVICE = re.compile(r"^(imu|wire)(?:\.(base|end(\d+)|(\d+)))?$")


class ChainFault(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """One fault of one of an arm's sensors (the module's docstring)."""

    sensor: str
    kind: Literal["stuck", "dropout"]
    from_s: float
    for_s: float

    def __post_init__(self) -> None:
        match = _DEVICE.match(self.sensor)
        if match is None or (match.group(1) == "imu" and match.group(4) is not None) or (
                match.group(1) == "wire" and match.group(2) is not None
                and match.group(4) is None):
            raise ValueError(f"sensor: expected \"imu\", \"imu.base\", \"imu.endJ\", \"wire\" "
                             f"or \"wire.J\" (J = 1..N, a segment), got {self.sensor!r}")
        if self.segment == 0 and self.sensor not in ("imu", "wire", "imu.base"):
            raise ValueError(f"sensor: segments count from 1, got {self.sensor!r}")
        if not (self.from_s >= 0.0 and math.isfinite(self.from_s)):
            raise ValueError(f"from_s: expected a finite time >= 0 [s], got {self.from_s!r}")
        if not (self.for_s > 0.0 and math.isfinite(self.for_s)):
            raise ValueError(f"for_s: expected a duration > 0 [s], got {self.for_s!r}")

    @property
    def stream(self) -> str:
        """"imu" or "wire": the sensor stream it acts on."""
        return self.sensor.split(".")[0]

    @property
    def segment(self) -> int | None:
        """The device's segment J (the IMU on its end, or its wires); 0 for the base IMU;
        None for every device of the stream."""
        match = _DEVICE.match(self.sensor)
        if match.group(2) is None:
            return None
        if match.group(2) == "base":
            return 0
        return int(match.group(3) or match.group(4))

    def rows(self, n_segments: int) -> list[int]:
        """The rows of the stream's (devices, 3) arrays it acts on: for the IMUs row 0 the base
        and row J the end of segment J; for the wires row J - 1 segment J's three."""
        j = self.segment
        if self.stream == "imu":
            return list(range(n_segments + 1)) if j is None else [j]
        return list(range(n_segments)) if j is None else [j - 1]


class FaultWindow:
    """A stream's faults on its sample grid (``period_s``), applied to its readings.

    Parameters
    ----------
    faults : sequence of ChainFault
        The scenario's; those of other streams are ignored.
    stream : str
        "imu" or "wire".
    period_s : float
        The stream's sample period [s]: sample k is at true time k period_s.
    n_segments : int
    """

    def __init__(self, faults, stream: str, period_s: float, n_segments: int) -> None:  # noqa: ANN001
        self.windows = []
        for fault in faults:
            if fault.stream != stream:
                continue
            first = math.ceil(fault.from_s / period_s - 1e-9)
            end = math.ceil((fault.from_s + fault.for_s) / period_s - 1e-9)  # exclusive
            self.windows.append((fault.kind, first, end, fault.rows(n_segments)))
        #: per stuck window (its position), the rows' values at its first sample
        self.held: dict[int, tuple[np.ndarray, ...]] = {}

    def apply(self, ks: range, arrays: tuple[np.ndarray, ...]) -> np.ndarray | None:
        """Apply the faults to the readings of samples ``ks`` in place: ``arrays`` each
        (len(ks), devices, 3), row i sample ks[i]. Returns (len(ks),) bool, True where every
        device is out (the sample is dropped whole), or None without faults."""
        if not self.windows:
            return None
        silent = np.zeros(len(ks), dtype=bool)
        devices = arrays[0].shape[1]
        for w, (kind, first, end, rows) in enumerate(self.windows):
            lo, hi = max(first, ks.start), min(end, ks.stop)
            if lo >= hi:
                continue
            span = slice(lo - ks.start, hi - ks.start)
            if kind == "dropout":
                for a in arrays:
                    a[span, rows] = np.nan
                if len(rows) == devices:
                    silent[span] = True
                continue
            if w not in self.held:  # the first sample read in the window: what it holds
                self.held[w] = tuple(a[span.start, rows].copy() for a in arrays)
            for a, value in zip(arrays, self.held[w], strict=True):
                a[span, rows] = value
        return silent
