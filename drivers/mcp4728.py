"""MCP4728 4-channel 12-bit DAC (I2C) driving SMC ITV1030 pressure regulators.

Over any ``smbus2.SMBus``-like object (``write_i2c_block_data``, ``read_i2c_block_data``).
Facts from ../shared/HARDWARE.md: address 0x60; a channel write is
``write_i2c_block_data(0x60, 0x40 | ch << 1, [VREF<<7 | PD<<5 | GAIN<<4 | D[11:8], D[7:0]])``;
with VDD = 5 V as reference, codes 0..4095 span 0..5 V.
"""

from __future__ import annotations

import math
from typing import Protocol

import msgspec

from drivers.errors import DeviceError, DeviceNotFound

MCP4728_ADDRESS = 0x60
FULL_SCALE_CODE = 4095


class SMBusLike(Protocol):
    def write_i2c_block_data(self, addr: int, register: int, data: list[int]) -> None: ...

    def read_i2c_block_data(self, addr: int, register: int, length: int) -> list[int]: ...


class Mcp4728:
    """One MCP4728 on one bus.

    Parameters
    ----------
    bus : SMBus-like
        The I2C bus object (``smbus2.SMBus(1)`` on a Pi, an emulated bus in simulation).
    bus_name : str
        Named in errors, e.g. "/dev/i2c-1".
    address : int
        I2C address (0x60 by default).
    vref_v : float
        Reference voltage: VDD (5 V) with VREF bit 0 and gain 1.
    """

    def __init__(self, bus: SMBusLike, bus_name: str = "i2c", address: int = MCP4728_ADDRESS,
                 vref_v: float = 5.0) -> None:
        self.bus = bus
        self.bus_name = bus_name
        self.address = address
        self.vref_v = vref_v

    @property
    def where(self) -> str:
        return f"address 0x{self.address:02x}"

    def probe(self) -> None:
        """Read the device's registers once; raises DeviceNotFound if nothing answers."""
        try:
            data = self.bus.read_i2c_block_data(self.address, 0x00, 24)
        except OSError as exc:
            raise DeviceNotFound(self.bus_name, self.where,
                                 f"no MCP4728 answers ({exc})") from None
        if len(data) != 24:
            raise DeviceError(self.bus_name, self.where,
                              f"expected 24 status bytes, read {len(data)}: {data!r}")

    def write_code(self, channel: int, code: int) -> None:
        """Set one channel's 12-bit input code (VDD reference, gain 1, powered up)."""
        if not 0 <= channel <= 3:
            raise ValueError(f"channel must be 0..3, got {channel!r}")
        code = int(code)
        if not 0 <= code <= FULL_SCALE_CODE:
            raise ValueError(f"code must be 0..{FULL_SCALE_CODE}, got {code!r}")
        vref, pd, gain = 0, 0, 0
        data = [(vref << 7) | (pd << 5) | (gain << 4) | (code >> 8), code & 0xFF]
        try:
            self.bus.write_i2c_block_data(self.address, 0x40 | (channel << 1), data)
        except OSError as exc:
            raise DeviceError(self.bus_name, self.where, f"write to channel {channel} failed "
                              f"({exc})") from None

    def code_for_volts(self, volts: float) -> int:
        """The code giving ``volts`` (clamped to 0..VREF)."""
        if not math.isfinite(volts):
            raise ValueError(f"volts must be finite, got {volts!r}")
        fraction = min(max(volts / self.vref_v, 0.0), 1.0)
        return round(fraction * FULL_SCALE_CODE)

    def write_volts(self, channel: int, volts: float) -> int:
        code = self.code_for_volts(volts)
        self.write_code(channel, code)
        return code


class Itv1030(msgspec.Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """SMC ITV1030 conversions (HARDWARE.md marks the ranges "check": all configurable).

    Attributes
    ----------
    full_scale_pa : float
        Pressure at full command and full monitor output (0.5 MPa).
    command_full_v : float
        Command input span 0..command_full_v volts for 0..full_scale_pa.
    monitor_zero_v, monitor_full_v : float
        Monitor output: monitor_zero_v at 0, monitor_full_v at full scale (1-5 V).
    """

    full_scale_pa: float = 0.5e6
    command_full_v: float = 5.0
    monitor_zero_v: float = 1.0
    monitor_full_v: float = 5.0

    def command_volts(self, pressure_pa: float) -> float:
        """Command voltage for a set point (clamped to the range)."""
        fraction = min(max(pressure_pa / self.full_scale_pa, 0.0), 1.0)
        return fraction * self.command_full_v

    def pressure_from_command(self, volts: float) -> float:
        return volts / self.command_full_v * self.full_scale_pa

    def pressure_from_monitor(self, volts: float) -> float:
        """Pressure from the monitor output: P = (V - 1) / 4 * P_fs for 1-5 V."""
        span = self.monitor_full_v - self.monitor_zero_v
        return (volts - self.monitor_zero_v) / span * self.full_scale_pa

    def monitor_volts(self, pressure_pa: float) -> float:
        span = self.monitor_full_v - self.monitor_zero_v
        return self.monitor_zero_v + pressure_pa / self.full_scale_pa * span
