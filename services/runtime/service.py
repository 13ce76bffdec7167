"""How a service process lives: parse flags, load config, open Zenoh, run, shut down cleanly.

A service is a class with ``NAME``, a ``Params`` struct and ``run()``; its module's ``main()``
is ``run_service(TheService, argv)``. ``python -m services.<name>`` and ``softfuse run <name>``
both end up here.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Any, ClassVar

import msgspec

from services.runtime.config import (
    ConfigError,
    ServiceConfig,
    load_config,
    load_params,
    parse_assignment,
)
from services.runtime.devices import devices_for
from services.runtime.node import Node, process_name
from services.runtime.session import open_session
from services.runtime.signals import stop_on_signals

log = logging.getLogger("softfuse")


class Service:
    """Base of every service: the logic class gets a ``Node`` and its validated ``Params``.

    Subclasses set ``NAME`` and ``Params`` and implement ``run()``, which must return soon after
    ``self.node.stop`` is set (use ``self.node.every(rate_hz)`` or ``self.node.stop.wait()``).
    """

    NAME: ClassVar[str] = ""
    DESCRIPTION: ClassVar[str] = ""

    class Params(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
        """No parameters."""

    def __init__(self, node: Node, params: Any) -> None:
        self.node = node
        self.params = params

    def run(self) -> None:
        self.node.stop.wait()


def argument_parser(cls: type[Service]) -> argparse.ArgumentParser:
    """The flags every service takes (zenoh-python examples' style)."""
    parser = argparse.ArgumentParser(
        prog=f"softfuse run {cls.NAME}", description=cls.DESCRIPTION or cls.__doc__
    )
    parser.add_argument("--config", metavar="FILE", help="TOML configuration file")
    parser.add_argument("--robot", help="robot name in softfuse/{robot}/... (default trunk)")
    parser.add_argument("--host", help="host name reported in Health")
    parser.add_argument("--mode", choices=["router", "peer", "client"], help="Zenoh mode")
    parser.add_argument("--listen", action="append", metavar="ENDPOINT", help="listen endpoint")
    parser.add_argument(
        "--connect", action="append", metavar="ENDPOINT",
        help="endpoint to connect to (default tcp/127.0.0.1:7447)",
    )
    scouting = parser.add_mutually_exclusive_group()
    scouting.add_argument(
        "--multicast-scouting", dest="scouting", action="store_true", default=None,
        help="enable multicast scouting",
    )
    scouting.add_argument(
        "--no-multicast-scouting", dest="scouting", action="store_false",
        help="disable multicast scouting (the default)",
    )
    parser.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE",
        help="set a service parameter, e.g. --set rate_hz=50 (TOML value)",
    )
    add_identity_arguments(parser)
    add_zenoh_argument(parser)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def add_zenoh_argument(parser: argparse.ArgumentParser) -> None:
    """``--zenoh KEY=VALUE``: any field of the ``[zenoh]`` table (``lease_ms=2000``), so that
    whoever starts a process (``softfuse up``, a systemd unit) can give it every setting."""
    parser.add_argument("--zenoh", action="append", default=[], metavar="KEY=VALUE",
                        help="set a [zenoh] field, e.g. --zenoh lease_ms=2000 (TOML value)")


def zenoh_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The ZenohSettings fields that ``--zenoh`` and the identity flags gave."""
    out: dict[str, Any] = dict(parse_assignment(text) for text in args.zenoh)
    out.update(identity_from_args(args))
    return out


#: ZenohSettings fields that ``--tls CA CERT KEY`` sets, in that order
TLS_FIELDS = ("tls_ca", "tls_certificate", "tls_private_key")


def add_identity_arguments(parser: argparse.ArgumentParser) -> None:
    """``--user``, ``--password-file`` and ``--tls``: how a session proves who it is to a
    router that enforces access control (services, the router, the operator commands)."""
    parser.add_argument("--user", help="Zenoh user-password identity (with --password-file)")
    parser.add_argument("--password-file", metavar="FILE", help="the identity's password")
    parser.add_argument("--tls", nargs=3, metavar=("CA", "CERT", "KEY"),
                        help="mutual TLS: the CA, this process's certificate and key (PEM)")


def identity_from_args(args: argparse.Namespace) -> dict[str, str]:
    """The ZenohSettings fields the identity flags gave (none given: empty)."""
    out: dict[str, str] = {}
    if args.user:
        out["user"] = args.user
    if args.password_file:
        out["password_file"] = args.password_file
    if args.tls:
        out.update(zip(TLS_FIELDS, args.tls, strict=True))
    return out


def config_from_args(args: argparse.Namespace) -> ServiceConfig:
    """Merge the file with the flags; flags win."""
    overrides: dict[str, Any] = {}
    for name in ("robot", "host"):
        if getattr(args, name):
            overrides[name] = getattr(args, name)
    if args.mode:
        overrides["zenoh.mode"] = args.mode
    if args.listen:
        overrides["zenoh.listen"] = args.listen
    if args.connect:
        overrides["zenoh.connect"] = args.connect
    if args.scouting is not None:
        overrides["zenoh.multicast_scouting"] = args.scouting
    for key, value in zenoh_overrides(args).items():
        overrides[f"zenoh.{key}"] = value
    for text in args.set:
        key, value = parse_assignment(text)
        overrides[f"params.{key}"] = value
    return load_config(args.config, overrides)


def run_service(cls: type[Service], argv: list[str] | None = None) -> int:
    """Run ``cls`` until SIGINT/SIGTERM; returns the process exit code.

    Exit codes: 0 clean stop, 2 configuration error, 1 the service failed.
    """
    args = argument_parser(cls).parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format=f"%(asctime)s {process_name(cls.NAME)} %(levelname)s %(message)s",
        stream=sys.stderr,
    )
    try:
        config = config_from_args(args)
        params = load_params(config, cls.Params, args.config or "<command line>")
    except ConfigError as exc:
        print(f"softfuse {cls.NAME}: configuration error: {exc}", file=sys.stderr)
        return 2

    with stop_on_signals(log=log) as stop:
        try:
            session = open_session(config.zenoh, stop)
        except ConfigError as exc:
            print(f"softfuse {cls.NAME}: configuration error: {exc}", file=sys.stderr)
            return 2
        if session is None:  # stopped while waiting for a router
            return 0
        with session:
            node = Node(session, cls.NAME, config.robot, config.host, stop)
            try:
                try:
                    node.devices = devices_for(cls.NAME, node, params)
                    service = cls(node, params)
                except ConfigError as exc:
                    print(f"softfuse {cls.NAME}: configuration error: {exc}", file=sys.stderr)
                    return 2
                node.start()
                log.info("started (robot %s, zenoh %s)", config.robot, config.zenoh.mode)
                service.run()
            except Exception as exc:  # noqa: BLE001 - report in one line, exit non-zero
                log.error("failed: %r", exc, exc_info=args.verbose)
                return 1
            finally:
                node.devices.close()
                node.close()
    log.info("stopped")
    return 0
