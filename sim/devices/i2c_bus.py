"""An emulated I2C bus with the smbus2.SMBus methods the drivers use.

Devices attach at addresses; an address with no device raises ``OSError(121, 'Remote I/O
error')`` as Linux's i2c-dev does when nothing acknowledges.
"""

from __future__ import annotations

import errno
import threading
from typing import Protocol


class I2CDevice(Protocol):
    def write(self, register: int, data: list[int]) -> None: ...

    def read(self, register: int, length: int) -> list[int]: ...


class EmulatedSMBus:
    """The subset of ``smbus2.SMBus`` the drivers need, over emulated devices."""

    def __init__(self) -> None:
        self.devices: dict[int, I2CDevice] = {}
        self.lock = threading.Lock()

    def attach(self, address: int, device: I2CDevice) -> None:
        self.devices[address] = device

    def _device(self, address: int) -> I2CDevice:
        device = self.devices.get(address)
        if device is None:
            raise OSError(errno.EREMOTEIO, "Remote I/O error")
        return device

    def write_i2c_block_data(self, address: int, register: int, data: list[int]) -> None:
        with self.lock:
            self._device(address).write(register, list(data))

    def write_byte_data(self, address: int, register: int, value: int) -> None:
        self.write_i2c_block_data(address, register, [value])

    def read_i2c_block_data(self, address: int, register: int, length: int) -> list[int]:
        if length > 32:
            raise ValueError("smbus block reads are limited to 32 bytes")
        with self.lock:
            return self._device(address).read(register, length)

    def read_byte_data(self, address: int, register: int) -> int:
        return self.read_i2c_block_data(address, register, 1)[0]

    def close(self) -> None:
        """Nothing to release (smbus2.SMBus has close())."""
