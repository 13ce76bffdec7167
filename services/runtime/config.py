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

import socket
import tomllib
from pathlib import Path
from typing import Any, Literal

import msgspec

from schemas.config_files import ConfigError, convert_config, read_toml

DEFAULT_ROUTER_ENDPOINT = "tcp/127.0.0.1:7447"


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
    #: how long one attempt to open a link may take (TCP connect, TLS handshake, zenoh's
    #: init): an attempt begun while the cable is out is given up and tried again instead of
    #: hanging on the kernel's retransmissions (ARP's after 1 s, the SYN's after 1, 3, 7 s)
    #: once the cable is back. It must be well under those 1 s: at 1 s, as it was, the
    #: attempt ended just as ARP resolved, and control came back 2.2 s after the cable instead
    #: of 1.1 s (traced in the netns test with RUST_LOG=zenoh_transport=debug); a TLS
    #: handshake takes milliseconds (zenoh's default is 10 s)
    open_timeout_ms: int = 400

    def __post_init__(self) -> None:
        for field in ("lease_ms", "reconnect_init_ms", "reconnect_max_ms", "open_timeout_ms"):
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
        data = read_toml(path)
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
