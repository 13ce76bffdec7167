"""A BNO055 register-file emulator: pages, modes, zero data in CONFIG, NACK after reset,
auto-increment bursts, unit selection, and an injectable corruption of burst reads (the
Raspberry Pi clock-stretching fault)."""

from __future__ import annotations

import errno
import time
from collections.abc import Callable

RESET_SILENT_S = 0.65
DATA_FIRST, DATA_LAST = 0x08, 0x33  # data registers: zero in CONFIG mode


class Bno055Emulator:
    """Page 0 and page 1 register files of one BNO055, fed by ``set_sample``."""

    def __init__(self, chip_id: int = 0xA0, clock: Callable[[], float] = time.monotonic):
        self.chip_id = chip_id
        self.clock = clock
        self.silent_until = -1.0
        self.corrupt_reads = 0
        self.accel_mps2 = (0.0, 0.0, 9.80665)
        self.gyro_rps = (0.0, 0.0, 0.0)
        self.calib = 0xFF
        self._power_on()

    def _power_on(self) -> None:
        self.page = 0
        self.pages = [bytearray(0x80), bytearray(0x80)]
        p0 = self.pages[0]
        p0[0x00], p0[0x01], p0[0x02], p0[0x03] = self.chip_id, 0xFB, 0x32, 0x0F
        p0[0x3D] = 0x00  # OPR_MODE: CONFIG at power-on
        p0[0x3B] = 0x80  # UNIT_SEL default (Android orientation, m/s^2, dps)

    def set_sample(self, accel_mps2, gyro_rps) -> None:  # noqa: ANN001
        self.accel_mps2 = tuple(accel_mps2)
        self.gyro_rps = tuple(gyro_rps)

    @property
    def mode(self) -> int:
        return self.pages[0][0x3D] & 0x0F

    def _nack(self) -> None:
        if self.clock() < self.silent_until:
            raise OSError(errno.EREMOTEIO, "Remote I/O error")

    def write(self, register: int, data: list[int]) -> None:
        self._nack()
        for offset, value in enumerate(data):
            reg = register + offset
            if reg == 0x07:
                self.page = value & 1
                self.pages[0][0x07] = self.pages[1][0x07] = self.page
            elif self.page == 0 and reg == 0x3F and value & 0x20:
                self._power_on()
                self.silent_until = self.clock() + RESET_SILENT_S
                return
            elif self.page == 0 and reg not in (0x3D, 0x3E, 0x3F, 0x07) and self.mode != 0:
                # most configuration registers are writable only in CONFIG mode
                continue
            else:
                self.pages[self.page][reg] = value & 0xFF

    def _data_bytes(self) -> bytearray:
        out = bytearray(0x80)
        unit = self.pages[0][0x3B]
        accel_scale = 1000.0 / 9.80665 if unit & 0x01 else 100.0  # mg or m/s^2
        gyro_scale = 900.0 if unit & 0x02 else 16.0 * 180.0 / 3.141592653589793  # rps or dps

        def put(reg: int, values, scale: float) -> None:  # noqa: ANN001
            for i, v in enumerate(values):
                raw = max(-32768, min(32767, round(v * scale))) & 0xFFFF
                out[reg + 2 * i] = raw & 0xFF
                out[reg + 2 * i + 1] = raw >> 8

        put(0x08, self.accel_mps2, accel_scale)
        put(0x0E, (0.0, 0.0, 0.0), 16.0)
        put(0x14, self.gyro_rps, gyro_scale)
        return out

    def read(self, register: int, length: int) -> list[int]:
        self._nack()
        regs = bytearray(self.pages[self.page])
        if self.page == 0:
            regs[0x35] = self.calib if self.mode != 0 else 0
            if self.mode != 0:
                data = self._data_bytes()
                regs[DATA_FIRST:DATA_LAST + 1] = data[DATA_FIRST:DATA_LAST + 1]
            else:
                regs[DATA_FIRST:DATA_LAST + 1] = bytes(DATA_LAST - DATA_FIRST + 1)
        out = list(regs[register:register + length])
        if self.corrupt_reads and length > 1:
            self.corrupt_reads -= 1
            out[1] ^= 0x80  # bit 7 of the accelerometer's first (high) byte
        return out
