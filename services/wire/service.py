"""The wire service: the two draw-wire sensors on an ADS1263 -> wire/sample (eq 3.8).

``bus`` is an SPI device path such as ``/dev/spidev0.0``, opened by the node's devices; under
``softfuse sim`` the default ``"emulated"`` is an emulated ADS1263 whose inputs follow the
simulated robot. Nothing else differs.
"""

from __future__ import annotations

import msgspec

from drivers.ads1263 import AINCOM, Ads1263, Ads1263Wiring
from drivers.errors import DeviceError
from model.wire_angle import WireAngleTracker
from schemas import WireSample, keys
from services.runtime import Service, run_service
from services.runtime.calibration_store import KeptCalibration
from services.wire.scan_timing import FILTER, check_scan_fits


class WireParams(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    bus: str = "emulated"  # "emulated" or an SPI device path (/dev/spidev0.0)
    rate_hz: float = 100.0
    wire1_input: int = 0  # AIN of wire 1's wiper
    wire2_input: int = 1
    stroke_m: float = 0.5  # wire length at full scale (code 2^31)
    radial_distance_m: float = 0.025  # d_r of eq 3.8
    data_rate_sps: float = 1200.0  # two mux restarts per sample must fit in 1 / rate_hz
    calibration_dir: str = ""  # where the rest calibration is kept for restarts ("" = tmp)
    calibration_s: float = 2.0
    #: the ADC's CS, RESET and DRDY lines (default: the Waveshare HAT's; gpio_chip "" = none)
    adc_lines: Ads1263Wiring = msgspec.field(default_factory=Ads1263Wiring)


class WireService(Service):
    """Scans both wires at rate_hz and publishes their lengths and the bending angle."""

    NAME = "wire"
    DESCRIPTION = "Draw-wire sensors on an ADS1263 -> wire/sample (eq 3.8)."
    Params = WireParams

    def __init__(self, node, params: WireParams) -> None:  # noqa: ANN001
        super().__init__(node, params)
        devices = node.devices
        check_scan_fits(2, params.rate_hz, params.data_rate_sps, self.NAME)
        self.adc = Ads1263.wired(devices.spi(params.bus), params.bus, params.adc_lines,
                                 devices.gpio_output, devices.gpio_input)
        self.tracker = WireAngleTracker(params.radial_distance_m, params.calibration_s)
        self.kept = KeptCalibration(self.tracker, node.robot, "wire", params.calibration_dir)
        self.sample = node.publisher(keys.WIRE_SAMPLE, WireSample)

    def run(self) -> None:
        p = self.params
        self.adc.configure(data_rate_sps=p.data_rate_sps, filter_name=FILTER)
        inputs = [(p.wire1_input, AINCOM), (p.wire2_input, AINCOM)]
        for _ in self.node.every(p.rate_hz):
            t_ns = self.node.now_ns()
            try:
                c1, c2 = self.adc.scan(inputs)
            except DeviceError as exc:
                self.node.stats.record_error(str(exc))
                continue
            l1, l2 = self.adc.ratio(c1) * p.stroke_m, self.adc.ratio(c2) * p.stroke_m
            theta = self.tracker.update(t_ns * 1e-9, l1, l2)
            self.kept.after_update()  # measured at rest: keep it for a restart
            self.sample.put(WireSample(t_ns=t_ns, l1_m=l1, l2_m=l2, theta_wire_rad=theta,
                                       raw_codes=(c1, c2)))


def main(argv: list[str] | None = None) -> int:
    return run_service(WireService, argv)
