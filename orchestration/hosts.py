"""hosts.toml: the deployment, validated; the command line that starts each service.

A host's ``services`` names catalog services (``"valves"``) or instances of one
(``"valves.1"``: service ``valves``, instance ``1``; ``schemas.keys.split_instance``), each
its own process with its own ``params."valves.1"`` table, its own name in the supervisor and
its own Health (``health/valves.1``); instances of one service share its Zenoh identity
(``{service}`` in the zenoh table is the catalog name, as ``softfuse acl`` writes them).
"""

from __future__ import annotations

import sys
from importlib import resources
from pathlib import Path
from typing import Any

import msgspec

from drivers.ads1263 import HAT_CS_PIN
from drivers.mcp4728 import MCP4728_ADDRESS
from orchestration.catalog import SERVICES, UnknownService
from orchestration.supervisor import RestartPolicy
from schemas import MAX_SEGMENTS, keys
from schemas.config_files import ConfigError, assignments, convert_config, read_toml
from services.runtime.config import ZenohSettings


class HostSpec(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """One host of hosts.toml."""

    #: catalog services, or instances of one (``"valves.1"``): one process each
    services: list[str] = []
    router: list[str] = []  # listen endpoints of a router this host runs (empty: none)
    #: that router's other settings: credentials_file, access_control_file, tls_* (its own
    #: certificate), lease_ms, ... (``mode`` and ``listen`` are the router's own)
    router_zenoh: ZenohSettings = msgspec.field(default_factory=ZenohSettings)
    zenoh: ZenohSettings = msgspec.field(default_factory=ZenohSettings)
    params: dict[str, dict[str, Any]] = {}  # service (or instance) name -> its parameters
    restart: RestartPolicy = msgspec.field(default_factory=RestartPolicy)  # crash restarts
    #: a simulated host: its services run on the simulated robot's devices
    #: (``python -m sim.emulated_host``), with these ``sim.emulation.EmulationSettings``
    emulated: bool = False
    emulation: dict[str, Any] = {}


class Deployment(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """All of hosts.toml."""

    robot: str = "trunk"
    hosts: dict[str, HostSpec] = {}


#: the packaged hosts file's router endpoint and robot name (``default_hosts_text`` moves them)
DEFAULT_ROUTER = "127.0.0.1:7447"
DEFAULT_ROBOT = "trunk"


def default_hosts_text(port: int | None = None, robot: str | None = None) -> str:
    """The packaged hosts file; with ``port``, its router on 127.0.0.1:PORT, and with
    ``robot``, that robot's name: a run of its own beside another (tests, benchmarks)."""
    text = resources.files("orchestration").joinpath("hosts.toml").read_text()
    if port is not None:
        text = text.replace(DEFAULT_ROUTER, f"127.0.0.1:{port}")
    if robot is not None:
        text = text.replace(f'robot = "{DEFAULT_ROBOT}"', f'robot = "{robot}"')
    return text


def load_deployment(path: str | Path | None = None) -> tuple[Deployment, str]:
    """Read hosts.toml (the packaged one when ``path`` is None); returns it and its source."""
    if path is None:
        source, text = "orchestration/hosts.toml", default_hosts_text()
    else:
        source = str(path)
        text = None
    data = read_toml(source, text)
    hosts = data.pop("hosts", {})
    if not isinstance(hosts, dict):
        raise ConfigError(source, "hosts", "expected a table of hosts")
    deployment = convert_config(data, Deployment, source)
    # one host at a time, so that an error names the host rather than "hosts[...]"
    deployment.hosts = {
        name: convert_config(entry, HostSpec, source, prefix=f"hosts.{name}.")
        for name, entry in hosts.items()
    }
    return deployment, source


def host_spec(deployment: Deployment, host: str, source: str) -> HostSpec:
    if host not in deployment.hosts:
        known = ", ".join(sorted(deployment.hosts))
        raise ConfigError(source, f"hosts.{host}", f"no such host (hosts: {known})")
    spec = deployment.hosts[host]
    field = f"hosts.{host}.services"
    for name in spec.services:
        try:
            service, _instance = keys.split_instance(name)
        except ValueError as exc:
            raise ConfigError(source, field, str(exc)) from None
        if service not in SERVICES:
            raise ConfigError(source, field, str(UnknownService(service)))
    repeated = sorted({name for name in spec.services if spec.services.count(name) > 1})
    if repeated:
        raise ConfigError(source, field, f"{', '.join(map(repr, repeated))} listed twice: "
                          "expected each process once (instances of one service: "
                          "'valves.1', 'valves.2')")
    _check_valve_instances(spec, host, source)
    return spec


def _check_valve_instances(spec: HostSpec, host: str, source: str) -> None:
    """Several valve services on one host (``valves.1``, ``valves.2``, ...) each drive one
    segment of an arm through chips of their own: each needs its own ``params`` table with a
    segment 1..4 no other has and, on real buses (an emulated one is each process's own), a
    DAC (``dac_bus``, ``dac_address``) no other writes and a monitor ADC (``adc_bus`` and its
    CS line) no other reads. Else a ConfigError
    naming the field: two of them on one MCP4728 would fight over its outputs, a watchdog vent
    of one undoing the other's commands a hundred times a second."""
    valves = [name for name in spec.services if keys.split_instance(name)[0] == "valves"]
    if len(valves) < 2:
        return
    taken: dict[tuple[str, object], str] = {}
    for name in valves:
        params = spec.params.get(name, {})
        at = f'hosts.{host}.params."{name}"'
        segment = params.get("segment", 0)
        if not (isinstance(segment, int) and 1 <= segment <= MAX_SEGMENTS):
            raise ConfigError(source, f"{at}.segment", f"{len(valves)} valve services on one "
                              f"host each drive one segment: expected 1..{MAX_SEGMENTS}, got "
                              f"{segment!r}")
        lines = params.get("adc_lines", {})
        claims = [("segment", segment)]
        if params.get("dac_bus", "emulated") != "emulated":   # an emulated bus is its own
            claims.append(("dac", (params["dac_bus"],
                                   params.get("dac_address", MCP4728_ADDRESS))))
        if params.get("adc_bus", "emulated") != "emulated":
            claims.append(("adc", (params["adc_bus"], lines.get("cs_pin", HAT_CS_PIN))))
        for claim in claims:
            other = taken.setdefault(claim, name)
            if other != name:
                what = {"segment": "segment", "dac": "dac_address", "adc": "adc_lines"}[claim[0]]
                raise ConfigError(source, f"{at}.{what}", f"{claim[1]!r} is {other}'s too: "
                                  "expected each valve service its own")


def service_command(deployment: Deployment, host: str, spec: HostSpec, name: str) -> list[str]:
    """The argv that starts service (or instance) ``name`` of ``host``: ``python -m
    orchestration.cli run SERVICE``, or on an emulated host ``python -m sim.emulated_host
    SERVICE`` with its emulation settings; ``--set`` from ``params.<name>``. (An instance's
    name reaches its process from the supervisor: orchestration.supervisor.)"""
    service, _instance = keys.split_instance(name)
    z = for_service(spec.zenoh, service)
    if spec.emulated:
        argv = [sys.executable, "-m", "sim.emulated_host", service]
        for text in assignments(spec.emulation):
            argv += ["--emulate", text]
    else:
        argv = [sys.executable, "-m", "orchestration.cli", "run", service]
    argv += ["--robot", deployment.robot, "--host", host, "--mode", z.mode]
    for ep in z.listen:
        argv += ["--listen", ep]
    for ep in z.connect:
        argv += ["--connect", ep]
    argv.append("--multicast-scouting" if z.multicast_scouting else "--no-multicast-scouting")
    argv += _zenoh_flags(z, FLAGGED)
    for text in assignments(spec.params.get(name, {})):
        argv += ["--set", text]
    return argv


def for_service(settings: ZenohSettings, name: str) -> ZenohSettings:
    """A host's zenoh table for its service ``name``: ``{service}`` in a text field becomes
    the service's name, so one table gives every service its own identity
    (``user = "{service}"``, ``password_file = "/etc/softfuse/{service}.password"``,
    ``tls_certificate = "/etc/softfuse/{service}.pem"``: the files ``softfuse acl`` writes)."""
    changes = {}
    for field in msgspec.structs.fields(settings):
        value = getattr(settings, field.name)
        if isinstance(value, str) and "{service}" in value:
            changes[field.name] = value.replace("{service}", name)
    return msgspec.structs.replace(settings, **changes)


#: ZenohSettings fields that have flags of their own on a service's command line
FLAGGED = ("mode", "listen", "connect", "multicast_scouting")


def _zenoh_flags(settings: ZenohSettings, flagged: tuple[str, ...]) -> list[str]:
    """``--zenoh KEY=VALUE`` for every field of ``settings`` that is not its default (so a
    hosts.toml's [zenoh] table reaches the process whole: identity, TLS, lease, ...)."""
    default = msgspec.to_builtins(ZenohSettings())
    given = msgspec.to_builtins(settings)
    changed = {k: v for k, v in given.items() if k not in flagged and v != default[k]}
    return [flag for text in assignments(changed) for flag in ("--zenoh", text)]


def router_command(spec: HostSpec) -> list[str]:
    """The argv of the router ``spec`` runs: its listen endpoints and every other setting of
    its ``router_zenoh`` (credentials, access control, TLS certificate, lease)."""
    argv = [sys.executable, "-m", "orchestration.cli", "router"]
    for ep in spec.router:
        argv += ["--listen", ep]
    r = spec.router_zenoh
    # ZenohSettings' default connect is a client's (this router itself): only other routers
    others = [] if r.connect == ZenohSettings().connect else r.connect
    for ep in others:
        argv += ["--connect", ep]
    if r.multicast_scouting:
        argv.append("--multicast-scouting")
    return argv + _zenoh_flags(r, FLAGGED)


def host_processes(
    deployment: Deployment, host: str, spec: HostSpec
) -> list[tuple[str, list[str]]]:
    """(name, argv) of every process of ``host``: its router first, if it runs one."""
    out = [("router", router_command(spec))] if spec.router else []
    return out + [(name, service_command(deployment, host, spec, name)) for name in spec.services]
