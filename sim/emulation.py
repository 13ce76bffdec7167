"""The simulated robot's devices, handed to a real service in place of the host's buses.

``EmulatedDevices`` answers a service's ``"emulated"`` buses (``services.runtime.devices``) with
the rigs of ``sim.rigs``: the imu service gets two BNO055 emulators on an I2C bus, the
wire service an ADS1263 whose wipers follow the plant, the valves an MCP4728 (whose outputs set
the simulated regulators on ``sim/regulators``) and an ADS1263 reading the monitor outputs, the
mocap service a NatNet server on loopback. Every rig reads ``sim/truth`` through the scenario's
sensor error models, as ``softfuse eval`` does. With ``arm_scenario`` the devices are an arm's:
chain_imu gets its N + 1 BNO055s behind a TCA9548A (sim.rigs.chain_imu), chain_wire an ADS1263
whose inputs carry its 3 N wires (sim.rigs.chain_wire), both following ``sim/chain_truth``
through the arm scenario's error models, as ``softfuse eval --robot-file`` does, and the valve
service of segment j (``segment = j``) its own MCP4728 (at its ``dac_address``), whose outputs
set segment j's simulated regulators on ``segment/{j}/sim/regulators``, and ADS1263, reading
monitors that follow segment j's chambers in ``sim/chain_truth``. The host's
clock error of the scenario (``timing.clock_offset_s``) becomes the process's clock offset.

``python -m sim.emulated_host`` installs these devices and then runs the service (what
``softfuse sim`` starts for every process of its host).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import msgspec

from drivers.errors import DeviceError
from drivers.mcp4728 import MCP4728_ADDRESS
from schemas import PressureCommand, keys
from schemas.config_files import ConfigError
from services.runtime.devices import EMULATED, Devices
from sim.scenario import Scenario, scenario_named
from sim.sensors import SENSOR_HOST

#: the host each device service runs on, whose clock error it takes (scenario timing): the
#: host of the sensor it reads, as the sensor models have it (the valves read the pressures)
SERVICE_HOST = {service: SENSOR_HOST[sensor] for service, sensor in
                (("imu", "imu"), ("wire", "wire"), ("valves", "pressure"), ("mocap", "mocap"),
                 ("chain_imu", "imu"), ("chain_wire", "wire"))}


class EmulationSettings(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """What the simulated robot is, for a process of the simulated host."""

    scenario: str = "sine25"  # whose truth and sensor errors to simulate
    scenarios_file: str = ""  # "" = the packaged benchmark
    start_epoch_s: float = 0.0  # the experiment's t = 0 on the wall clock (0: the first truth)
    #: where the host's chips keep their registers between its processes while the run lasts,
    #: as powered chips do when the service driving them restarts ("": each process finds its
    #: chips just powered on)
    power_dir: str = ""
    #: an arm's scenario (sim/scenarios_arm.toml, or ``scenarios_file``): the devices are that
    #: arm's ("": the planar robot's ``scenario``)
    arm_scenario: str = ""


class EmulatedDevices(Devices):
    """The devices of service ``service`` on the simulated robot (real ones for a real path)."""

    def __init__(self, service: str, node: Any, params: Any, settings: EmulationSettings
                 ) -> None:
        self.service = service
        self.node = node
        self.params = params
        self.settings = settings
        self._scenario: Scenario | None = None
        self._truth = None
        self._valve_rig = None
        self._wire_rig = None
        self._mocap_rig = None
        self._arm = None
        host = SERVICE_HOST.get(service)
        timing = self.arm.timing if settings.arm_scenario else self.scenario.timing
        offset_s = timing.clock_offset_s.get(host, 0.0) if host else 0.0
        self.clock_offset_ns = int(offset_s * 1e9)

    @property
    def scenario(self) -> Scenario:
        if self._scenario is None:
            s = self.settings
            self._scenario = scenario_named(s.scenario, s.scenarios_file or None)
        return self._scenario

    @property
    def arm(self):  # noqa: ANN201 - sim.chain_scenario.ChainScenario, imported when needed
        """The arm's scenario (``arm_scenario``)."""
        if self._arm is None:
            from sim.chain_scenario import chain_scenario_named

            s = self.settings
            self._arm = chain_scenario_named(s.arm_scenario, s.scenarios_file or None)
        return self._arm

    def _truth_follower(self):  # noqa: ANN202
        from sim.rigs.truth import TruthFollower

        if self._truth is None:
            self._truth = TruthFollower(self.settings.start_epoch_s)
            self.node.subscribe(keys.SIM_TRUTH, self._truth.on_truth)
        return self._truth

    def _chain_truth_follower(self):  # noqa: ANN202
        """A sim.rigs.chain_imu.ChainTruthFollower subscribed to ``sim/chain_truth``."""
        from sim.rigs.chain_imu import ChainTruthFollower

        follower = ChainTruthFollower(self.settings.start_epoch_s)
        self.node.subscribe(keys.SIM_CHAIN_TRUTH, follower.on_truth)
        return follower

    def _valves(self):  # noqa: ANN202
        """The valve service's chips (sim.rigs.valves.ValveRig): the planar robot's, or with
        ``arm_scenario`` those of the arm's segment ``params.segment``."""
        from sim.rigs.valves import ValveRig

        if self._valve_rig is None:
            p = self.params
            if not MCP4728_ADDRESS <= p.dac_address <= MCP4728_ADDRESS + 7:
                raise ConfigError("params", "dac_address", f"expected 0x60..0x67 (the "
                                  f"MCP4728's 1100 A2 A1 A0), got {p.dac_address:#x}")
            if self.settings.arm_scenario:
                key, chambers = self._segment_valves(p.segment)
            else:
                key, chambers = keys.SIM_REGULATORS, self._truth_follower()
            regulators = self.node.publisher(key, PressureCommand)

            def publish(set_points_pa: tuple[float, float, float]) -> None:
                regulators.put(PressureCommand(t_ns=self.node.now_ns(), pressure_pa=set_points_pa,
                                               t_source_ns=0))

            self._valve_rig = ValveRig(chambers, p.regulator, p.monitor_inputs, p.dac_channels,
                                       publish, p.dac_address)
        return self._valve_rig

    def _segment_valves(self, j: int):  # noqa: ANN202
        """Segment ``j``'s regulators key and chambers (sim.rigs.valves.SegmentChambers), or
        a ConfigError if the arm has no segment ``j``."""
        from sim.rigs.valves import SegmentChambers

        s = self.settings
        n = self.arm.model_robot(s.scenarios_file or None).chain.n_segments
        if not 1 <= j <= n:
            raise ConfigError("params", "segment", f"expected 1..{n} (a segment of "
                              f"{s.arm_scenario}'s arm of {n}), got {j}")
        return keys.segment_sim_regulators(j), SegmentChambers(self._chain_truth_follower(), j)

    def i2c(self, path: str) -> Any:
        if path != EMULATED:
            return super().i2c(path)
        if self.service == "chain_imu":
            from sim.rigs.chain_imu import ChainImuRig

            power_dir = Path(self.settings.power_dir) if self.settings.power_dir else None
            return ChainImuRig(self.arm, self._chain_truth_follower(),
                               self.settings.scenarios_file or None,
                               power_dir=power_dir).bus
        if self.service == "imu":
            from sim.rigs.imu import ImuRig

            power_dir = Path(self.settings.power_dir) if self.settings.power_dir else None
            return ImuRig(self.scenario, self._truth_follower(), power_dir).bus
        if self.service == "valves":
            return self._valves().bus
        return super().i2c(path)

    def spi(self, path: str) -> Any:
        if path != EMULATED:
            return super().spi(path)
        if self.service == "wire":
            from sim.rigs.wire import RefreshingSpi, WireRig

            self._wire_rig = WireRig(self.scenario, self._truth_follower(), self.params.stroke_m)
            return RefreshingSpi(self._wire_rig)
        if self.service == "chain_wire":
            from sim.rigs.chain_wire import ChainWireRig

            p = self.params
            self._wire_rig = ChainWireRig(self.arm, self._chain_truth_follower(), p.stroke_m,
                                          p.inputs, self.settings.scenarios_file or None,
                                          segments=p.segments)
            return self._wire_rig.adc  # spidev-like itself: xfer2, and its lines
        if self.service == "valves":
            return self._valves().spi
        return super().spi(path)

    def _emulated_adc(self):  # noqa: ANN202
        """The emulated ADS1263 this process's SPI bus carries (its board brings its lines)."""
        rig = self._wire_rig if self.service in ("wire", "chain_wire") else self._valve_rig
        return rig.adc if rig is not None else None

    def _adc_line(self, chip: str, pin: int):  # noqa: ANN202
        adc = self._emulated_adc()
        if adc is None:
            return None
        wiring = self.params.adc_lines
        names = {wiring.cs_pin: "cs", wiring.reset_pin: "reset", wiring.drdy_pin: "drdy"}
        if pin not in names:
            raise DeviceError(chip, f"GPIO{pin}", "the emulated ADS1263 has lines "
                              f"{sorted(names)} (cs, reset, drdy) only")
        return adc.line(names[pin])

    def gpio_output(self, chip: str, pin: int, initial: int = 1) -> Any:
        line = self._adc_line(chip, pin)
        return line if line is not None else super().gpio_output(chip, pin, initial)

    def gpio_input(self, chip: str, pin: int) -> Any:
        line = self._adc_line(chip, pin)
        return line if line is not None else super().gpio_input(chip, pin)

    def natnet_server(self, address: str, command_port: int, data_port: int
                      ) -> tuple[str, int, int]:
        if address != EMULATED or self.service != "mocap":
            return super().natnet_server(address, command_port, data_port)
        from sim.rigs.mocap import MocapRig

        p = self.params
        self._mocap_rig = MocapRig(self.scenario, self._truth_follower(), p.base_id, p.tip_id,
                                   base_name=p.base_body or "base", tip_name=p.tip_body or "tip")
        return "127.0.0.1", self._mocap_rig.server.command_port, 0

    def close(self) -> None:
        if self._mocap_rig is not None:
            self._mocap_rig.close()
