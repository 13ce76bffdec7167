"""The arm's IMUs through their drivers: N + 1 BNO055s behind a TCA9548A (services.imu.
chain_service's placement) on the emulated chips of sim.rigs.chain_imu, against the arm's IMU
model that the evaluation reads directly."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.bno055 import Bno055, configure_all
from drivers.tca9548a import Tca9548a
from schemas import SegmentTruth, SimChainTruth
from schemas.config_files import ConfigError
from services.imu.chain_service import chain_devices, default_placement, placement
from sim.chain_scenario import chain_scenario_named
from sim.chain_sensors import ChainTrueState
from sim.rigs.chain_imu import ChainImuRig, ChainTruthFollower

ACCEL_LSB_MPS2 = 0.01  # BNO055: 100 LSB per m/s^2
GYRO_LSB_RPS = 1.0 / 900.0  # 900 LSB per rad/s


def test_the_imus_sit_two_per_channel_unless_placed_otherwise():
    assert default_placement(4) == [(0, 0x28), (0, 0x29), (1, 0x28), (1, 0x29)]
    assert default_placement(3) == [(0, 0x28), (0, 0x29), (1, 0x28)]
    assert placement(4, [], [], "test") == default_placement(4)
    assert placement(2, [3, 5], [0x29, 0x29], "test") == [(3, 0x29), (5, 0x29)]
    with pytest.raises(ConfigError, match="expected one per IMU"):
        placement(4, [0, 0, 1], [], "test")
    with pytest.raises(ConfigError, match="two IMUs at one channel and address"):
        placement(2, [0, 0], [0x28, 0x28], "test")


def test_a_hosts_share_of_the_imus_sits_where_it_sits_in_the_one_switch_layout():
    """chain_imu ``devices`` (one Pi's IMUs of an arm wired to several): their default
    places are theirs among all N + 1; an unknown device or one twice is named."""
    assert chain_devices(3, [], "test") == ["base", "end1", "end2", "end3"]
    assert chain_devices(3, ["end2", "end3"], "test") == ["end2", "end3"]
    assert placement(2, [], [], "test", subset_of=(4, [2, 3])) == [(1, 0x28), (1, 0x29)]
    assert placement(2, [0, 0], [0x28, 0x29], "test", subset_of=(4, [2, 3])) == [
        (0, 0x28), (0, 0x29)]
    with pytest.raises(ConfigError, match="devices"):
        chain_devices(3, ["end4"], "test")
    with pytest.raises(ConfigError, match="each device once"):
        chain_devices(3, ["end1", "end1"], "test")
    with pytest.raises(ConfigError, match=r"expected one per IMU \(2: its devices\)"):
        placement(2, [0], [], "test", subset_of=(4, [2, 3]))


def test_the_drivers_read_through_the_switch_what_the_arms_imu_model_gives():
    scenario = chain_scenario_named("arm3_open")
    epoch = time.time() - 5.0  # the experiment began 5 s ago
    follower = ChainTruthFollower(epoch)
    read_at = epoch + 5.0123  # every read of this test: one instant, one model sample
    rig = ChainImuRig(scenario, follower, clock=lambda: read_at)
    mux = Tca9548a(rig.bus, "emulated", 0x70)
    imus = [Bno055(mux.channel_bus(c), mux.channel_name(c), a) for c, a in default_placement(4)]
    mux.probe()
    assert len(configure_all(imus)) == 4  # chips just powered on: reset (650 ms, real time)
    rng = np.random.default_rng(5)
    q, qd = rng.normal(0.0, 0.3, 6), rng.normal(0.0, 0.2, 6)
    qdd = rng.normal(0.0, 0.5, 6)
    follower.on_truth("", SimChainTruth(
        t_ns=int(read_at * 1e9),  # read at its own stamp: no extrapolation
        segments=[SegmentTruth(bend_x_rad=q[2 * j], bend_y_rad=q[2 * j + 1],
                               rate_x_rps=qd[2 * j], rate_y_rps=qd[2 * j + 1],
                               accel_x_rps2=qdd[2 * j], accel_y_rps2=qdd[2 * j + 1])
                  for j in range(3)],
        tip_position_m=(0.0, 0.0, 0.6)))
    frames = [imu.read() for imu in imus]
    k = int(5.0123 / rig.model.stream.period_s)
    assert rig._k == k and all(f is not None for f in frames)
    state = ChainTrueState(k * rig.model.stream.period_s, q, qd, qdd, np.zeros((3, 3)))
    expected = rig.model.read(k, state)
    for i, frame in enumerate(frames):
        # the chip's registers: one LSB of each (the model's reading, rounded)
        assert frame.accel_mps2 == pytest.approx(expected.accel_mps2[i], abs=ACCEL_LSB_MPS2)
        assert frame.gyro_rps == pytest.approx(expected.gyro_rps[i], abs=GYRO_LSB_RPS)
    # the end IMUs do not read alike: each is its own chip on its own place
    assert len({tuple(f.accel_mps2) for f in frames}) == 4


def test_the_arms_chips_stay_powered_across_the_services_restarts(tmp_path):
    """sim.rigs.chain_imu with a power directory: a restarted chain_imu service's drivers find
    the N + 1 chips behind the switch as the killed one configured them (no reset); a chip
    whose state was lost is reset alone; without a folder every process powers them on."""
    scenario = chain_scenario_named("arm3_open")

    def drivers(rig: ChainImuRig) -> list[Bno055]:
        mux = Tca9548a(rig.bus, "emulated", 0x70)
        mux.probe()
        return [Bno055(mux.channel_bus(c), mux.channel_name(c), a)
                for c, a in default_placement(4)]

    first = ChainImuRig(scenario, ChainTruthFollower(), power_dir=tmp_path)
    assert len(configure_all(drivers(first))) == 4  # powered on: reset (650 ms, real time)
    assert [chip.resets for chip in first.chips] == [1, 1, 1, 1]
    assert len(list(tmp_path.glob("bno055-*.json"))) == 4  # one state per chip
    again = ChainImuRig(scenario, ChainTruthFollower(), power_dir=tmp_path)  # restarted
    assert configure_all(drivers(again)) == []
    assert [chip.resets for chip in again.chips] == [0, 0, 0, 0]
    (tmp_path / "bno055-1-0x28.json").unlink()  # end 2's chip lost its power
    third = ChainImuRig(scenario, ChainTruthFollower(), power_dir=tmp_path)
    reset = configure_all(drivers(third))
    assert [imu.address for imu in reset] == [0x28] and reset[0].bus_name.endswith("1")
    assert [chip.resets for chip in third.chips] == [0, 0, 1, 0]
    fresh = ChainImuRig(scenario, ChainTruthFollower())
    assert len(configure_all(drivers(fresh))) == 4
