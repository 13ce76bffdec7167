"""A service's connection to the system: typed publish/subscribe, health, liveliness, shutdown.

A ``Node`` owns the Zenoh session's declarations. Everything it declares is undeclared by
``close()`` before the session is closed (DESIGN.md: a process exiting with a callback
subscriber still declared can hang).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

import zenoh

from schemas import Health, Message, SchemaError, decode, encode, keys
from services.runtime.devices import Devices
from services.runtime.loop import RateLoop
from services.runtime.stats import MessageStats

M = TypeVar("M", bound=Message)
log = logging.getLogger("softfuse")

#: the environment variable in which whoever starts a process (orchestration.supervisor) gives
#: its name in its host's ``services`` list: an instance's (``valves.1``) becomes its node's
PROCESS_NAME_ENV = "SOFTFUSE_PROCESS"


def process_name(service: str, environ: dict[str, str] | None = None) -> str:
    """The name a process of ``service`` goes by: ``SOFTFUSE_PROCESS`` when it names an
    instance of ``service`` (``valves.1`` for ``valves``), else ``service`` (a plain name, no
    such variable, or another service's name: a variable inherited from elsewhere)."""
    given = (os.environ if environ is None else environ).get(PROCESS_NAME_ENV, "")
    try:
        of, instance = keys.split_instance(given)
    except ValueError:
        return service
    return given if of == service and instance else service


def now_ns() -> int:
    """Acquisition time stamp: CLOCK_REALTIME in ns (hosts are synchronised by chrony)."""
    return time.time_ns()


class TypedPublisher:
    """Publishes messages of one type on one key; sets ``seq`` and counts."""

    def __init__(self, node: Node, relative_key: str, cls: type[Message]) -> None:
        self.key = keys.full_key(node.robot, relative_key)
        expected = keys.message_type(relative_key)
        if cls is not expected:
            raise TypeError(f"{relative_key} carries {expected.__name__}, not {cls.__name__}")
        self._cls = cls
        self._stats = node.stats
        self._pub = node.session.declare_publisher(self.key)
        self._seq = 0

    def put(self, message: Message) -> None:
        if type(message) is not self._cls:
            raise TypeError(f"{self.key} carries {self._cls.__name__}, got {type(message)}")
        message.seq = self._seq
        self._seq += 1
        self._pub.put(encode(message))
        self._stats.count_published(self.key)

    @property
    def matched(self) -> bool:
        """Whether some subscriber on the key is known (Zenoh's matching status): a message
        put before it is heard by no one."""
        return bool(self._pub.matching_status.matching)

    def undeclare(self) -> None:
        self._pub.undeclare()


class Node:
    """The runtime side of one service process.

    Parameters
    ----------
    session : zenoh.Session
        An open session (the node does not close it).
    service : str
        Service name (the catalog's). The node's ``name`` is that or, for an instance of it
        (``process_name``), the instance's: its health key ``health/{name}``, Health's
        ``service`` and liveliness token ``alive/{name}``.
    robot : str
        Robot name in ``softfuse/{robot}/...``.
    host : str
        Host name reported in Health.
    stop : threading.Event, optional
        Set to ask the service to stop (the process's signal handlers set it).

    Attributes
    ----------
    devices : Devices
        Where the service's buses come from (``services.runtime.devices``); ``run_service``
        sets it before the service is built.
    """

    def __init__(self, session: zenoh.Session, service: str, robot: str, host: str,
                 stop: threading.Event | None = None) -> None:
        self.session = session
        self.devices = Devices()
        self.service = service
        self.name = process_name(service)
        self.robot = robot
        self.host = host
        self.stats = MessageStats()
        self.stop = stop if stop is not None else threading.Event()
        self._started = time.monotonic()
        self._declared: list[Any] = []
        self._health_pub = TypedPublisher(self, keys.health(self.name), Health)
        self._declared.append(self._health_pub)
        self._token = session.liveliness().declare_token(
            keys.full_key(robot, keys.alive(self.name))
        )
        self._declared.append(self._token)
        self._health_thread = threading.Thread(
            target=self._health_loop, name=f"{self.name}-health", daemon=True
        )
        self._error_log_times: dict[str, float] = {}

    def now_ns(self) -> int:
        """This host's time stamp (``now_ns`` plus the devices' clock offset: zero on a real
        host)."""
        return time.time_ns() + self.devices.clock_offset_ns

    # ---- declarations --------------------------------------------------------------------

    def publisher(self, relative_key: str, cls: type[Message]) -> TypedPublisher:
        """Declare a typed publisher on ``softfuse/{robot}/{relative_key}``."""
        pub = TypedPublisher(self, relative_key, cls)
        self._declared.append(pub)
        return pub

    def subscribe(
        self,
        relative_expr: str,
        handler: Callable[[str, Message], None],
    ) -> None:
        """Call ``handler(key, message)`` for every valid message on the key expression.

        Bytes that do not decode as the key's registered type are dropped, counted in Health
        (``decode_errors``) and logged in one line (at most once a second per key); an exception
        in the handler is counted and logged, and the subscription carries on.
        """
        expr = keys.full_key(self.robot, relative_expr)

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                message = decode(key, sample.payload.to_bytes())
            except SchemaError as exc:
                self.stats.count_decode_error(key, str(exc))
                self._log_once(key, "dropped undecodable message: %s", exc)
                return
            self.stats.count_received(key, message.seq)
            try:
                handler(key, message)
            except Exception as exc:  # noqa: BLE001 - a handler bug must not kill the subscription
                self.stats.record_error(f"handler for {key}: {exc!r}")
                self._log_once(key, "handler failed: %r", exc)

        self._declared.append(self.session.declare_subscriber(expr, on_sample))

    def every(self, rate_hz: float) -> RateLoop:
        """A fixed-rate loop that ends when the node is asked to stop; overruns go to Health."""
        return RateLoop(rate_hz, self.stop, on_overrun=self.stats.count_overrun)

    # ---- health --------------------------------------------------------------------------

    def _log_once(self, key: str, fmt: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self._error_log_times.get(key, -1e9) >= 1.0:
            self._error_log_times[key] = now
            log.warning("%s: " + fmt, self.name, *args)

    def health(self, roll: bool = False) -> Health:
        """The current Health message; ``roll`` closes the rate window (the 1 Hz loop does)."""
        snap = self.stats.snapshot()
        return Health(
            t_ns=self.now_ns(),
            service=self.name,
            host=self.host,
            pid=os.getpid(),
            uptime_s=time.monotonic() - self._started,
            published=snap["published"],
            received=snap["received"],
            rate_hz=self.stats.roll_rates() if roll else self.stats.rates(),
            dropped=snap["dropped"],
            decode_errors=snap["decode_errors"],
            last_error=self.stats.last_error[:500],
            overruns=self.stats.overruns,
            counters=snap["counters"],
        )

    def publish_health(self, roll: bool = True) -> None:
        self._health_pub.put(self.health(roll))

    def _health_loop(self) -> None:
        for _ in RateLoop(1.0, self.stop):
            self.publish_health()

    def start(self) -> None:
        self._health_thread.start()

    # ---- shutdown ------------------------------------------------------------------------

    def close(self) -> None:
        """Stop the health thread, publish a last Health, undeclare everything."""
        self.stop.set()
        if self._health_thread.is_alive():
            self._health_thread.join(timeout=1.0)
        try:
            self.publish_health()
        except zenoh.ZError as exc:
            log.warning("%s: final health not published: %s", self.name, exc)
        for item in reversed(self._declared):
            try:
                item.undeclare()
            except zenoh.ZError as exc:
                log.warning("%s: undeclare failed: %s", self.name, exc)
        self._declared.clear()
