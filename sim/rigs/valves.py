"""pi-low's chips: the MCP4728 driving the regulators, the ADS1263 reading their monitors.

One rig per valve service: the planar robot's follows ``sim/truth`` (``TruthFollower``), an
arm's segment j's follows segment j's chambers in ``sim/chain_truth`` (``SegmentChambers``).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Protocol

from drivers.mcp4728 import MCP4728_ADDRESS
from schemas import SegmentTruth
from sim.devices.ads1263 import Ads1263Emulator
from sim.devices.i2c_bus import EmulatedSMBus

if TYPE_CHECKING:  # the arm's follower, not imported for the planar robot's rig
    from sim.rigs.chain_imu import ChainTruthFollower


class _Chambers(Protocol):
    """What has chamber pressures: sim.sensors.TrueState, schemas.SegmentTruth."""

    pressure_pa: tuple[float, float, float]


class ChamberSource(Protocol):
    """Where the regulators' monitor outputs come from: the true chambers at a wall-clock
    time [s since the epoch] (None before the first truth). ``sim.rigs.truth.TruthFollower``
    (the planar joint) and ``SegmentChambers`` (an arm's segment) are ones."""

    def state_at(self, t_s: float) -> _Chambers | None: ...


class SegmentChambers:
    """Segment ``j``'s chambers (1..N, from the base) in the newest ``sim/chain_truth``."""

    def __init__(self, follower: ChainTruthFollower, j: int) -> None:
        self.follower = follower
        self.j = j

    def state_at(self, t_s: float) -> SegmentTruth | None:
        """The segment's newest truth (its pressures are held, not extrapolated: the world
        publishes them at its control rate, well within the chambers' lag)."""
        with self.follower.lock:
            m = self.follower.truth
        if m is None or len(m.segments) < self.j:
            return None
        return m.segments[self.j - 1]


class _DacBus(EmulatedSMBus):
    """The valve rig's I2C bus: the MCP4728 at its address, and its general-call responder at
    the general call address 0x00 (reset, wake-up, software update)."""

    def __init__(self, dac) -> None:  # noqa: ANN001
        from sim.devices.mcp4728 import GENERAL_CALL_ADDRESS, GeneralCall

        super().__init__()
        self.attach(dac.address, dac)
        self.attach(GENERAL_CALL_ADDRESS, GeneralCall(dac))


class ValveRig:
    """A valve service's chips: an MCP4728 on an emulated I2C bus (at ``dac_address``), whose
    outputs set the simulated regulators (``publish(set_points_pa)`` once all the regulator
    channels' outputs have been updated since the last publication: once per transaction that
    writes them together, once after the last of one-channel writes), and an ADS1263 reading
    the three regulators' monitor outputs, which follow ``truth``'s chamber pressures."""

    def __init__(self, truth: ChamberSource, itv, monitor_inputs: list[int],  # noqa: ANN001
                 dac_channels: list[int], publish,  # noqa: ANN001
                 dac_address: int = MCP4728_ADDRESS) -> None:
        from sim.devices.mcp4728 import Mcp4728Emulator

        self.truth = truth
        self.itv = itv
        self.monitor_inputs = monitor_inputs
        self.dac_channels = dac_channels
        self.publish = publish
        self._regulator_channels = frozenset(dac_channels)
        self._updated: set[int] = set()  # regulator outputs updated since the last publish
        # the address is 1100 A2 A1 A0: its low bits are the chip's address bits
        self.dac = Mcp4728Emulator(address_bits=dac_address - MCP4728_ADDRESS,
                                   on_output=self._on_output)
        self.bus = _DacBus(self.dac)
        self.adc = Ads1263Emulator(on_mux_write=self._refresh_monitors)
        self.spi = self

    def _on_output(self, channels: frozenset[int]) -> None:
        """The DAC updated ``channels``' outputs (one transaction, general call or LDAC edge):
        when every regulator channel has been updated since the last publication, publish the
        set points the regulators now see."""
        self._updated |= channels & self._regulator_channels
        if self._updated == self._regulator_channels:
            self._updated = set()
            set_points = [self.itv.pressure_from_command(self.dac.volts(ch))
                          for ch in self.dac_channels]
            self.publish((set_points[0], set_points[1], set_points[2]))

    def _refresh_monitors(self, inpmux: int) -> None:
        """INPMUX written: a new monitor reading starts (the emulator restarts its conversion,
        readable after the datasheet's first-conversion latency)."""
        state = self.truth.state_at(time.time())
        if state is not None:
            for ain, p in zip(self.monitor_inputs, state.pressure_pa, strict=True):
                self.adc.inputs[ain] = self.itv.monitor_volts(p)

    def xfer2(self, data: list[int]) -> list[int]:
        """The ADS1263's SPI device (CS tied to spidev's own)."""
        return self.adc.xfer2(data)
