"""Supervise a host's service processes: start, restart with backoff on a crash, stop all.

Each child is told its name in the host's list (``SOFTFUSE_PROCESS``: an instance's, such as
``valves.1``, becomes its node's name, so its Health is ``health/valves.1``). A child that
exits with code 2 (a configuration error) is not restarted: it would only fail
again. Any other exit is a crash and restarts after a backoff that doubles from 0.2 s to 10 s
and resets once the child has run for 10 s (``RestartPolicy``; a host's ``[hosts.X.restart]``
table in hosts.toml changes it).
"""

from __future__ import annotations

import logging
import math
import os
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field

import msgspec

from services.runtime.node import PROCESS_NAME_ENV

log = logging.getLogger("softfuse.supervisor")

CONFIG_ERROR_EXIT = 2
BACKOFF_START_S = 0.2


class RestartPolicy(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """How soon a crashed child is started again."""

    backoff_start_s: float = BACKOFF_START_S  # the first restart waits this long
    backoff_max_s: float = 10.0  # each crash in a row doubles the wait, up to this
    healthy_after_s: float = 10.0  # a child that has run this long starts again from the first

    def __post_init__(self) -> None:
        for name in ("backoff_start_s", "backoff_max_s", "healthy_after_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a positive number of seconds, got {value!r}")
        if self.backoff_max_s < self.backoff_start_s:
            raise ValueError(f"backoff_max_s must be at least backoff_start_s "
                             f"({self.backoff_start_s}), got {self.backoff_max_s}")


@dataclass
class Child:
    """One supervised process."""

    name: str
    argv: list[str]
    process: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    backoff_s: float = BACKOFF_START_S
    restart_at: float | None = None
    given_up: bool = False
    exit_codes: list[int] = field(default_factory=list)


def wait_for_tcp(endpoint: str, timeout_s: float, stop: threading.Event) -> bool:
    """Wait until ``tcp/HOST:PORT`` accepts connections (a router is up)."""
    host, port = endpoint.split("/", 1)[-1].rsplit(":", 1)  # tcp/ or tls/: both are TCP
    host = "127.0.0.1" if host in ("0.0.0.0", "[::]") else host.strip("[]")
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not stop.is_set():
        try:
            with socket.create_connection((host, int(port)), timeout=0.2):
                return True
        except OSError:
            stop.wait(0.05)
    return False


class Supervisor:
    """Runs ``children`` until ``stop`` is set; the first child may be a router to wait for.

    Parameters
    ----------
    children : list of Child
        Started in order.
    router_endpoint : str or None
        If the first child is a router: wait for this endpoint before starting the others.
    policy : RestartPolicy
        The restart backoff.
    """

    def __init__(self, children: list[Child], router_endpoint: str | None = None,
                 policy: RestartPolicy | None = None) -> None:
        self.children = children
        self.router_endpoint = router_endpoint
        self.policy = policy or RestartPolicy()
        for child in children:
            child.backoff_s = self.policy.backoff_start_s
        self.stop = threading.Event()
        self.router_up = False

    def cpu_seconds(self) -> dict[str, float]:
        """User + system CPU time [s] each running child has used so far (Linux /proc)."""
        out = {}
        tick = os.sysconf("SC_CLK_TCK")
        for child in self.children:
            if child.process is None or child.process.poll() is not None:
                continue
            try:
                with open(f"/proc/{child.process.pid}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            out[child.name] = (int(fields[11]) + int(fields[12])) / tick  # utime, stime
        return out

    def _start(self, child: Child) -> None:
        # a restarted service knows it (services.runtime.calibration_store): it must not
        # re-measure its rest offsets on a robot that is no longer at rest
        env = dict(os.environ, SOFTFUSE_RESTARTS=str(child.restarts),
                   **{PROCESS_NAME_ENV: child.name})
        child.process = subprocess.Popen(child.argv, env=env)
        child.started_at = time.monotonic()
        child.restart_at = None
        log.info("started %s (pid %d)", child.name, child.process.pid)

    def start_all(self) -> None:
        for i, child in enumerate(self.children):
            if i == 0 and self.router_endpoint is not None and wait_for_tcp(
                    self.router_endpoint, 0.01, self.stop):
                # something already serves the router's port: another softfuse sim or
                # router, whose traffic this host's services would join unawares
                log.error("%s is already served by another process: not starting",
                          self.router_endpoint)
                self.router_up = False
                return
            self._start(child)
            if i == 0 and self.router_endpoint is not None:
                self.router_up = wait_for_tcp(self.router_endpoint, 10.0, self.stop)
                if not self.router_up:
                    log.error("router did not come up on %s", self.router_endpoint)
                    return

    def poll(self) -> None:
        """Restart crashed children whose backoff has passed."""
        now = time.monotonic()
        for child in self.children:
            if child.given_up or child.process is None:
                continue
            code = child.process.poll()
            if code is None:
                if now - child.started_at > self.policy.healthy_after_s:
                    child.backoff_s = self.policy.backoff_start_s
                continue
            if child.restart_at is None:
                child.exit_codes.append(code)
                if code == CONFIG_ERROR_EXIT:
                    log.error("%s: configuration error (exit 2); not restarting", child.name)
                    child.given_up = True
                    continue
                child.restart_at = now + child.backoff_s
                log.warning(
                    "%s exited with %d; restarting in %.1f s", child.name, code, child.backoff_s
                )
                child.backoff_s = min(child.backoff_s * 2.0, self.policy.backoff_max_s)
            elif now >= child.restart_at:
                child.restarts += 1
                self._start(child)

    def given_up(self) -> bool:
        """Every child has exited with a configuration error (nothing left to supervise)."""
        return all(child.given_up for child in self.children)

    def run(self, duration_s: float | None = None) -> None:
        """Start everything, supervise until stopped (or ``duration_s``), then stop all."""
        deadline = None if duration_s is None else time.monotonic() + duration_s
        try:
            self.start_all()
            if self.router_endpoint is not None and not self.router_up:
                return  # said by start_all: nothing else runs without the host's router
            while not self.stop.wait(0.05):
                self.poll()
                if self.given_up() or (deadline is not None and time.monotonic() >= deadline):
                    break
        finally:
            self.stop_all()

    def stop_all(self, grace_s: float = 3.0) -> None:
        """SIGTERM every child (services first, the router last), SIGKILL after ``grace_s``."""
        for group in (self.children[1:], self.children[:1]) if self.router_endpoint else (
            self.children,
        ):
            alive = [c for c in group if c.process is not None and c.process.poll() is None]
            for child in alive:
                child.process.terminate()
            deadline = time.monotonic() + grace_s
            for child in alive:
                try:
                    child.process.wait(timeout=max(deadline - time.monotonic(), 0.01))
                except subprocess.TimeoutExpired:
                    log.error("%s did not stop within %.1f s; killing it", child.name, grace_s)
                    child.process.kill()
                    child.process.wait()


def supervisor_for(
    processes: list[tuple[str, list[str]]], router_endpoint: str | None,
    policy: RestartPolicy | None = None,
) -> Supervisor:
    """A supervisor over ``processes`` (orchestration.hosts.host_processes)."""
    return Supervisor([Child(name, argv) for name, argv in processes], router_endpoint, policy)
