"""An arm's IMUs as chips: N + 1 BNO055 emulators behind a TCA9548A, following sim/chain_truth.

The N + 1 BNO055s of an arm of N segments cannot share one bus (a BNO055 answers at 0x28 or
0x29 only): behind a TCA9548A switch (drivers.tca9548a) IMU i sits on channel i // 2 at 0x28
(i even) or 0x29 (i odd), so two IMUs per channel: base and end 1 on channel 0, ends 2 and 3 on
channel 1, ... (services.imu.chain_service.default_placement, which the service reads). The chips
are ``sim.devices.bno055.Bno055Emulator``s behind ``sim.devices.tca9548a.Tca9548aEmulator``
on one emulated upstream bus, as on the robot's Pi: the chain_imu service's drivers run on them
unchanged.

When a chip's data are read (ACC_DATA on page 0), every chip is given the sample of the arm's
IMU model (sim.chain_sensors.ChainImuModel, seeded as ``softfuse eval --robot-file``'s) for
the newest ``sim/chain_truth`` extrapolated to the read time (``ChainTruthFollower``), sample
index k on the world's clock (one model sample feeds every chip; the same k, the same errors
as the evaluation's); a dropped model sample makes the read fail as a NACK does, and so does
a chip's own read while the scenario's faults (sim.chain_faults) hold it out; a stuck chip
keeps the registers of its fault's first sample. Each chip is
attached as a ``sim.rigs.powered_bno055.PoweredBno055`` (the planar rig's too): given a
``power_dir``, the chips keep their registers there (``bno055-{channel}-0xNN.json``) across the
chain_imu service's restarts, as real chips keep them while they have power.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from schemas import SimChainTruth
from services.imu.chain_service import default_placement
from sim.chain_scenario import ChainScenario
from sim.chain_sensors import ChainImuModel, ChainTrueState, chain_stream_rng
from sim.devices.bno055 import Bno055Emulator
from sim.devices.i2c_bus import EmulatedSMBus
from sim.devices.tca9548a import Tca9548aEmulator
from sim.rigs.powered_bno055 import PoweredBno055, power_file

#: the longest extrapolation of a truth sample [s] (the world publishes at 100 Hz)
MAX_EXTRAPOLATION_S = 0.05


class ChainTruthFollower:
    """The newest sim/chain_truth, extrapolated to a read time (constant q_ddot)."""

    def __init__(self, start_epoch_s: float = 0.0) -> None:
        self.lock = threading.Lock()
        #: the experiment's t = 0 on the wall clock; 0: the first truth's stamp (the world
        #: publishes its t = 0 first)
        self.start_epoch_s = start_epoch_s
        self.truth: SimChainTruth | None = None

    def on_truth(self, _key: str, message: SimChainTruth) -> None:
        with self.lock:
            if not self.start_epoch_s:
                self.start_epoch_s = message.t_ns * 1e-9
            self.truth = message

    def state_at(self, t_s: float) -> ChainTrueState | None:
        """The true state at epoch time t_s, its time counted from the experiment's t = 0
        (None before the first truth)."""
        with self.lock:
            m = self.truth
        if m is None:
            return None
        q = np.array([c for s in m.segments for c in (s.bend_x_rad, s.bend_y_rad)])
        qd = np.array([c for s in m.segments for c in (s.rate_x_rps, s.rate_y_rps)])
        qdd = np.array([c for s in m.segments for c in (s.accel_x_rps2, s.accel_y_rps2)])
        dt = min(max(t_s - m.t_ns * 1e-9, 0.0), MAX_EXTRAPOLATION_S)
        return ChainTrueState(t_s - self.start_epoch_s, q + qd * dt + 0.5 * qdd * dt * dt,
                              qd + qdd * dt, qdd, np.zeros((len(m.segments), 3)))


class ChainImuRig:
    """The arm's IMU chips behind a TCA9548A on one emulated bus (``bus``).

    Parameters
    ----------
    scenario : ChainScenario
        Its IMU errors, timing and seed; its true robot's geometry.
    truth : ChainTruthFollower
    source : str, optional
        The scenario file (for a robot given by a relative path).
    clock : callable
        The wall clock [s since the epoch] a read happens at (a test's own, to hold it).
    power_dir : Path, optional
        Where the chips keep their registers across processes (None: powered on afresh).
    """

    def __init__(self, scenario: ChainScenario, truth: ChainTruthFollower,
                 source: str | None = None, clock: Callable[[], float] = time.time,
                 power_dir: Path | None = None) -> None:
        self.clock = clock
        chain = scenario.true_robot(source).chain
        self.model = ChainImuModel(scenario.imu, scenario.timing, scenario.duration_s, chain,
                                   chain_stream_rng(scenario.seed, "imu"), scenario.faults)
        self.truth = truth
        self.bus = EmulatedSMBus()
        self.mux = Tca9548aEmulator(bus_name="emulated")
        self.mux.attach_to(self.bus)
        self.chips = []
        for channel, address in default_placement(chain.n_segments + 1):
            chip = Bno055Emulator(nack_reset_write=True)
            kept_at = power_file(power_dir, f"{channel}-0x{address:02x}")
            i = len(self.chips)
            self.mux.channels[channel].attach(address, PoweredBno055(
                chip, lambda i=i: self._refresh() and self._chip_ok[i], kept_at))
            self.chips.append(chip)
        self._k = -1
        self._ok = True
        #: per chip, whether the current sample has it (False while a dropout fault holds it)
        self._chip_ok = [True] * len(self.chips)

    def _refresh(self) -> bool:
        state = self.truth.state_at(self.clock())
        if state is None or state.t_s < 0.0:
            return False
        k = int(state.t_s / self.model.stream.period_s)
        if k >= self.model.stream.count:
            return False  # past the scenario's end
        if k != self._k:  # one model sample feeds every chip
            self._k = k
            reading = self.model.read(k, state)
            self._ok = reading is not None
            if reading is not None:
                for i, chip in enumerate(self.chips):
                    # a chip out (sim.chain_faults' dropout: NaN) NACKs its data read
                    self._chip_ok[i] = bool(np.isfinite(reading.accel_mps2[i]).all())
                    if self._chip_ok[i]:
                        chip.set_sample(reading.accel_mps2[i], reading.gyro_rps[i])
        return self._ok
