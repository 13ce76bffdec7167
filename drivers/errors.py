"""Errors the device drivers raise: each names the bus, the address or port, and what was read."""

from __future__ import annotations


class DeviceError(OSError):
    """A device that is missing, answers wrongly or sends a corrupted frame."""

    def __init__(self, bus: str, address: str, problem: str) -> None:
        self.bus = bus
        self.address = address
        self.problem = problem
        super().__init__(f"{bus} {address}: {problem}")


class DeviceNotFound(DeviceError):
    """Nothing answers at the address."""
