"""A BNO055 emulator as the IMU rigs attach it: fed on its data read, and kept powered.

Both IMU rigs (sim.rigs.imu: pi-high's two chips on one bus; sim.rigs.chain_imu: an arm's N + 1
behind a TCA9548A) attach each ``sim.devices.bno055.Bno055Emulator`` to its bus through a
``PoweredBno055``, which does the two things a rig adds to the chip:

* **the sample of now.** A read of the data registers (ACC_DATA on page 0; page 1's 0x08 is
  ACC_Config, a configuration read) first asks the rig's ``refresh()`` for the current sample;
  when it has none (the scenario drops it, or there is no truth yet), the read fails as a
  NACK does (EREMOTEIO), as a real chip that misses a transfer.
* **power across processes.** Real chips keep their registers while they have power, and the
  service that drives them may crash and restart. Given a file (``kept_at``), the chip's state
  (``Bno055Emulator.retained``) is written there after every write, a NACKed one included (a
  NACKed reset write has still reset the chip); a PoweredBno055 made later on the same file
  (the restarted service's rig) finds the chip as it was left. The file is replaced whole
  (written beside it, then renamed), so a process killed mid-write leaves the previous state.
"""

from __future__ import annotations

import errno
import json
import os
from collections.abc import Callable
from pathlib import Path

from drivers.bno055 import ACC_DATA
from sim.devices.bno055 import Bno055Emulator


class PoweredBno055:
    """``chip`` on a rig's bus: ``refresh()`` before its data are read, its state kept in
    ``kept_at`` (None: each process powers it on afresh).

    Parameters
    ----------
    chip : Bno055Emulator
    refresh : callable
        ``refresh() -> bool``: set the chip's sample for now (``Bno055Emulator.set_sample``);
        False when there is none.
    kept_at : Path, optional
        The chip's state file (``power_file`` names one per chip); restored now if it exists.
    """

    def __init__(self, chip: Bno055Emulator, refresh: Callable[[], bool],
                 kept_at: Path | None = None) -> None:
        self.chip = chip
        self.refresh = refresh
        self.kept_at = kept_at
        if kept_at is not None and kept_at.exists():
            chip.restore(json.loads(kept_at.read_text()))

    def write(self, register: int, data: list[int]) -> None:
        try:
            self.chip.write(register, data)
        finally:  # a NACKed reset write has still reset the chip
            self._keep()

    def read(self, register: int, length: int) -> list[int]:
        if register == ACC_DATA and self.chip.page == 0 and not self.refresh():
            raise OSError(errno.EREMOTEIO, "Remote I/O error (simulated drop)")
        return self.chip.read(register, length)

    def _keep(self) -> None:
        if self.kept_at is None:
            return
        part = self.kept_at.with_suffix(".part")
        part.write_text(json.dumps(self.chip.retained()))
        os.replace(part, self.kept_at)


def power_file(power_dir: Path | None, name: str) -> Path | None:
    """The state file of the chip ``name`` in ``power_dir`` (None without a folder):
    ``bno055-{name}.json``."""
    return None if power_dir is None else Path(power_dir) / f"bno055-{name}.json"
