"""ADS1263 driver against the SPI emulator, fault cases included; its GPIO lines (CS, RESET,
DRDY of the Waveshare HAT) against emulated lines and against a stand-in gpiod module."""

from __future__ import annotations

import sys
import types

import pytest

from conftest import FakeTime
from drivers import gpio
from drivers.ads1263 import AINCOM, Ads1263, ChecksumError, DeviceReset, checksum, crc8
from drivers.errors import DeviceError, DeviceNotFound
from sim.devices.ads1263 import Ads1263Emulator
from sim.devices.gpio import EmulatedLine


def _adc(**kw):
    t = FakeTime()
    emu = Ads1263Emulator(clock=t.clock, **kw)
    return Ads1263(emu, "/dev/spidev0.0", sleep=t.sleep, clock=t.clock), emu, t


def test_checksum_matches_the_datasheet_example():
    assert checksum([0x12, 0x34, 0x56, 0x78]) == 0xAF


def test_crc8_is_crc_8_atm():
    # x^8 + x^2 + x + 1 over 12 34 56 78, worked bit by bit: from FFh (TI's example code's
    # preset) CDh, from 00h 1Ch
    assert crc8([0x12, 0x34, 0x56, 0x78]) == 0xCD
    assert crc8([0x12, 0x34, 0x56, 0x78], init=0x00) == 0x1C


def test_configure_then_scan_two_wires_ratiometrically():
    adc, emu, t = _adc()
    adc.configure(data_rate_sps=400)
    emu.inputs[0] = 1.25  # wire 1 wiper at a quarter of AVDD
    emu.inputs[1] = 3.75
    emu.inputs[10] = 0.0
    codes = adc.scan([(0, 10), (1, 10)])
    assert adc.ratio(codes[0]) == pytest.approx(0.25, abs=1e-9)
    assert adc.ratio(codes[1]) == pytest.approx(0.75, abs=1e-9)
    assert adc.volts(codes[1]) == pytest.approx(3.75, abs=1e-8)
    # each mux change restarted the conversion: the scan waited for each input's first
    # conversion, t(STDR) = 2.925 ms at 400 SPS with sinc1 (datasheet latency table)
    assert t.now >= 2 * 2.925e-3


def test_new_data_bit_only_once_per_conversion():
    adc, emu, t = _adc()
    adc.configure(data_rate_sps=400)
    adc.select(0)
    t.now += 1.5 / 400
    assert adc.read_frame()[1] is True
    assert adc.read_frame()[1] is False
    t.now += 1 / 400
    assert adc.read_frame()[1] is True


def test_negative_input_gives_a_negative_code():
    adc, emu, _ = _adc()
    adc.configure()
    emu.inputs[2], emu.inputs[3] = 1.0, 2.0
    (code,) = adc.scan([(2, 3)])
    assert code < 0 and adc.volts(code) == pytest.approx(-1.0, abs=1e-8)


def test_bad_checksum_is_an_error_naming_the_bytes():
    adc, emu, t = _adc()
    adc.configure()
    adc.select(0)
    t.now += 0.01
    emu.corrupt_frames = 1
    with pytest.raises(ChecksumError, match=r"/dev/spidev0.0 ADC1: RDATA1 checksum"):
        adc.read_frame()
    assert adc.checksum_errors == 1
    assert adc.read_frame()[0] == 0  # the next frame is fine


def test_missing_and_wrong_devices():
    class Floating:  # MISO pulled low: every byte reads zero
        def xfer2(self, data):
            return [0] * len(data)

    with pytest.raises(DeviceNotFound, match=r"/dev/spidev0.0 ADC1: no ADS1263 answers"):
        Ads1263(Floating(), "/dev/spidev0.0").probe()
    adc, _, _ = _adc(dev_id=0x41)
    with pytest.raises(DeviceError, match="DEV_ID 010"):
        adc.probe()


def test_a_stopped_converter_times_out_clearly():
    adc, emu, t = _adc()
    adc.configure()
    emu.xfer2([0x0A])  # STOP1
    with pytest.raises(DeviceError, match="no new conversion"):
        adc.read_new()


@pytest.mark.parametrize(("rate_sps", "n_inputs", "period_s"), [
    (1200, 2, 1 / 100),  # the wire service: two wipers at 100 Hz
    (2400, 3, 1 / 100),  # the valves service: three regulator monitors at 100 Hz
], ids=["wire", "valves"])
def test_a_scan_reads_each_input_after_its_restart_within_the_service_period(
        rate_sps, n_inputs, period_s):
    adc, emu, t = _adc(record_frames=True)
    adc.configure(data_rate_sps=rate_sps)
    volts = [0.5, 2.0, 4.5][:n_inputs]
    for cycle in range(5):
        for ain, v in enumerate(volts):
            emu.inputs[ain] = v + 0.01 * cycle  # a new value for every input on every cycle
        start = t.now
        emu.frames.clear()
        codes = adc.scan([(ain, AINCOM) for ain in range(n_inputs)])
        assert [adc.volts(c) for c in codes] == pytest.approx(
            [v + 0.01 * cycle for v in volts], abs=1e-8)
        assert t.now - start < period_s  # on the emulated clock: the scan fits the period
        # it waited out each first conversion before polling: at most two RDATA1 per input
        assert sum(1 for mosi, _ in emu.frames if mosi[0] == 0x12) <= 2 * n_inputs
        t.now = start + period_s


def test_reading_right_after_a_mux_change_gets_no_new_data():
    adc, emu, t = _adc()
    adc.configure(data_rate_sps=1200)
    emu.inputs[0], emu.inputs[1] = 1.0, 2.0
    t.now += 0.01
    adc.select(1)
    code, new, _ = adc.read_frame()
    assert (code, new) == (0, False)  # the holding register was cleared by the restart
    assert adc.volts(adc.read_new()) == pytest.approx(2.0, abs=1e-8)


def _hat(t, reset_level=1):
    cs = EmulatedLine("BCM22", 1, clock=t.clock, sleep=t.sleep)
    reset = EmulatedLine("BCM18", reset_level, clock=t.clock, sleep=t.sleep)
    emu = Ads1263Emulator(clock=t.clock, sleep=t.sleep, cs=cs, reset=reset,
                          record_frames=True)
    return emu, cs, reset


class _CsWatch:
    """An spidev stand-in that notes the CS level during every transfer."""

    def __init__(self, emu, cs):
        self.emu, self.cs, self.levels = emu, cs, []

    def xfer2(self, data):
        self.levels.append(self.cs.get_value())
        return self.emu.xfer2(data)


def test_on_the_hat_cs_is_low_around_every_transfer_and_reset_is_pulsed_first():
    t = FakeTime()
    emu, cs, reset = _hat(t, reset_level=0)  # RESET at the Pi's default pull-down
    spi = _CsWatch(emu, cs)
    adc = Ads1263(spi, "/dev/spidev0.0", sleep=t.sleep, clock=t.clock, cs=cs, reset=reset,
                  drdy=emu.drdy)
    adc.configure(data_rate_sps=1200)
    emu.inputs[0], emu.inputs[1] = 1.0, 4.0
    codes = adc.scan([(0, AINCOM), (1, AINCOM)])
    assert [adc.volts(c) for c in codes] == pytest.approx([1.0, 4.0], abs=1e-8)
    assert spi.levels and set(spi.levels) == {0}
    assert cs.get_value() == 1  # released after the last one
    # RESET: low 100 us, then high, then 10 ms (>= 65536 t_CLK) before the first command
    (t_low, low), (t_high, high) = reset.transitions
    assert (low, high) == (0, 1) and t_high - t_low == pytest.approx(1e-4)
    first_select = next(when for when, level in cs.transitions if level == 0)
    assert first_select - t_high >= 8.9e-3
    # with DRDY the driver reads each conversion once, when DRDY fell: one RDATA1 per input
    assert sum(1 for mosi, _ in emu.frames if mosi[0] == 0x12) == 2


class _CountingTime(FakeTime):
    """FakeTime that counts the sleeps."""

    def __init__(self) -> None:
        super().__init__()
        self.sleeps = 0

    def sleep(self, s: float) -> None:
        self.sleeps += 1
        super().sleep(s)


def test_drdy_wakes_the_host_at_the_conversions_end_without_polling():
    """The real line blocks on DRDY's falling edge; the emulated one sleeps until the chip's
    next conversion ends (1 ms at a time at most) instead of polling every 50 us."""
    t = _CountingTime()
    emu, cs, reset = _hat(t)
    adc = Ads1263(emu, "/dev/spidev0.0", sleep=t.sleep, clock=t.clock, cs=cs, reset=reset,
                  drdy=emu.drdy)
    adc.configure(data_rate_sps=100)
    adc.select(0)
    assert emu.drdy.wait_low(1.0)
    first = t.now
    adc.read_frame()                       # the conversion read: DRDY high again
    assert emu.drdy.get_value() == 1
    t.sleeps = 0
    assert emu.drdy.wait_low(1.0)
    # the next conversion ends one period (10 ms at 100 SPS) after the first
    assert t.now - first == pytest.approx(0.01, abs=1e-9)
    assert t.sleeps <= 11                 # at most 1 ms a sleep; polling took 200
    # stopped, DRDY never falls by itself: the wait polls until its timeout, then says so
    adc.read_frame()
    cs.set_value(0)
    emu.xfer2([0x0A])                      # STOP1
    cs.set_value(1)
    t.sleep(0.02)
    assert emu.drdy.wait_low(0.002) is False


def test_the_old_driver_on_the_hat_finds_no_chip():
    t = FakeTime()
    emu, cs, reset = _hat(t)
    # CS on spidev's CE0 only: BCM22 stays high, the chip never listens
    with pytest.raises(DeviceNotFound, match=r"/dev/spidev0.0 ADC1: .*reads 0x00.*BCM22"):
        Ads1263(emu, "/dev/spidev0.0", sleep=t.sleep, clock=t.clock).probe()
    t2 = FakeTime()
    emu2, cs2, _ = _hat(t2, reset_level=0)
    # CS driven but RESET left low: the chip is held in reset
    with pytest.raises(DeviceNotFound, match=r"/dev/spidev0.0 ADC1: no ADS1263 answers"):
        Ads1263(emu2, "/dev/spidev0.0", sleep=t2.sleep, clock=t2.clock, cs=cs2).probe()


def test_a_drdy_that_never_falls_is_a_clear_error():
    t = FakeTime()
    emu, cs, reset = _hat(t)
    stuck = EmulatedLine("BCM17", 1, clock=t.clock, sleep=t.sleep)  # DRDY not connected
    adc = Ads1263(emu, "/dev/spidev0.0", sleep=t.sleep, clock=t.clock, cs=cs, reset=reset,
                  drdy=stuck)
    adc.configure(data_rate_sps=1200)
    with pytest.raises(DeviceError, match=r"/dev/spidev0.0 ADC1: DRDY \(BCM17\) stayed high"):
        adc.scan([(0, AINCOM)])


def test_a_chip_reset_mid_run_is_reported_once_and_the_configuration_restored():
    adc, emu, t = _adc()
    adc.configure(data_rate_sps=1200)
    emu.inputs[0] = 1.5
    assert adc.volts(adc.scan([(0, AINCOM)])[0]) == pytest.approx(1.5, abs=1e-8)
    emu.xfer2([0x06])  # a reset the driver did not ask for (a supply glitch)
    with pytest.raises(DeviceReset, match="configuration restored"):
        adc.scan([(0, AINCOM)])
    assert adc.resets_seen == 1
    assert adc.read_registers(0x05, 1) == [0x89]  # 1200 SPS again, not the reset's 20 SPS
    assert adc.read_registers(0x0F, 1) == [0x24]  # AVDD/AVSS again, not the internal 2.5 V
    assert adc.volts(adc.scan([(0, AINCOM)])[0]) == pytest.approx(1.5, abs=1e-8)


def test_the_internal_reference_scales_volts():
    adc, emu, _ = _adc()
    adc.configure(data_rate_sps=1200, refmux=0x00)
    emu.inputs[3] = 1.25
    (code,) = adc.scan([(3, AINCOM)])
    assert code == 0x40000000 and adc.volts(code) == pytest.approx(1.25, abs=1e-8)


def test_fir_only_at_its_rates():
    adc, _, _ = _adc()
    with pytest.raises(ValueError, match="FIR filter exists only"):
        adc.configure(data_rate_sps=1200, filter_name="fir")


def test_a_cs_line_switches_spidev_chip_select_off():
    class Spidev:
        no_cs = False

        def xfer2(self, data):
            return [0] * len(data)

    spi = Spidev()
    Ads1263(spi, "/dev/spidev0.0", cs=EmulatedLine("BCM22"))
    assert spi.no_cs is True
    spi2 = Spidev()
    Ads1263(spi2, "/dev/spidev0.0")
    assert spi2.no_cs is False


# --- drivers.gpio over a stand-in gpiod (libgpiod v2 API) -----------------------------------


class _FakeRequest:
    def __init__(self, chip, config):
        self.chip, self.config, self.values, self.events = chip, config, {}, []
        self.released = False

    def set_value(self, pin, value):
        self.values[pin] = value

    def get_value(self, pin):
        return self.values.get(pin, "ACTIVE")

    def wait_edge_events(self, timeout):
        return bool(self.events)

    def read_edge_events(self):
        events, self.events = self.events, []
        return events

    def release(self):
        self.released = True


@pytest.fixture
def fake_gpiod(monkeypatch):
    requests = []
    chips = {"/dev/gpiochip0": 54}

    def request_lines(path, consumer=None, config=None):
        if path not in chips:
            raise FileNotFoundError(2, "No such file or directory", path)
        (pin,) = config
        if pin >= chips[path]:
            raise ValueError("line offset of out range")
        req = _FakeRequest(path, config)
        req.consumer = consumer
        requests.append(req)
        return req

    line = types.SimpleNamespace(
        Direction=types.SimpleNamespace(INPUT="INPUT", OUTPUT="OUTPUT"),
        Value=types.SimpleNamespace(ACTIVE="ACTIVE", INACTIVE="INACTIVE"),
        Edge=types.SimpleNamespace(FALLING="FALLING"),
        Bias=types.SimpleNamespace(PULL_UP="PULL_UP", PULL_DOWN="PULL_DOWN",
                                   DISABLED="DISABLED", AS_IS="AS_IS"))
    module = types.SimpleNamespace(request_lines=request_lines, line=line,
                                   LineSettings=lambda **kw: kw)
    monkeypatch.setitem(sys.modules, "gpiod", module)
    return requests


def test_hat_lines_are_requested_at_the_hats_pins(fake_gpiod):
    lines = gpio.open_hat_lines()
    by_pin = {next(iter(r.config)): r for r in fake_gpiod}
    assert set(by_pin) == {22, 18, 17}
    assert by_pin[22].config[22] == {"direction": "OUTPUT", "output_value": "ACTIVE"}
    assert by_pin[18].config[18] == {"direction": "OUTPUT", "output_value": "ACTIVE"}
    assert by_pin[17].config[17] == {"direction": "INPUT", "edge_detection": "FALLING",
                                     "bias": "PULL_UP"}
    assert {r.chip for r in fake_gpiod} == {"/dev/gpiochip0"}
    lines.cs.set_value(0)
    assert by_pin[22].values[22] == "INACTIVE"
    lines.close()
    assert all(r.released for r in fake_gpiod)


def test_a_missing_chip_or_line_names_the_chip_and_the_pin(fake_gpiod):
    with pytest.raises(DeviceError, match=r"^/dev/gpiochip4 GPIO22: cannot request"):
        gpio.GpiodOutput("/dev/gpiochip4", 22)
    with pytest.raises(DeviceError, match=r"^/dev/gpiochip0 GPIO99: cannot request .* input"):
        gpio.GpiodInput("/dev/gpiochip0", 99)
    # a HAT whose DRDY pin is wrong releases the lines it already holds
    with pytest.raises(DeviceError, match="GPIO77"):
        gpio.open_hat_lines(drdy_pin=77)
    assert [r.released for r in fake_gpiod] == [True, True]


def test_without_gpiod_the_error_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "gpiod", None)  # import gpiod raises ImportError
    with pytest.raises(DeviceError, match=r"/dev/gpiochip0 GPIO18: .*pip install"):
        gpio.GpiodOutput("/dev/gpiochip0", 18)


def test_wait_low_on_a_gpiod_line_follows_the_edges(fake_gpiod):
    t = FakeTime()
    drdy = gpio.GpiodInput("/dev/gpiochip0", 17, clock=t.clock)
    req = fake_gpiod[0]
    req.events = ["stale falling edge"]
    req.values[17] = "ACTIVE"  # high: no data

    def wait(timeout):  # time passes while the kernel waits; an edge comes after 1 ms
        t.now += min(timeout, 1e-3)
        if t.now >= 1e-3:
            req.values[17] = "INACTIVE"
            req.events.append("falling edge")
        return bool(req.events)

    req.wait_edge_events = lambda timeout: bool(req.events) if timeout == 0 else wait(timeout)
    assert drdy.wait_low(0.01) is True
    assert t.now == pytest.approx(1e-3)
    req.values[17] = "ACTIVE"
    req.wait_edge_events = lambda timeout: (setattr(t, "now", t.now + timeout) or False)
    assert drdy.wait_low(0.005) is False


def test_a_line_keeps_only_its_last_transitions():
    """A CS line toggles about a thousand times a second in a service: its trace is bounded
    (the last TRANSITIONS_KEPT levels), not a list that grows for as long as it runs."""
    from sim.devices.gpio import TRANSITIONS_KEPT

    t = FakeTime()
    line = EmulatedLine("BCM22", 1, clock=t.clock, sleep=t.sleep)
    for k in range(3 * TRANSITIONS_KEPT):
        t.now = k * 1e-3
        line.set_value(k % 2)
    assert len(line.transitions) == TRANSITIONS_KEPT
    assert line.transitions[-1] == (pytest.approx((3 * TRANSITIONS_KEPT - 1) * 1e-3), 1)
    assert line.transitions[0][0] == pytest.approx(2 * TRANSITIONS_KEPT * 1e-3)
