"""pi-high's IMUs: two BNO055 emulators (0x28 base, 0x29 tip) on one emulated I2C bus.

Each chip is attached as a ``sim.rigs.powered_bno055.PoweredBno055``: its data read asks this
rig for the current sample, and, given a ``power_dir``, it keeps its registers there
(``bno055-0xNN.json``) across the imu service's restarts, as a real chip keeps them while it
has power.
"""

from __future__ import annotations

import time
from pathlib import Path

from drivers.bno055 import BASE_ADDRESS, TIP_ADDRESS
from sim.devices.bno055 import Bno055Emulator
from sim.devices.i2c_bus import EmulatedSMBus
from sim.rigs.powered_bno055 import PoweredBno055, power_file
from sim.rigs.truth import TruthFollower
from sim.scenario import Scenario
from sim.sensors import ImuModel, stream_rng


class ImuRig:
    """Two BNO055 emulators (0x28 base, 0x29 tip) on one emulated I2C bus."""

    def __init__(self, scenario: Scenario, truth: TruthFollower,
                 power_dir: Path | None = None) -> None:
        self.model = ImuModel(scenario, scenario.true_joint(), stream_rng(scenario, "imu"))
        self.truth = truth
        # as real parts often do, the chips NACK the SYS_TRIGGER write that resets them
        self.base = Bno055Emulator(nack_reset_write=True)
        self.tip = Bno055Emulator(nack_reset_write=True)
        self.bus = EmulatedSMBus()
        for address, chip in ((BASE_ADDRESS, self.base), (TIP_ADDRESS, self.tip)):
            self.bus.attach(address, PoweredBno055(chip, self._refresh,
                                                   power_file(power_dir, f"0x{address:02x}")))
        self._k = -1
        self._ok = True

    def _refresh(self) -> bool:
        now = time.time()
        state = self.truth.state_at(now)
        if state is None:
            return False
        # sample index on the plant's clock, as in softfuse eval: same k, same sensor errors
        k = int(state.t_s / self.model.stream.period_s) % self.model.stream.count
        if k != self._k:  # one model sample feeds both chips
            self._k = k
            reading = self.model.read(k, state)
            self._ok = reading is not None
            if reading is not None:
                self.base.set_sample(reading.accel_base_mps2, reading.gyro_base_rps)
                self.tip.set_sample(reading.accel_tip_mps2, reading.gyro_tip_rps)
        return self._ok
