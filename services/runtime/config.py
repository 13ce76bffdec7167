"""Service configuration: a TOML file plus command-line flags, validated with clear errors.

File layout (every table optional)::

    robot = "trunk"            # key prefix softfuse/{robot}/...
    host = "pi-high"           # reported in Health; default: this machine's host name

    [zenoh]
    mode = "peer"              # router, peer or client
    listen = []                # endpoints, e.g. ["tcp/0.0.0.0:7447"]
    connect = ["tcp/127.0.0.1:7447"]
    multicast_scouting = false

    [params]                   # the service's own parameters (each service declares them)
    rate_hz = 100.0

A wrong value raises ``ConfigError`` naming the file, the field and what was expected.
"""

from __future__ import annotations

import re
import socket
import tomllib
from pathlib import Path
from typing import Any, Literal

import msgspec

from schemas.codec import validation_location

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


class ConfigError(ValueError):
    """A configuration value that is missing, unknown or of the wrong type or range."""

    def __init__(self, source: str, field: str, problem: str) -> None:
        self.source = source
        self.field = field
        self.problem = problem
        super().__init__(f"{source}: {field}: {problem}")


class ZenohSettings(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """How a service's Zenoh session connects."""

    mode: Literal["router", "peer", "client"] = "peer"
    listen: list[str] = []
    connect: list[str] = msgspec.field(default_factory=lambda: [DEFAULT_ROUTER_ENDPOINT])
    multicast_scouting: bool = False
    #: user-password authentication (zenoh usrpwd): this session's identity, and the file that
    #: holds its password (first line; never on a command line)
    user: str = ""
    password_file: str = ""
    #: a router's side: the credentials it accepts (``user:password`` lines) and its access
    #: control (a JSON5 file with zenoh's ``access_control`` object; orchestration.acl)
    credentials_file: str = ""
    access_control_file: str = ""
    #: TLS with mutual authentication (``tls/`` endpoints): the CA that signs every identity,
    #: and this process's certificate and key (its common name is its identity)
    tls_ca: str = ""
    tls_certificate: str = ""
    tls_private_key: str = ""
    #: the session's lease: a link silent this long is closed and the client reconnects. A
    #: short lease makes a reconnection, not TCP's retransmission back-off (seconds after a
    #: cable is plugged back), decide how soon control comes back (keep-alives go at a
    #: quarter of it)
    lease_ms: int = 1000
    #: how often a client retries its router after losing it: first after this, then
    #: doubling up to reconnect_max_ms
    reconnect_init_ms: int = 100
    reconnect_max_ms: int = 250

    def __post_init__(self) -> None:
        for field in ("lease_ms", "reconnect_init_ms", "reconnect_max_ms"):
            if getattr(self, field) <= 0:
                raise ValueError(f"{field} must be a positive number of milliseconds, "
                                 f"got {getattr(self, field)!r}")
        if self.reconnect_max_ms < self.reconnect_init_ms:
            raise ValueError(f"reconnect_max_ms must be at least reconnect_init_ms "
                             f"({self.reconnect_init_ms}), got {self.reconnect_max_ms}")


class ServiceConfig(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """Everything a service is started with."""

    robot: str = "trunk"
    host: str = msgspec.field(default_factory=socket.gethostname)
    zenoh: ZenohSettings = msgspec.field(default_factory=ZenohSettings)
    params: dict[str, Any] = {}


def convert_config(data: Any, cls: type, source: str, prefix: str = "") -> Any:
    try:
        return msgspec.convert(data, type=cls, strict=False)
    except msgspec.ValidationError as exc:
        problem, field = validation_location(str(exc))
        unknown = re.search(r"unknown field `([^`]+)`", problem)
        if unknown:
            field = f"{field}.{unknown.group(1)}" if field else unknown.group(1)
            problem = f"unknown field (allowed: {', '.join(_field_names(cls, field))})"
        field = field or "<top level>"
        choices = _choices(cls, field)
        if choices:
            problem = f"{problem}; expected one of {', '.join(map(repr, choices))}"
        raise ConfigError(source, f"{prefix}{field}", problem) from None


def _choices(cls: type, dotted: str) -> list[Any]:
    """The allowed values of a Literal or Enum field at ``dotted``, else []."""
    info: Any = msgspec.inspect.type_info(cls)
    for part in dotted.split("."):
        if not isinstance(info, msgspec.inspect.StructType):
            return []
        fields = {f.name: f.type for f in info.fields}
        if part not in fields:
            return []
        info = fields[part]
    if isinstance(info, msgspec.inspect.LiteralType):
        return list(info.values)
    if isinstance(info, msgspec.inspect.EnumType):
        return [m.value for m in info.cls]
    return []


def _field_names(cls: type, dotted: str) -> list[str]:
    """Field names of the struct that holds the (unknown) last part of ``dotted``."""
    target = cls
    for part in dotted.split(".")[:-1]:
        fields = {f.name: f.type for f in msgspec.structs.fields(target)}
        target = fields.get(part, target)
    try:
        return [f.name for f in msgspec.structs.fields(target)]
    except TypeError:
        return []


def load_config(path: str | Path | None, overrides: dict[str, Any] | None = None) -> ServiceConfig:
    """Read ``path`` (if given), apply ``overrides`` (dotted keys), validate.

    Raises
    ------
    ConfigError
        Unreadable file, invalid TOML, unknown field, wrong type.
    """
    data: dict[str, Any] = {}
    source = "<command line>"
    if path is not None:
        source = str(path)
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(source, "<file>", "no such file") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(source, "<file>", f"not valid TOML: {exc}") from None
    for dotted, value in (overrides or {}).items():
        target = data
        *parents, last = dotted.split(".")
        for part in parents:
            target = target.setdefault(part, {})
        target[last] = value
    return convert_config(data, ServiceConfig, source)


def load_params(config: ServiceConfig, cls: type[msgspec.Struct], source: str) -> Any:
    """Validate the ``[params]`` table as the service's ``Params`` struct."""
    return convert_config(config.params, cls, source, prefix="params.")


def parse_assignment(text: str) -> tuple[str, Any]:
    """``key=value`` from ``--set``; the value is read as TOML (numbers, booleans, strings)."""
    if "=" not in text:
        raise ConfigError("<command line>", "--set", f"expected KEY=VALUE, got {text!r}")
    key, raw = text.split("=", 1)
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare word is a string
    return key.strip(), value
