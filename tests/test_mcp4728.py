"""MCP4728 driver against its emulator; ITV1030 conversions."""

from __future__ import annotations

import pytest

from drivers.errors import DeviceError, DeviceNotFound
from drivers.mcp4728 import Itv1030, Mcp4728
from sim.devices.i2c_bus import EmulatedSMBus
from sim.devices.mcp4728 import Mcp4728Emulator


def _dac():
    bus = EmulatedSMBus()
    emu = Mcp4728Emulator()
    bus.attach(0x60, emu)
    return Mcp4728(bus, "/dev/i2c-1"), emu


def test_channel_writes_reach_the_chip():
    dac, emu = _dac()
    dac.probe()
    assert dac.write_volts(2, 2.5) == 2048
    dac.write_code(0, 4095)
    assert emu.codes == [4095, 0, 2048, 0]
    assert emu.volts(2) == pytest.approx(2.5, abs=5 / 4095)


def test_missing_device_names_bus_and_address():
    dac = Mcp4728(EmulatedSMBus(), "/dev/i2c-1")
    with pytest.raises(DeviceNotFound, match=r"/dev/i2c-1 address 0x60: no MCP4728"):
        dac.probe()
    with pytest.raises(DeviceError, match="0x60"):
        dac.write_code(0, 1)


def test_out_of_range_requests_are_refused():
    dac, _ = _dac()
    with pytest.raises(ValueError):
        dac.write_code(4, 0)
    with pytest.raises(ValueError):
        dac.write_code(0, 4096)
    assert dac.code_for_volts(-1.0) == 0 and dac.code_for_volts(99.0) == 4095
    with pytest.raises(ValueError):
        dac.code_for_volts(float("nan"))


def test_itv1030_conversions_round_trip():
    itv = Itv1030()
    assert itv.command_volts(0.25e6) == pytest.approx(2.5)
    assert itv.pressure_from_command(2.5) == pytest.approx(0.25e6)
    assert itv.pressure_from_monitor(1.0) == 0.0
    assert itv.pressure_from_monitor(3.0) == pytest.approx(0.25e6)
    for p in (0.0, 1e5, 2.4e5, 0.5e6):
        assert itv.pressure_from_monitor(itv.monitor_volts(p)) == pytest.approx(p)
    assert itv.command_volts(-5.0) == 0.0 and itv.command_volts(9e9) == 5.0
