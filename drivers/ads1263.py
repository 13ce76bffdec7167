"""TI ADS1263 32-bit ADC over SPI (any ``spidev.SpiDev``-like object with ``xfer2``).

Facts from ../shared/HARDWARE.md: SPI mode 1; opcodes RESET 0x06, START1 0x08, STOP1 0x0A,
RDATA1 0x12, RREG 0x20|addr, WREG 0x40|addr; registers ID 0x00 (DEV_ID bits 7:5 = 001),
INTERFACE 0x02 (status byte + checksum), MODE0-2 0x03-0x05, INPMUX 0x06, REFMUX 0x0F.
RDATA1 answers STATUS, four data bytes (big-endian two's complement) and a checksum
(sum of the data bytes + 0x9B, mod 256); STATUS bit 6 says the data is new. Writing MODE2 or
INPMUX restarts the conversion. The draw-wire pots are excited from AVDD with REFMUX =
AVDD/AVSS, so code / 2^31 is the wiper's position as a fraction of its stroke (ratiometric).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Protocol

from drivers.errors import DeviceError, DeviceNotFound

RESET, START1, STOP1, RDATA1 = 0x06, 0x08, 0x0A, 0x12
RREG, WREG = 0x20, 0x40
REG_ID, REG_POWER, REG_INTERFACE = 0x00, 0x01, 0x02
REG_MODE0, REG_MODE1, REG_MODE2, REG_INPMUX, REG_REFMUX = 0x03, 0x04, 0x05, 0x06, 0x0F
AINCOM = 0x0A
STATUS_NEW_DATA = 0x40
STATUS_RESET = 0x01
CHECKSUM_SEED = 0x9B
FULL_SCALE = 2**31

#: DR codes 0x0..0xF -> samples per second
DATA_RATES_SPS = (2.5, 5, 10, 16.6, 20, 50, 60, 100, 400, 1200, 2400, 4800, 7200, 14400, 19200,
                  38400)
FILTERS = {"sinc1": 0, "sinc2": 1, "sinc3": 2, "sinc4": 3, "fir": 4}


class SpiLike(Protocol):
    def xfer2(self, data: list[int]) -> list[int]: ...


class ChecksumError(DeviceError):
    """An RDATA1 frame whose checksum does not match its data bytes."""


def checksum(data: list[int]) -> int:
    return (sum(data) + CHECKSUM_SEED) & 0xFF


class Ads1263:
    """One ADS1263 on one SPI device.

    Parameters
    ----------
    spi : SpiDev-like
        Opened in SPI mode 1 (``spi.mode = 1``) by the caller.
    bus_name : str
        Named in errors ("/dev/spidev0.0").
    vref_v : float
        Reference voltage (AVDD with REFMUX 0x24).
    """

    def __init__(self, spi: SpiLike, bus_name: str = "spi", vref_v: float = 5.0,
                 sleep: Callable[[float], None] = time.sleep,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.spi = spi
        self.bus_name = bus_name
        self.vref_v = vref_v
        self.sleep = sleep
        self.clock = clock
        self.data_rate_sps = 400.0
        self.checksum_errors = 0
        self.gain = 1

    where = "ADC1"

    def _xfer(self, data: list[int]) -> list[int]:
        try:
            return self.spi.xfer2(list(data))
        except OSError as exc:
            raise DeviceNotFound(self.bus_name, self.where,
                                 f"SPI transfer failed ({exc})") from None

    def read_registers(self, address: int, count: int) -> list[int]:
        out = self._xfer([RREG | address, count - 1] + [0] * count)
        return out[2:]

    def write_registers(self, address: int, values: list[int]) -> None:
        self._xfer([WREG | address, len(values) - 1] + list(values))

    def probe(self) -> None:
        dev_id = self.read_registers(REG_ID, 1)[0]
        if dev_id in (0x00, 0xFF):
            raise DeviceNotFound(self.bus_name, self.where,
                                 f"no ADS1263 answers (ID register reads 0x{dev_id:02x})")
        if dev_id >> 5 != 0b001:
            raise DeviceError(self.bus_name, self.where,
                              f"ID register reads 0x{dev_id:02x}: DEV_ID {dev_id >> 5:03b}, "
                              "an ADS1263 has 001")

    def reset(self) -> None:
        self._xfer([RESET])
        self.sleep(0.01)

    def configure(self, data_rate_sps: float = 400.0, filter_name: str = "sinc1",
                  gain: int = 1, refmux: int = 0x24) -> None:
        """Status byte and checksum on, filter, data rate, PGA, reference; read back."""
        if data_rate_sps not in DATA_RATES_SPS:
            raise ValueError(f"data_rate_sps must be one of {DATA_RATES_SPS}")
        if filter_name not in FILTERS:
            raise ValueError(f"filter_name must be one of {sorted(FILTERS)}")
        if gain not in (1, 2, 4, 8, 16, 32):
            raise ValueError("gain must be 1, 2, 4, 8, 16 or 32")
        self.probe()
        self.reset()
        bypass = 0x80 if gain == 1 else 0x00
        mode2 = bypass | (gain.bit_length() - 1) << 4 | DATA_RATES_SPS.index(data_rate_sps)
        wanted = {REG_INTERFACE: 0x05, REG_MODE0: 0x00, REG_MODE1: FILTERS[filter_name] << 5,
                  REG_MODE2: mode2, REG_REFMUX: refmux}
        for reg, value in wanted.items():
            self.write_registers(reg, [value])
        for reg, value in wanted.items():
            got = self.read_registers(reg, 1)[0]
            if got != value:
                raise DeviceError(self.bus_name, self.where, f"register 0x{reg:02x} reads "
                                  f"0x{got:02x} after writing 0x{value:02x}")
        self.data_rate_sps = float(data_rate_sps)
        self.gain = gain
        self._xfer([START1])

    def select(self, positive: int, negative: int = AINCOM) -> None:
        """Input mux (restarts the conversion)."""
        self.write_registers(REG_INPMUX, [(positive << 4) | negative])

    def read_frame(self) -> tuple[int, bool, int]:
        """RDATA1: (code, new_data, status); raises ChecksumError on a corrupted frame."""
        frame = self._xfer([RDATA1] + [0] * 6)
        status, data, check = frame[1], frame[2:6], frame[6]
        if checksum(data) != check:
            self.checksum_errors += 1
            raise ChecksumError(self.bus_name, self.where,
                                f"RDATA1 checksum 0x{check:02x}, data {bytes(data).hex()} sums "
                                f"to 0x{checksum(data):02x}")
        code = int.from_bytes(bytes(data), "big", signed=True)
        return code, bool(status & STATUS_NEW_DATA), status

    def read_new(self, timeout_s: float | None = None) -> int:
        """Poll the status bit (not the DRDY pin) until a new conversion arrives."""
        timeout_s = timeout_s if timeout_s is not None else 10.0 / self.data_rate_sps
        deadline = self.clock() + timeout_s
        while True:
            code, new, _ = self.read_frame()
            if new:
                return code
            if self.clock() >= deadline:
                raise DeviceError(self.bus_name, self.where,
                                  f"no new conversion within {timeout_s:.3f} s")
            self.sleep(0.2 / self.data_rate_sps)

    def scan(self, inputs: list[tuple[int, int]]) -> list[int]:
        """One new conversion of each (positive, negative) input pair, in order."""
        codes = []
        for positive, negative in inputs:
            self.select(positive, negative)
            codes.append(self.read_new())
        return codes

    def volts(self, code: int) -> float:
        """V = code VREF / (gain 2^31)."""
        return code * self.vref_v / (self.gain * FULL_SCALE)

    @staticmethod
    def ratio(code: int) -> float:
        """code / 2^31: the fraction of the reference (ratiometric pots)."""
        return code / FULL_SCALE
