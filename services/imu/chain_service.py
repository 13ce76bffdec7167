"""The chain IMU service: an arm's N + 1 BNO055s behind a TCA9548A -> imu/{device}/raw.

A BNO055 answers at 0x28 or 0x29 only, so the IMUs of an arm (the base and every segment's
end) sit behind a TCA9548A I2C switch (drivers.tca9548a; its datasheet facts are there), two
per channel: IMU i on channel i // 2 at 0x28 (i even) or 0x29 (i odd) unless ``channels`` and
``addresses`` say otherwise. Each round reads every IMU (drivers.bno055, unchanged: through
the switch's channel bus) and publishes one ImuRaw per device, all stamped with the round's
acquisition time (the chain fusion groups them by it): devices ``base``, ``end1`` ...
``endN``. A chip that fails a read is left out of that round (counted in Health as
``read_errors``) and the others published; a frame the driver finds implausible likewise
(``rejected``).

An arm whose IMUs are wired to more than one Pi (each segment's sensors on its own host) runs
one chain_imu per Pi, each reading the devices of its own switch (``devices``: e.g. ``["end2",
"end3"]``; ``channels`` and ``addresses`` then list theirs, in that order, and default to
their places in the one-switch layout) and stamping its rounds on its own clock; the chain
fusion takes the hosts' rounds as groups (services.fusion.chain_service, ``imu_groups``).
"""

from __future__ import annotations

import logging

import msgspec

from drivers.bno055 import BASE_ADDRESS, MODE_ACCGYRO, TIP_ADDRESS, Bno055, configure_all
from drivers.errors import DeviceError
from drivers.tca9548a import Tca9548a
from schemas import ImuRaw, keys
from schemas.config_files import ConfigError
from services.runtime import Service, run_service
from services.runtime.robot_file import load_robot

log = logging.getLogger("softfuse")
MUX_ADDRESS = 0x70
BNO055_ADDRESSES = (BASE_ADDRESS, TIP_ADDRESS)  # a BNO055's two (its ADR pin)


class ChainImuParams(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """The chain IMU service's settings."""

    robot_file: str = "arm3"  # a robot file's path, or a name from robots/: N
    bus: str = "emulated"  # "emulated" or an I2C device path (/dev/i2c-1)
    mux_address: int = MUX_ADDRESS  # the TCA9548A's (0x70..0x77: its A2..A0 pins)
    channels: list[int] = []  # IMU i's switch channel (base first); []: i // 2
    addresses: list[int] = []  # IMU i's address, 0x28 or 0x29; []: 0x28, 0x29, 0x28, ...
    rate_hz: float = 100.0
    #: the devices this process reads (base, end1 ... endN), its own Pi's; []: all of them
    devices: list[str] = []

    def __post_init__(self) -> None:
        if not 0x70 <= self.mux_address <= 0x77:
            raise ValueError(f"mux_address must be 0x70..0x77 (the TCA9548A's A2..A0), got "
                             f"0x{self.mux_address:02x}")
        if any(not 0 <= c <= 7 for c in self.channels):
            raise ValueError(f"channels must be 0..7 (the TCA9548A's), got {self.channels!r}")
        if any(a not in BNO055_ADDRESSES for a in self.addresses):
            raise ValueError(f"addresses must be 0x28 or 0x29 (a BNO055's), got "
                             f"{[hex(a) for a in self.addresses]}")
        if not self.rate_hz > 0.0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")


def default_placement(n_imus: int) -> list[tuple[int, int]]:
    """(channel, address) of IMU i = 0 (base) .. n_imus - 1: two per switch channel, IMU i on
    channel i // 2 at 0x28 (i even) or 0x29 (i odd)."""
    return [(i // 2, BNO055_ADDRESSES[i % 2]) for i in range(n_imus)]


def arm_device_index(device: str) -> int:
    """An arm's IMU ``device``'s row: base 0, ``endJ`` J."""
    return 0 if device == "base" else int(device[3:])


def chain_devices(n_segments: int, devices: list[str], source: str) -> list[str]:
    """The IMU devices a chain_imu reads: ``devices`` (a ConfigError naming ``devices`` for
    one the arm has not, or one twice), or every one of the arm's, base first."""
    every = ["base", *(f"end{j}" for j in range(1, n_segments + 1))]
    if not devices:
        return every
    unknown = [d for d in devices if d not in every]
    if unknown:
        raise ConfigError(source, "devices", f"expected some of {every} (an arm of "
                          f"{n_segments} segments), got {unknown}")
    if len(set(devices)) != len(devices):
        raise ConfigError(source, "devices", f"expected each device once, got {devices}")
    return list(devices)


def placement(n_imus: int, channels: list[int], addresses: list[int], source: str,
              subset_of: tuple[int, list[int]] | None = None) -> list[tuple[int, int]]:
    """(channel, address) of each IMU, base first (``default_placement`` where a list is
    empty); a ConfigError for lists of another length or two IMUs at one channel and
    address. ``subset_of`` (all, rows): the IMUs are those rows of an arm's ``all``, and the
    default is their places among all of them."""
    default = (default_placement(n_imus) if subset_of is None else
               [default_placement(subset_of[0])[i] for i in subset_of[1]])
    channels = channels or [c for c, _ in default]
    addresses = addresses or [a for _, a in default]
    which = "the base and every segment's end" if subset_of is None else "its devices"
    for name, values in (("channels", channels), ("addresses", addresses)):
        if len(values) != n_imus:
            raise ConfigError(source, name, f"expected one per IMU ({n_imus}: {which}), got "
                              f"{len(values)}")
    places = list(zip(channels, addresses, strict=True))
    if len(set(places)) != len(places):
        raise ConfigError(source, "channels", f"two IMUs at one channel and address: "
                          f"{[(c, hex(a)) for c, a in places]}")
    return places


class ChainImuService(Service):
    """Reads an arm's IMUs behind a TCA9548A at rate_hz; publishes imu/{device}/raw."""

    NAME = "chain_imu"
    DESCRIPTION = "An arm's N + 1 BNO055s behind a TCA9548A -> imu/{device}/raw."
    Params = ChainImuParams

    def __init__(self, node, params: ChainImuParams) -> None:  # noqa: ANN001
        super().__init__(node, params)
        n = load_robot(params.robot_file).chain.n_segments
        self.devices = chain_devices(n, params.devices, "chain_imu")
        places = placement(len(self.devices), params.channels, params.addresses, "chain_imu",
                           subset_of=(n + 1, [arm_device_index(d) for d in self.devices]))
        self.mux = Tca9548a(node.devices.i2c(params.bus), params.bus, params.mux_address)
        self.imus = [Bno055(self.mux.channel_bus(channel), self.mux.channel_name(channel),
                            address) for channel, address in places]
        self.raw = [node.publisher(keys.imu_raw(d), ImuRaw) for d in self.devices]

    def run(self) -> None:
        self.mux.probe()
        reset = configure_all(self.imus, MODE_ACCGYRO)
        kept = [d for d, imu in zip(self.devices, self.imus, strict=True) if imu not in reset]
        if kept:
            log.info("%s already running ACCGYRO in SI units: not reset", ", ".join(kept))
        for _ in self.node.every(self.params.rate_hz):
            t_ns = self.node.now_ns()
            for device, imu, pub in zip(self.devices, self.imus, self.raw, strict=True):
                try:
                    frame = imu.read()
                except DeviceError as exc:
                    self.node.stats.count("read_errors")
                    self.node.stats.record_error(str(exc))
                    continue
                if frame is None:
                    self.node.stats.count("rejected")
                    continue
                pub.put(ImuRaw(t_ns=t_ns, device=device, accel_mps2=frame.accel_mps2,
                               gyro_rps=frame.gyro_rps))


def main(argv: list[str] | None = None) -> int:
    return run_service(ChainImuService, argv)
