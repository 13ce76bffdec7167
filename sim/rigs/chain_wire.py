"""An arm's draw wires as a chip: one ADS1263 emulator whose inputs carry every wire's wiper,
following sim/chain_truth.

The 3 N wires of an arm of N segments (N <= 3) sit on the inputs the chain_wire service reads
(services.wire.chain_service.wire_inputs: wire i of segment j on AIN 3 (j - 1) + i - 1 unless
its ``inputs`` say otherwise), each measured against AINCOM at AVSS; the pots are excited from
AVDD, so a wire of length l reads l / stroke_m * AVDD volts (ratiometric, as
drivers.ads1263 describes the real pots). The chip is a ``sim.devices.ads1263.Ads1263Emulator``
(the TI ADS1262/ADS1263 datasheet's registers, frames and conversion timing): the service's
driver runs on it unchanged.

The wipers are refreshed whenever the driver writes INPMUX to select the scan's first input
(as sim.rigs.wire does for the planar robot's two): every wire is given the sample of the arm's
wire model (sim.chain_sensors.ChainWireModel: lag, backlash and noise, seeded as ``softfuse
eval --robot-file``'s, ``chain_stream_rng(seed, "wire")``) for the newest ``sim/chain_truth``
extrapolated to that instant (``ChainTruthFollower``), sample index k on the world's clock (one
model sample per k: a second scan within a sample period reads the same one). The lengths are
those the world publishes itself with ``wire_source = "world"``. A dropped model sample (or no
truth yet, or past the scenario's end) makes the transfer fail as a bus error does, and so
does a scan while the scenario's faults (sim.chain_faults) hold any segment's wires out; stuck
wires keep the lengths of their fault's first sample.
"""

from __future__ import annotations

import errno
import time
from collections.abc import Callable

import numpy as np

from services.wire.chain_service import wire_inputs, wire_segments
from sim.chain_scenario import ChainScenario
from sim.chain_sensors import ChainWireModel, chain_stream_rng
from sim.devices.ads1263 import Ads1263Emulator
from sim.rigs.chain_imu import ChainTruthFollower

AINCOM_INDEX = 10  # Ads1263Emulator.inputs: AIN0..AIN9, then AINCOM


class ChainWireRig:
    """An ADS1263 emulator whose inputs carry the wipers of an arm's 3 N draw wires.

    Parameters
    ----------
    scenario : ChainScenario
        Its wire errors, timing and seed; its true robot's geometry (N segments).
    truth : ChainTruthFollower
    stroke_m : float
        The pots' length at full scale [m] (the service's ``stroke_m``).
    inputs : list of int, optional
        The AIN of each wire, segment 1's three first (the service's ``inputs``; empty: its
        default).
    segments : list of int, optional
        The segments whose wires this ADC carries (the service's ``segments``; empty: all).
    source : str, optional
        The scenario file (for a robot given by a relative path).
    vref_v : float
        AVDD - AVSS, the pots' excitation and the reference [V].
    clock : callable
        The wall clock [s since the epoch] a scan starts at (a test's own, to hold it).

    Raises
    ------
    ValueError
        The scenario has no wires.
    """

    def __init__(self, scenario: ChainScenario, truth: ChainTruthFollower, stroke_m: float,
                 inputs: list[int] | None = None, source: str | None = None,
                 vref_v: float = 5.0, clock: Callable[[], float] = time.time,
                 segments: list[int] | None = None) -> None:
        if not scenario.wires:
            raise ValueError(f"arm scenario {scenario.name!r} has no wires (wires = false)")
        chain = scenario.true_robot(source).chain
        #: the segments on this ADC (the service's ``segments``), their rows of the model's
        self.segments = wire_segments(chain.n_segments, list(segments or []), "chain_wire")
        self.inputs = wire_inputs(len(self.segments), list(inputs or []), "chain_wire",
                                  subset=bool(segments))
        self.model = ChainWireModel(scenario.wire, scenario.timing, scenario.duration_s, chain,
                                    chain_stream_rng(scenario.seed, "wire"), scenario.faults)
        self.truth = truth
        self.stroke_m = stroke_m
        self.vref_v = vref_v
        self.clock = clock
        self.adc = Ads1263Emulator(avdd_v=vref_v, on_mux_write=self._on_mux_write)
        self.adc.inputs[AINCOM_INDEX] = 0.0  # AINCOM at AVSS
        self._k = -1
        self._ok = False

    def _on_mux_write(self, inpmux: int) -> None:
        """Selecting the scan's first input starts a new sample; a dropped one fails the
        transfer."""
        if inpmux >> 4 == self.inputs[0] and not self.refresh():
            raise OSError(errno.EIO, "Input/output error (simulated drop)")

    def refresh(self) -> bool:
        """Set every wiper to the model's sample for now; False if there is none (no truth
        yet, before t = 0 or past the scenario's end) or the scenario drops it."""
        state = self.truth.state_at(self.clock())
        if state is None or state.t_s < 0.0:
            return False
        k = int(state.t_s / self.model.stream.period_s)
        if k >= self.model.stream.count:
            return False
        if k != self._k:  # one model sample per k (its lag advanced once)
            self._k = k
            reading = self.model.read(k, state)
            # the ADC cannot leave some of its inputs out: a scan while any segment's wires
            # are out (sim.chain_faults' dropout) fails as a whole
            self._ok = reading is not None and bool(np.isfinite(reading.lengths_m).all())
            if self._ok:
                mine = reading.lengths_m[[j - 1 for j in self.segments]].reshape(-1)
                for ain, length_m in zip(self.inputs, mine, strict=True):
                    self.adc.inputs[ain] = length_m / self.stroke_m * self.vref_v
        return self._ok
