"""An ADS1263 emulator speaking its SPI frames: RREG/WREG, RESET/START/STOP, RDATA1 with status
and checksum; conversions complete at the configured data rate and restart when MODE2 or INPMUX
is written, so the new-data bit behaves as on the chip."""

from __future__ import annotations

import time
from collections.abc import Callable

from drivers.ads1263 import DATA_RATES_SPS, checksum

DEFAULTS = {0x00: 0x21, 0x01: 0x11, 0x02: 0x05, 0x03: 0x00, 0x04: 0x80, 0x05: 0x04,
            0x06: 0x01, 0x0F: 0x00}


class Ads1263Emulator:
    """Inputs AIN0..AIN9 and AINCOM (index 10) in volts, set by the simulation."""

    def __init__(self, vref_v: float = 5.0, clock: Callable[[], float] = time.monotonic,
                 dev_id: int = 0x21) -> None:
        self.vref_v = vref_v
        self.clock = clock
        self.inputs = [0.0] * 11
        self.corrupt_frames = 0
        self.dev_id = dev_id
        self._reset()

    def _reset(self) -> None:
        self.regs = bytearray(0x1B)
        for reg, value in DEFAULTS.items():
            self.regs[reg] = value
        self.regs[0x00] = self.dev_id
        self.running = False
        self.reset_flag = True
        self._restart()

    def _restart(self) -> None:
        self.conversion_start = self.clock()
        self.read_index = 0

    @property
    def data_rate_sps(self) -> float:
        return float(DATA_RATES_SPS[self.regs[0x05] & 0x0F])

    def _completed(self) -> int:
        """Conversions completed since the last restart."""
        if not self.running:
            return 0
        return int((self.clock() - self.conversion_start) * self.data_rate_sps)

    def _code(self) -> int:
        mux = self.regs[0x06]
        p, n = mux >> 4, mux & 0x0F
        vp = self.inputs[p] if p < 11 else 0.0
        vn = self.inputs[n] if n < 11 else 0.0
        gain = 1 if self.regs[0x05] & 0x80 else 1 << ((self.regs[0x05] >> 4) & 7)
        code = round((vp - vn) * gain / self.vref_v * 2**31)
        return max(-(2**31), min(2**31 - 1, code))

    def xfer2(self, data: list[int]) -> list[int]:
        op = data[0]
        out = [0] * len(data)
        if op == 0x06:
            self._reset()
        elif op == 0x08:
            self.running = True
            self._restart()
        elif op == 0x0A:
            self.running = False
        elif op == 0x12:
            done = self._completed()
            new = done > self.read_index
            if new:
                self.read_index = done
            status = (0x40 if new else 0x00) | (0x01 if self.reset_flag else 0x00)
            self.reset_flag = False
            code = self._code() & 0xFFFFFFFF
            payload = list(code.to_bytes(4, "big"))
            check = checksum(payload)
            if self.corrupt_frames:
                self.corrupt_frames -= 1
                payload[2] ^= 0x10
            out[1:7] = [status] + payload + [check]
        elif op & 0xE0 == 0x20:  # RREG
            addr, count = op & 0x1F, data[1] + 1
            out[2:2 + count] = list(self.regs[addr:addr + count])
        elif op & 0xE0 == 0x40:  # WREG
            addr, count = op & 0x1F, data[1] + 1
            for i, value in enumerate(data[2:2 + count]):
                if addr + i != 0x00:  # ID is read-only
                    self.regs[addr + i] = value
                if addr + i in (0x05, 0x06):
                    self._restart()  # writing MODE2 or INPMUX restarts the conversion
        return out
