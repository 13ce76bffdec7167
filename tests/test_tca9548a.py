"""TCA9548A driver and emulator, after TI's datasheet SCPS207F.

Expected values are written out here from the datasheet: address 0x70 | A2 A1 A0 (table 1),
the control register's bit n enabling channel n, 0x00 at power-up and after RESET (table 2),
several bytes written keeping the last (8.5.4), and the BNO055's CHIP_ID 0xA0 and its scale
(100 LSB per m/s^2). Nothing expected is computed by the code under test.
"""

from __future__ import annotations

import errno

import pytest

from conftest import FakeTime
from drivers.bno055 import MODE_ACCGYRO, Bno055
from drivers.errors import DeviceError, DeviceNotFound
from drivers.tca9548a import Tca9548a
from sim.devices.bno055 import Bno055Emulator
from sim.devices.gpio import EmulatedLine
from sim.devices.i2c_bus import EmulatedSMBus
from sim.devices.mcp4728 import Mcp4728Emulator
from sim.devices.tca9548a import Tca9548aEmulator

BUS = "i2c-1"


def _rig(address: int = 0x70, **emulator_kw):
    bus = EmulatedSMBus(record=True)
    emu = Tca9548aEmulator(address, bus_name=BUS, **emulator_kw)
    emu.attach_to(bus)
    return bus, emu


def _imu_on(emu: Tca9548aEmulator, channel: int, t: FakeTime, address: int = 0x28):
    chip = Bno055Emulator(clock=t.clock)
    emu.channels[channel].attach(address, chip)
    return chip


# --- the control register, on the emulator's own bytes -------------------------------------


@pytest.mark.parametrize("pins, address", [(0b000, 0x70), (0b101, 0x75), (0b111, 0x77)])
def test_address_pins_table_1(pins, address):
    bus, _ = _rig(0x70 | pins)
    bus.write_byte(address, 0x01)
    assert bus.read_byte(address) == 0x01
    with pytest.raises(OSError) as nack:
        bus.read_byte(0x70 if address != 0x70 else 0x71)
    assert nack.value.errno == errno.EREMOTEIO


def test_control_register_power_up_last_byte_kept_and_read_back():
    bus, emu = _rig()
    assert bus.read_byte(0x70) == 0x00  # table 2: no channel at power-up
    bus.write_byte(0x70, 0b1000_0100)  # channels 2 and 7
    assert bus.read_byte(0x70) == 0x84 and emu.enabled == (2, 7)
    bus.write_i2c_block_data(0x70, 0x01, [0x02, 0x10])  # 8.5.4: the last byte received stays
    assert bus.read_byte(0x70) == 0x10 and emu.enabled == (4,)


def test_only_enabled_channels_are_connected():
    t = FakeTime()
    bus, emu = _rig()
    _imu_on(emu, 2, t)
    with pytest.raises(OSError):  # power-up: no channel, nothing at 0x28
        bus.read_byte_data(0x28, 0x00)
    bus.write_byte(0x70, 0x04)
    assert bus.read_byte_data(0x28, 0x00) == 0xA0
    bus.write_byte(0x70, 0x08)  # channel 3: empty
    with pytest.raises(OSError) as nack:
        bus.read_byte_data(0x28, 0x00)
    assert nack.value.errno == errno.EREMOTEIO


# --- the driver ---------------------------------------------------------------------------


def test_driver_writes_one_byte_and_verifies_it():
    bus, emu = _rig()
    mux = Tca9548a(bus, BUS)
    assert mux.probe() == 0x00
    mux.select([1, 6])
    assert emu.control == 0x42
    mux.select(5)
    mux.disable_all()
    sends = [(tr.op, tr.register, tr.data) for tr in bus.log]
    # send byte = an empty block write whose "register" is the byte; receive byte = register -1
    assert sends == [("read", -1, (0x00,)),
                     ("write", 0x42, ()), ("read", -1, (0x42,)),
                     ("write", 0x20, ()), ("read", -1, (0x20,)),
                     ("write", 0x00, ()), ("read", -1, (0x00,))]


def test_bno055_behind_channel_2_with_the_unchanged_driver():
    t = FakeTime()
    bus, emu = _rig()
    chip = _imu_on(emu, 2, t)
    mux = Tca9548a(bus, BUS)
    imu = Bno055(mux.channel_bus(2), mux.channel_name(2), 0x28, sleep=t.sleep, clock=t.clock)
    imu.configure()
    assert chip.mode == MODE_ACCGYRO and emu.control == 0x04
    chip.set_sample((0.5, -2.0, 9.75), (0.25, 0.0, -0.125))
    frame = imu.read()
    assert frame.accel_mps2 == pytest.approx((0.5, -2.0, 9.75), abs=0.0100001)
    assert frame.gyro_rps == pytest.approx((0.25, 0.0, -0.125), abs=1 / 900)


def test_two_bno055s_at_0x28_on_channels_0_and_1():
    t = FakeTime()
    bus, emu = _rig()
    base, tip = _imu_on(emu, 0, t), _imu_on(emu, 1, t)
    mux = Tca9548a(bus, BUS)
    imus = [Bno055(mux.channel_bus(ch), mux.channel_name(ch), 0x28, sleep=t.sleep,
                   clock=t.clock) for ch in (0, 1)]
    for imu in imus:
        imu.configure()
    base.set_sample((0.0, 0.0, 9.81), (0.1, 0.0, 0.0))
    tip.set_sample((0.0, 9.81, 0.0), (0.0, -0.2, 0.0))
    for _ in range(3):  # switching back and forth
        assert imus[0].read().accel_mps2 == pytest.approx((0.0, 0.0, 9.81), abs=0.0100001)
        assert emu.control == 0x01
        assert imus[1].read().gyro_rps == pytest.approx((0.0, -0.2, 0.0), abs=1 / 900)
        assert emu.control == 0x02
    assert emu.collisions == []


def test_the_channel_is_written_only_when_it_changes():
    t = FakeTime()
    bus, emu = _rig()
    _imu_on(emu, 4, t)
    mux = Tca9548a(bus, BUS)
    ch4 = mux.channel_bus(4)
    for _ in range(3):
        assert ch4.read_byte_data(0x28, 0x00) == 0xA0
    assert emu.writes == 1


# --- failure modes ------------------------------------------------------------------------


def test_absent_switch_names_bus_and_address():
    bus, emu = _rig()
    emu.present = False
    mux = Tca9548a(bus, BUS)
    with pytest.raises(DeviceNotFound, match=r"^i2c-1 TCA9548A at 0x70: no answer reading"):
        mux.probe()
    with pytest.raises(DeviceNotFound, match=r"no ACK writing the control register 0x08 "
                                             r"\(channels 3\)"):
        mux.channel_bus(3).read_byte_data(0x28, 0x00)


def test_no_device_on_the_channel_names_bus_switch_channel_and_address():
    bus, _ = _rig()
    mux = Tca9548a(bus, BUS)
    with pytest.raises(DeviceNotFound) as missing:
        mux.channel_bus(3).read_i2c_block_data(0x28, 0x00, 1)
    assert str(missing.value).startswith("i2c-1: TCA9548A at 0x70: channel 3: no device at 0x28")
    assert missing.value.errno == errno.EREMOTEIO
    t = FakeTime()  # and through the BNO055 driver
    imu = Bno055(mux.channel_bus(3), mux.channel_name(3), 0x28, sleep=t.sleep, clock=t.clock)
    with pytest.raises(DeviceNotFound, match=r"channel 3: no device at 0x28"):
        imu.probe()


def test_stuck_channel_takes_the_bus_down_until_reset():
    t = FakeTime()
    reset = EmulatedLine("BCM27 RESET", 1, clock=t.clock)
    bus, emu = _rig(reset_line=reset)
    _imu_on(emu, 0, t)
    _imu_on(emu, 5, t)
    dac = Mcp4728Emulator()
    bus.attach(0x60, dac)  # a chip on the upstream bus itself
    mux = Tca9548a(bus, BUS, reset_line=reset, sleep=t.sleep)
    ch0, ch5 = mux.channel_bus(0), mux.channel_bus(5)
    assert ch0.read_byte_data(0x28, 0x00) == 0xA0
    emu.hold_sda_low(0)
    with pytest.raises(DeviceError, match=r"^i2c-1: TCA9548A at 0x70: channel 0 0x28: .*the "
                                          r"bus is stuck, a device on channel 0 holding SDA "
                                          r"low\?"):
        ch0.read_byte_data(0x28, 0x00)
    with pytest.raises(OSError):  # everything on the bus fails, the upstream DAC too
        bus.read_i2c_block_data(0x60, 0x00, 24)
    with pytest.raises(DeviceNotFound):  # and no other channel can be selected
        ch5.read_byte_data(0x28, 0x00)
    mux.reset()
    assert emu.control == 0x00 and list(reset.transitions) == [(0.0, 0), (1e-6, 1)]  # >= 6 ns
    assert ch5.read_byte_data(0x28, 0x00) == 0xA0
    assert len(bus.read_i2c_block_data(0x60, 0x00, 24)) == 24


def test_reset_without_a_line_says_so():
    bus, _ = _rig()
    with pytest.raises(DeviceError, match="RESET is not wired"):
        Tca9548a(bus, BUS).reset()


def test_a_switch_reset_behind_the_drivers_back_is_named_then_recovered():
    t = FakeTime()
    bus, emu = _rig()
    _imu_on(emu, 6, t)
    mux = Tca9548a(bus, BUS)
    ch6 = mux.channel_bus(6)
    assert ch6.read_byte_data(0x28, 0x00) == 0xA0
    emu.power_cycle()  # a supply glitch: control back to 0x00, the driver's cache is stale
    with pytest.raises(DeviceError, match=r"channel 6 0x28: .*control register reads 0x00 "
                                          r"\(channels none\), not channel 6"):
        ch6.read_byte_data(0x28, 0x00)
    assert ch6.read_byte_data(0x28, 0x00) == 0xA0  # reselected


def test_control_register_that_does_not_take_is_an_error():
    class _StuckRegister(Tca9548aEmulator):
        def write(self, register, data):
            super().write(register, data)
            self.control &= 0x0F  # channels 4..7 never enable

    bus = EmulatedSMBus()
    _StuckRegister(bus_name=BUS).attach_to(bus)
    with pytest.raises(DeviceError, match=r"control register reads 0x00 \(channels none\), "
                                          r"wrote 0x80 \(channels 7\)"):
        Tca9548a(bus, BUS).select(7)


def test_same_address_on_two_enabled_channels_is_a_wired_and():
    t = FakeTime()
    bus, emu = _rig()
    a, b = _imu_on(emu, 0, t), _imu_on(emu, 1, t)
    for chip in (a, b):
        chip.write(0x3D, [0x05])  # ACCGYRO, so the data registers hold the samples
    a.set_sample((1.0, 0.0, 0.0), (0.0, 0.0, 0.0))  # ACC_X 100 LSB = 0x0064
    b.set_sample((0.5, 0.0, 0.0), (0.0, 0.0, 0.0))  # ACC_X 50 LSB = 0x0032
    mux = Tca9548a(bus, BUS)
    mux.select([0, 1])
    assert bus.read_byte_data(0x28, 0x00) == 0xA0  # identical IDs: the collision is invisible
    assert bus.read_i2c_block_data(0x28, 0x08, 2) == [0x64 & 0x32, 0x00]  # the data garbled
    bus.write_byte_data(0x28, 0x07, 1)  # a write reaches both
    assert a.page == 1 and b.page == 1
    assert emu.collisions == [(0x28, (0, 1))] * 3


def test_same_address_collision_as_an_error():
    t = FakeTime()
    bus, emu = _rig(collision="error")
    _imu_on(emu, 2, t)
    _imu_on(emu, 7, t)
    Tca9548a(bus, BUS).select([2, 7])
    with pytest.raises(OSError, match=r"i2c-1: TCA9548A at 0x70: address collision at 0x28: "
                                      r"channel 2 and channel 7 both hold a device there"):
        bus.read_byte_data(0x28, 0x00)


def test_bad_requests_are_refused():
    bus, _ = _rig()
    mux = Tca9548a(bus, BUS)
    for channel in (8, -1, True, 2.0):
        with pytest.raises(ValueError, match="channel must be 0..7"):
            mux.channel_bus(channel)
    with pytest.raises(ValueError, match="one byte"):
        mux.select_mask(0x100)
    with pytest.raises(ValueError, match="0x70..0x77"):
        Tca9548a(bus, BUS, 0x78)
