"""The chain wire service: an arm's 3 N draw wires on one ADS1263 -> segment/{j}/wire.

Each segment of an arm carries three draw-wire pots at its chambers' angles (sim.chain_sensors'
wires; robots/*.toml). Their wipers go to the ADS1263's analog inputs, each measured against
AINCOM (tied to AVSS), ratiometric: the pots are excited from AVDD and REFMUX = AVDD/AVSS, so
code / 2^31 is the wiper's position as a fraction of the pot's stroke (drivers.ads1263; TI
ADS1262/ADS1263 datasheet SBAS661C). Wire i (1..3) of segment j (1..N) is on AIN 3 (j - 1) +
i - 1 unless ``inputs`` says otherwise (``wire_inputs``).

One ADC, at most three segments: the ADS1263 has ten analog inputs, AIN0..AIN9, plus AINCOM
(SBAS661C's input multiplexer: INPMUX 06h, MUXP 7:4 and MUXN 3:0, codes 0h-9h AIN0-AIN9, Ah
AINCOM), so 3 N wires fit for N <= 3. An arm of four segments (12 wires), or one whose
segments' wires go to several Pis, runs a chain_wire per ADC, each reading its ``segments``
(their wires on its AIN 0.. in order unless ``inputs`` says otherwise; the chain fusion's
``wire_groups`` says which come together); four segments on one ADC are refused with a
configuration error naming ``robot_file``.

Each scan (``rate_hz``) reads every wire through the driver exactly as the planar wire service
(services.wire.service) reads its two: ``Ads1263.scan`` over the (AIN, AINCOM) pairs, one mux
restart per wire, and publishes one SegmentWires per segment on ``segment/{j}/wire``, all
stamped with the scan's acquisition time (the chain fusion groups a round by it) and carrying
the raw codes. A scan that fails (a bus error, a checksum, a chip reset) publishes nothing and is
counted in Health (``read_errors``, its message in ``last_error``).

Lengths. ``lengths_m`` = code / 2^31 * ``stroke_m`` [m]: the wire's length, full scale being
``stroke_m``. The chain fusion (services.fusion.chain_estimator, ``offer_wire``: (N, 3) [m])
reads them as each wire's length L_j + o_ji + d_w (cos a_i, sin a_i) . q_w,j, the offset o_ji
its rest calibration (``wire_rest_m``: each wire's mean at rest); only the scale, metres per
full scale, must be right. The simulated pots read that length (sim.rigs.chain_wire: the
lengths the world published itself before, sim.chain_sensors.ChainWireModel's), so the
fusion's input means what it meant then.

Timing. Every mux change restarts the conversion, and a wire's code is ready only after the
first conversion after it, t(STDR) of the datasheet's conversion-latency table (Table 9-13,
``drivers.ads1263.first_conversion_latency_s``). 3 N of them must fit in 1 / ``rate_hz``
(``check_scan_fits``): nine wires at 100 Hz need 2400 SPS or faster with the sinc1 filter
(9 x 0.841 ms = 7.6 ms; at 1200 SPS 9 x 1.258 ms = 11.3 ms do not fit); the default 4800 SPS
(9 x 0.633 ms = 5.7 ms) leaves the rest of the period to the SPI traffic.

``bus`` is an SPI device path such as ``/dev/spidev0.0``, opened by the node's devices; under
``softfuse sim`` the default ``"emulated"`` is an emulated ADS1263 whose inputs follow the
simulated arm (sim.rigs.chain_wire). Nothing else differs.
"""

from __future__ import annotations

import msgspec

from drivers.ads1263 import AINCOM, DATA_RATES_SPS, Ads1263, Ads1263Wiring
from drivers.errors import DeviceError
from schemas import SegmentWires, keys
from schemas.config_files import ConfigError
from services.runtime import Service, run_service
from services.runtime.robot_file import load_robot
from services.wire.scan_timing import FILTER, check_scan_fits

#: the ADS1263's analog inputs AIN0..AIN9 (AINCOM, code 0xA, is every wiper's negative input)
N_INPUTS = 10
WIRES_PER_SEGMENT = 3


class ChainWireParams(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The chain wire service's settings."""

    robot_file: str = "arm3"  # a robot file's path, or a name from robots/: N
    bus: str = "emulated"  # "emulated" or an SPI device path (/dev/spidev0.0)
    rate_hz: float = 100.0
    #: the AIN (0..9) of each wire's wiper, segment 1's three first (wire i of segment j at
    #: index 3 (j - 1) + i - 1); []: wire i of segment j on AIN 3 (j - 1) + i - 1
    inputs: list[int] = []
    #: the segments whose wires this process reads, its own ADC's (an arm whose wires are on
    #: several ADCs or Pis: one chain_wire each; four segments need two); []: every segment
    segments: list[int] = []
    stroke_m: float = 0.5  # wire length at full scale (code 2^31) [m]
    data_rate_sps: float = 4800.0  # 3 N mux restarts per scan must fit in 1 / rate_hz
    #: the ADC's CS, RESET and DRDY lines (default: the Waveshare HAT's; gpio_chip "" = none)
    adc_lines: Ads1263Wiring = msgspec.field(default_factory=Ads1263Wiring)

    def __post_init__(self) -> None:
        if not self.rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")
        if not self.stroke_m > 0.0:
            raise ValueError(f"stroke_m must be > 0 [m], got {self.stroke_m!r}")
        if self.data_rate_sps not in DATA_RATES_SPS:
            raise ValueError(f"data_rate_sps must be one of the ADS1263's {DATA_RATES_SPS}, "
                             f"got {self.data_rate_sps!r}")


def wire_segments(n_segments: int, segments: list[int], source: str) -> list[int]:
    """The segments (1..N) whose wires a chain_wire reads: ``segments`` (a ConfigError naming
    ``segments`` for one the arm has not, or one twice), or all of them."""
    if not segments:
        return list(range(1, n_segments + 1))
    outside = [j for j in segments if not 1 <= j <= n_segments]
    if outside or len(set(segments)) != len(segments):
        raise ConfigError(source, "segments", f"expected distinct segments 1..{n_segments}, "
                          f"got {segments}")
    return list(segments)


def wire_inputs(n_segments: int, inputs: list[int], source: str,
                subset: bool = False) -> list[int]:
    """The AIN of every wire, segment 1's three first: ``inputs``, or wire i of segment j on
    AIN 3 (j - 1) + i - 1 when it is empty.

    Parameters
    ----------
    n_segments : int
        The segments read (all N of the arm, or ``segments``'): 3 of them wires.
    inputs : list of int
        The assignment given (``ChainWireParams.inputs``), (3 N,) or empty.
    source : str
        Named in errors.

    Returns
    -------
    list of int, (3 N,)

    Raises
    ------
    ConfigError
        More wires than the ADC's ten inputs (``robot_file``, or ``segments`` when ``subset``:
        four segments need two ADCs, each its chain_wire), or an ``inputs`` of another length,
        out of 0..9 or with an input twice.
    """
    n_wires = WIRES_PER_SEGMENT * n_segments
    if n_wires > N_INPUTS:
        raise ConfigError(source, "segments" if subset else "robot_file",
                          f"{n_segments} segments have {n_wires} wires but one ADS1263 has "
                          f"{N_INPUTS} inputs (AIN0..AIN9): at most "
                          f"{N_INPUTS // WIRES_PER_SEGMENT} segments per ADC (another "
                          "chain_wire reads the others' on its own: ``segments``)")
    if not inputs:
        return list(range(n_wires))
    if len(inputs) != n_wires:
        raise ConfigError(source, "inputs", f"expected one AIN per wire ({n_wires}: three per "
                          f"segment), got {len(inputs)}")
    outside = [a for a in inputs if not 0 <= a < N_INPUTS]
    if outside:
        raise ConfigError(source, "inputs", f"expected AIN numbers 0..{N_INPUTS - 1}, got "
                          f"{outside} in {inputs}")
    twice = sorted({a for a in inputs if inputs.count(a) > 1})
    if twice:
        raise ConfigError(source, "inputs", f"expected distinct inputs, got AIN {twice} for "
                          f"more than one wire in {inputs}")
    return list(inputs)


class ChainWireService(Service):
    """Scans an arm's 3 N wires at rate_hz; publishes segment/{j}/wire per segment."""

    NAME = "chain_wire"
    DESCRIPTION = "An arm's 3 N draw wires on an ADS1263 -> segment/{j}/wire."
    Params = ChainWireParams

    def __init__(self, node, params: ChainWireParams) -> None:  # noqa: ANN001
        super().__init__(node, params)
        self.n = load_robot(params.robot_file).chain.n_segments
        self.segments = wire_segments(self.n, params.segments, self.NAME)
        self.inputs = wire_inputs(len(self.segments), params.inputs, self.NAME,
                                  subset=bool(params.segments))
        check_scan_fits(len(self.inputs), params.rate_hz, params.data_rate_sps, self.NAME)
        devices = node.devices
        self.adc = Ads1263.wired(devices.spi(params.bus), params.bus, params.adc_lines,
                                 devices.gpio_output, devices.gpio_input)
        self.wires = [node.publisher(keys.segment_wire(j), SegmentWires)
                      for j in self.segments]

    def run(self) -> None:
        p = self.params
        self.adc.configure(data_rate_sps=p.data_rate_sps, filter_name=FILTER)
        pairs = [(ain, AINCOM) for ain in self.inputs]
        self.node.stats.count("read_errors", 0)  # in Health from the start
        for _ in self.node.every(p.rate_hz):
            t_ns = self.node.now_ns()
            try:
                codes = self.adc.scan(pairs)
            except DeviceError as exc:
                self.node.stats.count("read_errors")
                self.node.stats.record_error(str(exc))
                continue
            for i, (j, pub) in enumerate(zip(self.segments, self.wires, strict=True)):
                row = codes[WIRES_PER_SEGMENT * i:WIRES_PER_SEGMENT * (i + 1)]
                pub.put(SegmentWires(t_ns=t_ns, segment=j,
                                     lengths_m=tuple(self.adc.ratio(c) * p.stroke_m for c in row),
                                     raw_codes=tuple(row)))


def main(argv: list[str] | None = None) -> int:
    return run_service(ChainWireService, argv)
