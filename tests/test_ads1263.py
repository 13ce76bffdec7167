"""ADS1263 driver against the SPI emulator, fault cases included."""

from __future__ import annotations

import pytest

from conftest import FakeTime
from drivers.ads1263 import Ads1263, ChecksumError, checksum
from drivers.errors import DeviceError, DeviceNotFound
from sim.devices.ads1263 import Ads1263Emulator


def _adc(**kw):
    t = FakeTime()
    emu = Ads1263Emulator(clock=t.clock, **kw)
    return Ads1263(emu, "/dev/spidev0.0", sleep=t.sleep, clock=t.clock), emu, t


def test_checksum_matches_the_datasheet_example():
    assert checksum([0x12, 0x34, 0x56, 0x78]) == 0xAF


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
    # each mux change restarted the conversion: the scan waited for fresh data each time
    assert t.now >= 2 / 400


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
