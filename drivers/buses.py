"""Opening the Raspberry Pi's real buses, with errors that name the device path."""

from __future__ import annotations

from typing import Any

from drivers.errors import DeviceError


def open_i2c(path: str) -> Any:
    """An smbus2.SMBus on a device path such as /dev/i2c-1."""
    try:
        from smbus2 import SMBus
    except ImportError as exc:
        raise DeviceError(path, "-", "smbus2 is not installed: pip install 'softfuse[pi]'") from exc
    try:
        return SMBus(path)
    except OSError as exc:
        raise DeviceError(path, "-", f"cannot open the I2C bus ({exc})") from None


def open_spi(path: str) -> Any:
    """An spidev.SpiDev in mode 1 at 2 MHz on /dev/spidevB.D (the ADS1263's settings)."""
    try:
        import spidev
    except ImportError as exc:
        raise DeviceError(path, "-", "spidev is not installed: pip install 'softfuse[pi]'") from exc
    try:
        bus, dev = path.removeprefix("/dev/spidev").split(".")
        spi = spidev.SpiDev()
        spi.open(int(bus), int(dev))
    except (OSError, ValueError) as exc:
        raise DeviceError(path, "-", f"cannot open the SPI device ({exc})") from None
    spi.mode = 1
    spi.max_speed_hz = 2_000_000
    return spi
