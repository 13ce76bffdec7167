"""The services this version of softfuse can run: name -> module with a ``main(argv)``."""

from __future__ import annotations

import importlib
from collections.abc import Callable

SERVICES: dict[str, str] = {
    "plant": "sim.plant_service",
    "monitor": "services.monitor.service",
    "fusion": "services.fusion.service",
    "imu": "services.imu.service",
    "wire": "services.wire.service",
    "valves": "services.valves.service",
    "mocap": "services.mocap.service",
    "lqg": "services.lqg.service",
}

#: softfuse commands that are not services, named so the error can say so
COMMANDS = ("log", "sim", "eval", "replay", "import", "calibrate", "sysid", "report",
            "reference", "estop", "acl")


class UnknownService(LookupError):
    """A service name this version cannot run."""

    def __init__(self, name: str) -> None:
        available = ", ".join(sorted(SERVICES))
        if name in COMMANDS:
            text = (f"{name!r} is a command, not a service: `softfuse {name} --help` "
                    f"(services: {available})")
        else:
            text = f"no service named {name!r} (available: {available})"
        super().__init__(text)


def service_main(name: str) -> Callable[[list[str] | None], int]:
    """The ``main`` of service ``name``."""
    if name not in SERVICES:
        raise UnknownService(name)
    return importlib.import_module(SERVICES[name]).main


def service_description(name: str) -> str:
    module = importlib.import_module(SERVICES[name])
    for value in vars(module).values():
        if isinstance(value, type) and getattr(value, "NAME", None) == name:
            return value.DESCRIPTION
    return ""
