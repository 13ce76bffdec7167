"""An MCP4728 emulator: decodes the channel-write frames into output voltages."""

from __future__ import annotations


class Mcp4728Emulator:
    """Four channels; ``volts(ch)`` is what the regulator's command input sees."""

    def __init__(self, vref_v: float = 5.0) -> None:
        self.vref_v = vref_v
        self.codes = [0, 0, 0, 0]
        self.writes = 0

    def write(self, register: int, data: list[int]) -> None:
        if register & 0xF8 != 0x40 or len(data) != 2:
            raise OSError(5, f"unsupported MCP4728 command 0x{register:02x} {data!r}")
        channel = (register >> 1) & 0x03
        self.codes[channel] = ((data[0] & 0x0F) << 8) | data[1]
        self.writes += 1

    def read(self, register: int, length: int) -> list[int]:
        # 4 channels x (DAC register + EEPROM) x 3 bytes: status, code high, code low
        out = []
        for ch in range(4):
            for _ in range(2):
                code = self.codes[ch]
                out += [0xC0 | (ch << 4), code >> 8, code & 0xFF]
        return out[:length]

    def volts(self, channel: int) -> float:
        return self.codes[channel] / 4095 * self.vref_v
