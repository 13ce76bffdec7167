"""An ADS1263 emulator: the chip's SPI byte stream, its 27 registers and its conversion timing,
as the TI ADS1262/ADS1263 datasheet (SBAS661C) documents them.

Registers 00h-1Ah with the register map's reset values (``RESET_VALUES``); reserved bits read 0
and ID is read-only. RREG past 1Ah answers 00h for every byte asked (the address pointer does
not wrap); WREG past 1Ah is ignored. INTERFACE decides the RDATA1 frame: [STATUS] + four data
bytes + [checksum (sum + 9Bh) or CRC-8-ATM]. REFMUX selects the reference (the internal 2.5 V,
AVDD/AVSS or AIN pairs) and V = code VREF / (gain 2^31) gives the code. POWER.RESET (mirrored
in STATUS bit 0) is set by every reset and stays set until written 0. Writing MODE0..REFMUX
restarts a running conversion: DRDY goes high, the holding register is cleared, and the new
input's first conversion completes t(STDR) (the datasheet's latency table for the filter and
data rate, ``drivers.ads1263.first_conversion_latency_s``) plus MODE0's DELAY later, then every
1 / DR; STATUS bit 6 says whether the data is new since the last RDATA1. MODE0.RUNMODE = 1
(pulse) converts once per START1.

Framing: with a CS line attached (``attach_cs``/``line("cs")``) a command frame lasts from CS
falling to CS rising and SPI traffic while CS is high is ignored (DOUT is high-impedance: the
host reads ``floating_byte``); without one the chip's CS is taken to be spidev's own, asserted
for each ``xfer2``/``writebytes``/``readbytes`` call. A RESET line held low keeps the chip in
reset (no answer); its rising edge restores the reset values, and commands are ignored for 8
t_CLK after it (65536 t_CLK when the pulse was long enough to enter power-down). ``drdy`` is an
emulated line the chip drives. Conversion timing follows the injected ``clock``.

Not modelled: ADC2 (its registers are kept, RDATA2 answers zeros), the calibration commands
and the OFCAL/FSCAL scaling, chop, the IDACs, TDACs, GPIOs and sensor-bias currents, the PGA
alarms, the serial-interface time-out (INTERFACE.TIMEOUT) and read-data-direct mode (DOUT
during command bytes is 00h). The analog inputs are sampled when a frame is read.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

from drivers.ads1263 import (
    CHECK_CHECKSUM,
    CHECK_CRC,
    F_CLK_HZ,
    FULL_SCALE,
    INTERFACE_CHECK_MASK,
    INTERFACE_STATUS,
    NUM_REGISTERS,
    POWER_INTREF,
    POWER_RESET,
    REG_INPMUX,
    REG_INTERFACE,
    REG_MODE0,
    REG_MODE1,
    REG_MODE2,
    REG_POWER,
    REG_REFMUX,
    STATUS_NEW_DATA,
    STATUS_REF_ALARM,
    STATUS_RESET,
    checksum,
    crc8,
    first_conversion_latency_s,
)
from sim.devices.gpio import EmulatedLine

#: The register map's reset values, 00h..1Ah (ID's is the chip's: ``dev_id``).
RESET_VALUES = (
    0x21,  # 00 ID: DEV_ID 001 (ADS1263), REV_ID
    0x11,  # 01 POWER: RESET 1, INTREF 1
    0x05,  # 02 INTERFACE: STATUS byte on, checksum
    0x00,  # 03 MODE0
    0x80,  # 04 MODE1: FIR filter
    0x04,  # 05 MODE2: PGA on, gain 1, 20 SPS
    0x01,  # 06 INPMUX: AIN0 - AIN1
    0x00, 0x00, 0x00,  # 07-09 OFCAL0-2
    0x00, 0x00, 0x40,  # 0A-0C FSCAL0-2 (400000h = gain 1.0)
    0xBB,  # 0D IDACMUX: both IDACs unconnected
    0x00,  # 0E IDACMAG
    0x00,  # 0F REFMUX: internal 2.5 V reference
    0x00, 0x00,  # 10-11 TDACP, TDACN
    0x00, 0x00, 0x00,  # 12-14 GPIOCON, GPIODIR, GPIODAT
    0x00,  # 15 ADC2CFG
    0x01,  # 16 ADC2MUX: AIN0 - AIN1
    0x00, 0x00,  # 17-18 ADC2OFC0-1
    0x00, 0x40,  # 19-1A ADC2FSC0-1
)
#: Bits that take a write (the rest are read-only or reserved, reading 0); default 0xFF.
WRITABLE_MASKS = {0x00: 0x00, 0x01: 0x13, 0x02: 0x0F, 0x0F: 0x3F, 0x10: 0x9F, 0x11: 0x9F}
#: Registers whose write restarts ADC1 (the register map's "ADC restart" column as read here:
#: MODE0 through REFMUX; the datasheet names the mux explicitly).
ADC1_RESTART = frozenset(range(REG_MODE0, REG_REFMUX + 1))
#: Block-write groups: buffered and taken together when the WREG completes (Group1: ADC1's
#: MODE0..REFMUX, Group2: ADC2's 15h-1Ah), the others take effect byte by byte.
GROUPS = (frozenset(range(REG_MODE0, REG_REFMUX + 1)), frozenset(range(0x15, 0x1B)))
#: Data-rate periods from the decimation ratios (921.6 kHz / (A B)): 16.6 SPS is 60 ms exactly.
_DECIMATION = ((64, 5760), (64, 2880), (64, 1440), (64, 864), (64, 720), (64, 288), (64, 240),
               (64, 144), (64, 36), (64, 12), (64, 6), (64, 3), (64, 2), (64, 1), (48, 1),
               (24, 1))
PERIODS_S = tuple(a * b / (F_CLK_HZ / 8) for a, b in _DECIMATION)
T_CLK_S = 1.0 / F_CLK_HZ
RESET_LOW_MIN_S = 4 * T_CLK_S  # th(RSTL): the shortest RESET/PWDN low that resets
POWER_DOWN_LOW_S = 65536 * T_CLK_S  # RESET/PWDN held low longer: power-down


class Ads1263Emulator:
    """Inputs AIN0..AIN9 and AINCOM (``inputs[10]``) in volts, set by the simulation.

    Parameters
    ----------
    avdd_v : float
        AVDD - the REFMUX AVDD/AVSS reference is ``avdd_v - avss_v``.
    clock : callable
        Seconds; conversion timing and the RESET pulse's length follow it.
    dev_id : int
        The ID register (DEV_ID 001 = ADS1263 in bits 7:5).
    avss_v, dvdd_v, internal_ref_v : float
        The other supplies and the internal reference (2.5 V typical).
    sleep : callable
        For ``drdy.wait_low`` polling on the emulation's clock.
    cs, reset : EmulatedLine, optional
        The chip's CS and RESET pins as lines the host drives (see the module's framing).
    on_mux_write : callable, optional
        ``on_mux_write(inpmux)`` after every INPMUX write (a rig refreshes the inputs there; an
        OSError it raises ends the SPI transfer like a bus error).
    floating_byte : int
        What the host reads while DOUT is high-impedance (CS high, chip in reset): MISO floats,
        0x00 with the Pi's pull-down.
    crc_init : int
        The CRC-8 register's initial value in CRC mode: the datasheet does not give it; TI's
        example code uses 0xFF.
    rdata_repeats : bool
        After the data field's last byte, further SCLKs repeat the field (the datasheet's
        read-data text); False decodes the next byte as a command instead.
    drdy_high_on_read : bool
        DRDY returns high when RDATA1 reads the conversion (else only at the next restart;
        the datasheet's brief high pulse before each next conversion is not modelled).
    restart_registers, groups : frozenset, tuple of frozenset
        The register map's "ADC restart" and "group update" columns as taken here.
    restart_on_rewrite : bool
        "Writing new data ... restarts": whether writing a register's current value again
        restarts too (the datasheet does not say; True is the cautious reading).
    apply_partial_group : bool
        A block write cut short by CS: whether the grouped bytes already sent take effect.
    fir_elsewhere : str
        The latency assumed for FIR at data rates FIR does not support (the datasheet gives
        none; Waveshare's driver writes FIR at 7200 SPS).
    temperature_v : float
        The temperature sensor's output on INPMUX code Bh (122.4 mV at 25 degC).
    record_frames : bool
        Keep every command frame as (MOSI bytes, MISO bytes) in ``frames``.
    """

    def __init__(self, avdd_v: float = 5.0, clock: Callable[[], float] = time.monotonic,
                 dev_id: int = 0x21, *, avss_v: float = 0.0, dvdd_v: float = 3.3,
                 internal_ref_v: float = 2.5, sleep: Callable[[float], None] = time.sleep,
                 cs: EmulatedLine | None = None, reset: EmulatedLine | None = None,
                 on_mux_write: Callable[[int], None] | None = None,
                 floating_byte: int = 0x00, crc_init: int = 0xFF, rdata_repeats: bool = True,
                 drdy_high_on_read: bool = True,
                 restart_registers: frozenset[int] = ADC1_RESTART,
                 groups: tuple[frozenset[int], ...] = GROUPS, restart_on_rewrite: bool = True,
                 apply_partial_group: bool = False, fir_elsewhere: str = "sinc1",
                 temperature_v: float = 0.1224, record_frames: bool = False) -> None:
        self.avdd_v = avdd_v
        self.avss_v = avss_v
        self.dvdd_v = dvdd_v
        self.internal_ref_v = internal_ref_v
        self.clock = clock
        self.sleep = sleep
        self.dev_id = dev_id
        self.on_mux_write = on_mux_write
        self.floating_byte = floating_byte
        self.crc_init = crc_init
        self.rdata_repeats = rdata_repeats
        self.drdy_high_on_read = drdy_high_on_read
        self.restart_registers = restart_registers
        self.groups = groups
        self.restart_on_rewrite = restart_on_rewrite
        self.apply_partial_group = apply_partial_group
        self.fir_elsewhere = fir_elsewhere
        self.temperature_v = temperature_v
        self.inputs = [0.0] * 11
        self.corrupt_frames = 0
        self.frames: list[tuple[list[int], list[int]]] | None = [] if record_frames else None
        self.cs: EmulatedLine | None = None
        self.reset_line: EmulatedLine | None = None
        self.drdy = EmulatedLine("DRDY", 1, clock=clock, sleep=sleep)
        self.drdy.drive(self._drdy_level, self._next_drdy_low_t)
        self._in_reset = False
        self._reset_low_t = 0.0
        self._ready_t = float("-inf")
        self._power_on_reset()
        self._frame_begin()
        if cs is not None:
            self.attach_cs(cs)
        if reset is not None:
            self.attach_reset(reset)

    # --- pins -------------------------------------------------------------------------------

    def attach_cs(self, line: EmulatedLine) -> None:
        """Frame by this CS line from now on (ignore SPI traffic while it is high)."""
        self.cs = line
        line.on_change(self._on_cs)
        self._frame_begin()

    def attach_reset(self, line: EmulatedLine) -> None:
        """The RESET/PWDN pin: low holds the chip in reset, the rising edge resets it. A line
        low when attached has held the chip since power-on: it is in power-down."""
        self.reset_line = line
        line.on_change(self._on_reset)
        if line.get_value() == 0:
            self._enter_reset(float("-inf"))

    def line(self, name: str) -> EmulatedLine:
        """The chip's "cs", "reset" (made and attached on first use, high) or "drdy" line."""
        if name == "drdy":
            return self.drdy
        if name == "cs":
            if self.cs is None:
                self.attach_cs(EmulatedLine("CS", 1, clock=self.clock, sleep=self.sleep))
            return self.cs
        if name == "reset":
            if self.reset_line is None:
                self.attach_reset(EmulatedLine("RESET", 1, clock=self.clock, sleep=self.sleep))
            return self.reset_line
        raise ValueError(f"the ADS1263 has no line {name!r} (cs, reset, drdy)")

    def _on_cs(self, old: int, new: int) -> None:
        if old == 1 and new == 0:
            self._frame_begin()
        elif old == 0 and new == 1:
            self._frame_end()

    def _enter_reset(self, now: float) -> None:
        self._in_reset = True  # no answer, DRDY high; the rising edge resets the state
        self._reset_low_t = now

    def _on_reset(self, old: int, new: int) -> None:
        now = self.clock()
        if old == 1 and new == 0:
            self._enter_reset(now)
        elif old == 0 and new == 1 and self._in_reset:
            self._in_reset = False
            low_s = now - self._reset_low_t
            if low_s < RESET_LOW_MIN_S:
                return  # shorter than the datasheet's minimum pulse: taken as no reset
            powered_down = low_s > POWER_DOWN_LOW_S
            self._ready_t = now + (65536 if powered_down else 8) * T_CLK_S
            self._power_on_reset()
            self._frame_begin()

    def _drdy_level(self) -> int:
        if self._in_reset:
            return 1
        return 0 if self._completed(self.clock()) > self._drdy_ack else 1

    def _next_drdy_low_t(self) -> float | None:
        """When DRDY falls without the host acting: the end of the conversion after the last
        one read (conversion k ends at t_first + (k - 1) period); None while in reset, stopped
        or after a pulse conversion was read."""
        if self._in_reset or self._t_first is None or (self._pulse and self._drdy_ack >= 1):
            return None
        t = self._t_first + self._drdy_ack * self._period_s
        return None if self._stop_t is not None and t > self._stop_t else t

    # --- state ------------------------------------------------------------------------------

    def _power_on_reset(self) -> None:
        self.regs = bytearray(RESET_VALUES)
        self.regs[0x00] = self.dev_id
        # stopped until START1: the START pin is taken to be low (Waveshare's driver never
        # drives one and starts conversions with START1)
        self._t_first: float | None = None
        self._stop_t: float | None = None
        self._period_s = PERIODS_S[self.regs[REG_MODE2] & 0x0F]
        self._pulse = False
        self._read_index = 0
        self._drdy_ack = 0

    @property
    def data_rate_sps(self) -> float:
        return 1.0 / PERIODS_S[self.regs[REG_MODE2] & 0x0F]

    @property
    def running(self) -> bool:
        return self._t_first is not None and self._stop_t is None

    def _start(self, now: float) -> None:
        """(Re)start conversions with the current MODE0-2: the first after t(STDR) + DELAY."""
        mode0, mode1, mode2 = self.regs[REG_MODE0], self.regs[REG_MODE1], self.regs[REG_MODE2]
        dr = mode2 & 0x0F
        self._t_first = now + first_conversion_latency_s(mode1 >> 5, dr, mode0 & 0x0F,
                                                         self.fir_elsewhere)
        self._period_s = PERIODS_S[dr]
        self._pulse = bool(mode0 & 0x40)
        self._stop_t = None
        self._read_index = 0  # the holding register is cleared
        self._drdy_ack = 0

    def _in_progress(self, now: float) -> bool:
        return self.running and not (self._pulse and self._completed(now) >= 1)

    def _completed(self, now: float) -> int:
        """Conversions completed since the last (re)start."""
        if self._t_first is None:
            return 0
        end = now if self._stop_t is None else min(now, self._stop_t)
        if end < self._t_first:
            return 0
        n = 1 + int((end - self._t_first) / self._period_s + 1e-9)
        return 1 if self._pulse else n

    # --- the byte stream --------------------------------------------------------------------

    def _frame_begin(self) -> None:
        self._mode = "command"
        self._pending: dict[int, int] = {}
        self._mosi: list[int] = []
        self._miso: list[int] = []

    def _frame_end(self) -> None:
        if self._pending and self.apply_partial_group:
            self._commit(self._pending, self.clock())
        if self.frames is not None and self._mosi:
            self.frames.append((self._mosi, self._miso))
        self._frame_begin()

    def _responsive(self, now: float) -> bool:
        if self._in_reset or now < self._ready_t:
            return False
        return self.cs is None or self.cs.get_value() == 0

    def _transfer(self, data: Iterable[int]) -> list[int]:
        framed = self.cs is None  # CS tied to spidev's own: one call, one frame
        if framed:
            self._frame_begin()
        try:
            out = []
            for byte in data:
                out.append(self._exchange(byte & 0xFF))
            return out
        finally:
            if framed:
                self._frame_end()

    def xfer2(self, data: list[int]) -> list[int]:
        """spidev's full-duplex transfer (CS held for the whole list)."""
        return self._transfer(data)

    xfer = xfer2

    def writebytes(self, data: list[int]) -> None:
        self._transfer(data)

    def readbytes(self, count: int) -> list[int]:
        return self._transfer([0] * count)

    def _exchange(self, mosi: int) -> int:
        now = self.clock()
        if not self._responsive(now):
            return self.floating_byte
        self._mosi.append(mosi)
        miso = self._step(mosi, now)
        self._miso.append(miso)
        return miso

    def _step(self, mosi: int, now: float) -> int:
        mode = self._mode
        if mode == "rdata":
            if self._index < len(self._field) or self.rdata_repeats:
                miso = self._field[self._index % len(self._field)]
                self._index += 1
                return miso
            self._mode = mode = "command"
        if mode == "command":
            return self._command(mosi, now)
        if mode in ("rreg count", "wreg count"):
            self._remaining = (mosi & 0x1F) + 1
            self._mode = "rreg data" if mode == "rreg count" else "wreg data"
            return 0x00
        if mode == "rreg data":
            miso = self.regs[self._address] if self._address < NUM_REGISTERS else 0x00
            self._advance()
            return miso
        # "wreg data"
        address = self._address
        if 0 < address < NUM_REGISTERS:  # ID is read-only; past 1Ah ignored
            value = mosi & WRITABLE_MASKS.get(address, 0xFF)
            if any(address in group for group in self.groups):
                self._pending[address] = value
            else:
                self._commit({address: value}, now)
        self._advance()
        if self._mode == "command" and self._pending:
            pending, self._pending = self._pending, {}
            self._commit(pending, now)
        return 0x00

    def _advance(self) -> None:
        self._address += 1
        self._remaining -= 1
        if self._remaining == 0:
            self._mode = "command"

    def _command(self, op: int, now: float) -> int:
        if op in (0x06, 0x07):  # RESET
            self._power_on_reset()
        elif op in (0x08, 0x09):  # START1
            self._start(now)
        elif op in (0x0A, 0x0B):  # STOP1: no conversion completes after it
            if self.running:
                self._stop_t = now
        elif op in (0x12, 0x13):  # RDATA1
            self._field = self._rdata1(now)
            self._index = 0
            self._mode = "rdata"
        elif op in (0x14, 0x15):  # RDATA2: ADC2 is not modelled
            self._field = [0x00] * 6
            self._index = 0
            self._mode = "rdata"
        elif 0x20 <= op < 0x40:
            self._address, self._mode = op & 0x1F, "rreg count"
        elif 0x40 <= op < 0x60:
            self._address, self._mode = op & 0x1F, "wreg count"
        # NOP, START2/STOP2, the calibration commands and undefined opcodes: no effect here
        return 0x00

    def _commit(self, writes: dict[int, int], now: float) -> None:
        restart = False
        for address in sorted(writes):
            old, self.regs[address] = self.regs[address], writes[address]
            if address in self.restart_registers and (self.restart_on_rewrite
                                                      or old != writes[address]):
                restart = True
        if restart and self._in_progress(now):
            self._start(now)
        if REG_INPMUX in writes and self.on_mux_write is not None:
            self.on_mux_write(self.regs[REG_INPMUX])

    # --- conversion data --------------------------------------------------------------------

    def _reference_v(self) -> float:
        refmux, intref = self.regs[REG_REFMUX], self.regs[REG_POWER] & POWER_INTREF
        internal_p = self.avss_v + (self.internal_ref_v if intref else 0.0)
        p = {0: internal_p, 1: self.inputs[0], 2: self.inputs[2], 3: self.inputs[4],
             4: self.avdd_v}.get((refmux >> 3) & 0x07, self.avss_v)
        n = {0: self.avss_v, 1: self.inputs[1], 2: self.inputs[3], 3: self.inputs[5],
             4: self.avss_v}.get(refmux & 0x07, self.avss_v)
        return p - n

    def _mux_v(self, select: int, positive: bool) -> float:
        if select <= 0x0A:
            return self.inputs[select]
        monitor = {0x0B: self.temperature_v, 0x0C: (self.avdd_v - self.avss_v) / 4,
                   0x0D: self.dvdd_v / 4}.get(select, 0.0)  # TDAC, open: not modelled
        return self.avss_v + (monitor if positive else 0.0)

    def _code(self, vref: float) -> int:
        mux, mode2 = self.regs[REG_INPMUX], self.regs[REG_MODE2]
        # BYPASS: gain 1; GAIN codes 6 and 7 are reserved (Waveshare's table calls 6 "64"):
        # taken as 32
        gain = 1 if mode2 & 0x80 else 1 << min((mode2 >> 4) & 0x07, 5)
        vin = self._mux_v(mux >> 4, True) - self._mux_v(mux & 0x0F, False)
        if vref <= 0.0:
            return FULL_SCALE - 1 if vin >= 0 else -FULL_SCALE
        code = round(vin * gain / vref * FULL_SCALE)
        return max(-FULL_SCALE, min(FULL_SCALE - 1, code))

    def _rdata1(self, now: float) -> list[int]:
        done = self._completed(now)
        new = done > self._read_index
        self._read_index = max(self._read_index, done)
        if self.drdy_high_on_read:
            self._drdy_ack = done
        vref = self._reference_v()
        code = self._code(vref) if done else 0  # cleared at a restart until the first result
        status = ((STATUS_NEW_DATA if new else 0)
                  | (STATUS_REF_ALARM if vref <= 0.4 else 0)
                  | (STATUS_RESET if self.regs[REG_POWER] & POWER_RESET else 0))
        payload = list((code & 0xFFFFFFFF).to_bytes(4, "big"))
        interface = self.regs[REG_INTERFACE]
        mode = interface & INTERFACE_CHECK_MASK
        check: list[int] = []
        if mode == CHECK_CHECKSUM:
            check = [checksum(payload)]
        elif mode == CHECK_CRC:
            check = [crc8(payload, self.crc_init)]
        # mode 11b is reserved: no check byte (the datasheet leaves it undefined)
        if self.corrupt_frames:
            self.corrupt_frames -= 1
            payload[2] ^= 0x10
        return ([status] if interface & INTERFACE_STATUS else []) + payload + check
