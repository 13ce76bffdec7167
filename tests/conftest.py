"""Shared fixtures: free loopback ports and Zenoh settings for tests (scouting always off)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable

import pytest

from services.runtime.config import ZenohSettings


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def endpoint() -> str:
    """A fresh tcp/127.0.0.1 endpoint nobody listens on yet."""
    return f"tcp/127.0.0.1:{free_port()}"


def peer(listen: list[str] | None = None, connect: list[str] | None = None) -> ZenohSettings:
    return ZenohSettings(
        mode="peer", listen=listen or [], connect=connect or [], multicast_scouting=False
    )


def wait_until(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Poll ``predicate`` every 10 ms until it holds or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


@pytest.fixture(scope="session")
def seed7_scenarios(tmp_path_factory):
    """The benchmark with seed 7 (a realisation no tuning saw) and 30 s runs."""
    from sim.scenario import default_scenarios_path, load_scenarios

    text = default_scenarios_path().read_text().replace("seed = 1", "seed = 7")
    path = tmp_path_factory.mktemp("sc") / "seed7_30s.toml"
    path.write_text(text.replace("duration_s = 60.0", "duration_s = 30.0"))
    return load_scenarios(path)


class FakeTime:
    """A clock that moves only when someone sleeps or a test sets ``now``."""

    def __init__(self) -> None:
        self.now = 0.0

    def clock(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += s


def start_sim(*args: str) -> subprocess.Popen:
    """``softfuse sim ARGS`` in a session of its own, stdout and stderr piped (text)."""
    return subprocess.Popen([sys.executable, "-m", "orchestration.cli", "sim", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def kill_sim(sim: subprocess.Popen) -> None:
    """Kill a ``start_sim`` that is still running, with every service it started: killing the
    supervisor alone would leave its children running (and loading the machine)."""
    if sim.poll() is None:
        os.killpg(sim.pid, signal.SIGKILL)
        sim.wait(timeout=10)

